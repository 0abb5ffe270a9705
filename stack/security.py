"""The secure profile: TLS with mutual authentication and access control by role.

``curbside certs --out DIR`` makes a certificate authority of the stack's own, a certificate for
the router and one client certificate per role (``ROLES``), and writes the Zenoh configs that use
them: ``DIR/zenoh-router.json5`` (``config/zenoh-secure-router.json5`` with the router's
certificate paths filled in) and ``DIR/zenoh-<role>.json5`` (``config/zenoh-secure.json5`` with
that role's). A client's role is the common name of its certificate; the router's
access-control rules (in ``config/zenoh-secure-router.json5``) allow each role exactly what it
needs: only the planner publishes ``/cmd_vel`` and serves ``/goal/text``, only the operator and
the planner call ``/goal/text`` and publish ``/safety/estop``, only drivers publish the sensor
topics. Everything else is denied, and the router logs each denial.

Why mutual TLS rather than Zenoh's user/password: zenoh-python 1.10 supports both, but
user/password authenticates only the Zenoh session over a link that is itself in clear text, so
a password crosses the network readable; TLS encrypts the link and proves both ends with keys
that never leave their files. In this profile every process is a client of the router (clients
neither listen nor talk to each other), so every message passes the router's rules.

The plain profile (``config/zenoh.json5``, loopback only, no authentication) is unchanged; this
module is used only with ``--secure``.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import datetime as dt
import ipaddress
import json
import logging
import os
import re
import select
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zenoh
from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from stack.bus import BusConfig
from stack.config import ConfigError
from stack.paths import CONFIG_DIR, REPO_ROOT

__all__ = [
    "DEFAULT_CERTS_DIR",
    "PROCESS_ROLES",
    "ROLES",
    "SECURE_CLIENT_TEMPLATE",
    "SECURE_ROUTER_TEMPLATE",
    "SecureProfile",
    "ZenohLogWatcher",
    "add_cli",
    "issue_client_cert",
    "make_certs",
    "role_of_process",
    "secure_bus_config",
    "secure_endpoint",
    "secure_router_args",
    "watch_zenoh_log",
]

log = logging.getLogger(__name__)

SECURE_CLIENT_TEMPLATE = CONFIG_DIR / "zenoh-secure.json5"
SECURE_ROUTER_TEMPLATE = CONFIG_DIR / "zenoh-secure-router.json5"

#: Every role that gets a client certificate. ``launcher`` is the supervisor's own session
#: (process table on /diagnostics, health from liveliness); ``operator`` is a person's tools
#: (``curbside topic``, goals, the e-stop); ``driver`` is the simulator or a real robot's drivers.
ROLES: tuple[str, ...] = (
    "planner",
    "driver",
    "slam",
    "perception",
    "mapper",
    "recorder",
    "operator",
    "launcher",
)

#: The role of each process of ``config/stack.yaml`` whose name is not itself a role.
PROCESS_ROLES: dict[str, str] = {"sim": "driver", "simulator": "driver", "replay": "driver"}

#: Where ``curbside certs`` writes and ``curbside up --secure`` looks by default: under runs/,
#: which git ignores, so that private keys are never committed.
DEFAULT_CERTS_DIR = REPO_ROOT / "runs" / "certs"
ROUTER_COMMON_NAME = "router"
ROUTER_HOSTS: tuple[str, ...] = ("127.0.0.1", "::1", "localhost")


@dataclass(frozen=True)
class CertPaths:
    """Where ``make_certs`` wrote everything."""

    out_dir: Path
    ca_cert: Path
    router_cert: Path
    router_key: Path
    router_config: Path
    client_certs: dict[str, tuple[Path, Path]]  # role -> (certificate, private key)
    client_configs: dict[str, Path]  # role -> zenoh-<role>.json5


# ---------------------------------------------------------------------------------------------
# Certificates


def _name(common_name: str) -> x509.Name:
    return x509.Name(
        [
            x509.NameAttribute(NameOID.ORGANIZATION_NAME, "curbside"),
            x509.NameAttribute(NameOID.COMMON_NAME, common_name),
        ]
    )


def _key() -> ec.EllipticCurvePrivateKey:
    return ec.generate_private_key(ec.SECP256R1())


def _write_key(key: ec.EllipticCurvePrivateKey, path: Path) -> None:
    pem = key.private_bytes(
        serialization.Encoding.PEM,
        serialization.PrivateFormat.PKCS8,
        serialization.NoEncryption(),
    )
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(pem)


def _write_cert(cert: x509.Certificate, path: Path) -> None:
    path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))


def _san(hosts: tuple[str, ...] | list[str]) -> x509.SubjectAlternativeName:
    names: list[x509.GeneralName] = []
    for h in hosts:
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            names.append(x509.DNSName(h))
    return x509.SubjectAlternativeName(names)


def _issue(
    common_name: str,
    key: ec.EllipticCurvePrivateKey,
    ca_key: ec.EllipticCurvePrivateKey,
    ca_name: x509.Name,
    hosts: tuple[str, ...] | list[str],
    usages: list[x509.ObjectIdentifier],
    now: dt.datetime,
    days: int,
) -> x509.Certificate:
    ca_ski = x509.SubjectKeyIdentifier.from_public_key(ca_key.public_key())
    return (
        x509.CertificateBuilder()
        .subject_name(_name(common_name))
        .issuer_name(ca_name)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5))
        .not_valid_after(now + dt.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=True,
                content_commitment=False,
                key_encipherment=False,
                data_encipherment=False,
                key_agreement=False,
                key_cert_sign=False,
                crl_sign=False,
                encipher_only=False,
                decipher_only=False,
            ),
            critical=True,
        )
        .add_extension(x509.ExtendedKeyUsage(usages), critical=False)
        .add_extension(_san(hosts), critical=False)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .add_extension(
            x509.AuthorityKeyIdentifier.from_issuer_subject_key_identifier(ca_ski), critical=False
        )
        .sign(ca_key, hashes.SHA256())
    )


def make_certs(
    out_dir: str | Path,
    roles: tuple[str, ...] | list[str] = ROLES,
    router_hosts: tuple[str, ...] | list[str] = ROUTER_HOSTS,
    days: int = 365,
    ca_name: str = "curbside CA",
) -> CertPaths:
    """Make a CA, a router certificate and one client certificate per role in ``out_dir``.

    Also writes the router's and each role's Zenoh config (see the module docstring). Private
    keys are PKCS#8 PEM, readable by their owner only. An existing directory is overwritten:
    a fresh CA invalidates every certificate of the previous one.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    now = dt.datetime.now(dt.UTC)
    ca_key = _key()
    ca_subject = _name(ca_name)
    ca_cert = (
        x509.CertificateBuilder()
        .subject_name(ca_subject)
        .issuer_name(ca_subject)
        .public_key(ca_key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5))
        .not_valid_after(now + dt.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=True,
                content_commitment=False,
                key_encipherment=False,
                data_encipherment=False,
                key_agreement=False,
                key_cert_sign=True,
                crl_sign=True,
                encipher_only=False,
                decipher_only=False,
            ),
            critical=True,
        )
        .add_extension(
            x509.SubjectKeyIdentifier.from_public_key(ca_key.public_key()), critical=False
        )
        .sign(ca_key, hashes.SHA256())
    )
    ca_path = out / "ca.pem"
    _write_cert(ca_cert, ca_path)
    # the CA key is kept so that `curbside certs` could add a role later; it signs nothing else
    _write_key(ca_key, out / "ca.key")

    server = [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]
    router_key = _key()
    router_cert = _issue(
        ROUTER_COMMON_NAME, router_key, ca_key, ca_subject, router_hosts, server, now, days
    )
    router_cert_path, router_key_path = out / "router.pem", out / "router.key"
    _write_cert(router_cert, router_cert_path)
    _write_key(router_key, router_key_path)

    clients: dict[str, tuple[Path, Path]] = {}
    configs: dict[str, Path] = {}
    for role in roles:
        key = _key()
        cert = _issue(
            role, key, ca_key, ca_subject, [role], [ExtendedKeyUsageOID.CLIENT_AUTH], now, days
        )
        cpath, kpath = out / f"{role}.pem", out / f"{role}.key"
        _write_cert(cert, cpath)
        _write_key(key, kpath)
        clients[role] = (cpath, kpath)
        configs[role] = write_client_config(out / f"zenoh-{role}.json5", ca_path, cpath, kpath)
    router_config = write_router_config(
        out / "zenoh-router.json5", ca_path, router_cert_path, router_key_path
    )
    log.info("certificates for %s and the router written to %s", ", ".join(roles), out)
    return CertPaths(
        out, ca_path, router_cert_path, router_key_path, router_config, clients, configs
    )


def issue_client_cert(certs_dir: str | Path, role: str, days: int = 365) -> tuple[Path, Path]:
    """Sign one more client certificate with the CA of ``certs_dir`` (e.g. a new role).

    The router admits it (same CA), and its access-control rules give a common name they do
    not list nothing at all. Writes ``<role>.pem``, ``<role>.key`` and ``zenoh-<role>.json5``.
    """
    out = Path(certs_dir)
    try:
        ca_cert = x509.load_pem_x509_certificate((out / "ca.pem").read_bytes())
        ca_key = serialization.load_pem_private_key((out / "ca.key").read_bytes(), None)
    except (OSError, ValueError) as exc:
        raise ConfigError(f"{out}: no usable CA ({exc}); run `curbside certs` first") from exc
    if not isinstance(ca_key, ec.EllipticCurvePrivateKey):
        raise ConfigError(f"{out / 'ca.key'}: not an EC key")
    key = _key()
    now = dt.datetime.now(dt.UTC)
    cert = _issue(
        role, key, ca_key, ca_cert.subject, [role], [ExtendedKeyUsageOID.CLIENT_AUTH], now, days
    )
    cpath, kpath = out / f"{role}.pem", out / f"{role}.key"
    _write_cert(cert, cpath)
    _write_key(key, kpath)
    write_client_config(out / f"zenoh-{role}.json5", out / "ca.pem", cpath, kpath)
    return cpath, kpath


# ---------------------------------------------------------------------------------------------
# Zenoh configs


def _fill(template: Path, values: dict[str, Any], path: Path) -> Path:
    """``template`` with ``values`` inserted (zenoh key paths), written to ``path`` as JSON.

    The template is parsed by zenoh itself, so a typo in it fails here, not at start-up.
    """
    try:
        conf = zenoh.Config.from_file(str(template))
        for key, value in values.items():
            conf.insert_json5(key, json.dumps(value))
        text = str(conf)
        zenoh.Config.from_json5(text)  # what we write must load
    except zenoh.ZError as exc:
        raise ConfigError(f"{template}: invalid zenoh config: {exc}") from exc
    path.write_text(text + "\n")
    return path


def write_client_config(path: Path, ca: Path, cert: Path, key: Path) -> Path:
    """The secure client profile with one role's certificate."""
    return _fill(
        SECURE_CLIENT_TEMPLATE,
        {
            "transport/link/tls/root_ca_certificate": str(ca.resolve()),
            "transport/link/tls/connect_certificate": str(cert.resolve()),
            "transport/link/tls/connect_private_key": str(key.resolve()),
        },
        path,
    )


def write_router_config(path: Path, ca: Path, cert: Path, key: Path) -> Path:
    """The secure router profile (TLS, mTLS, access control) with its certificate."""
    return _fill(
        SECURE_ROUTER_TEMPLATE,
        {
            "transport/link/tls/root_ca_certificate": str(ca.resolve()),
            "transport/link/tls/listen_certificate": str(cert.resolve()),
            "transport/link/tls/listen_private_key": str(key.resolve()),
        },
        path,
    )


def secure_endpoint(endpoint: str) -> str:
    """The TLS endpoint at the same address: ``tcp/127.0.0.1:7447`` -> ``tls/127.0.0.1:7447``."""
    proto, sep, rest = endpoint.partition("/")
    if not sep or proto not in ("tcp", "tls"):
        raise ConfigError(f"secure profile needs a tcp or tls endpoint, got '{endpoint}'")
    return f"tls/{rest}"


def role_of_process(name: str) -> str:
    """The certificate role a process of the stack runs as (its name, or ``PROCESS_ROLES``)."""
    role = PROCESS_ROLES.get(name, name)
    if role not in ROLES:
        raise ConfigError(
            f"process '{name}' has no role in the secure profile (roles: {', '.join(ROLES)}); "
            "add it to stack.security.PROCESS_ROLES"
        )
    return role


def _client_config_path(certs_dir: Path, role: str) -> Path:
    if role not in ROLES:
        raise ConfigError(f"unknown role '{role}' (roles: {', '.join(ROLES)})")
    path = certs_dir / f"zenoh-{role}.json5"
    if not path.exists():
        raise ConfigError(f"{path}: missing; run `curbside certs --out {certs_dir}` first")
    return path


def secure_bus_config(
    role: str, certs_dir: str | Path, endpoint: str | None = None, domain_id: int = 0
) -> BusConfig:
    """A ``BusConfig`` for a session of ``role``: a TLS client presenting that role's cert."""
    path = _client_config_path(Path(certs_dir), role)
    connect = [secure_endpoint(endpoint)] if endpoint else []
    return BusConfig(config_path=str(path), connect=connect, mode="client", domain_id=domain_id)


def secure_router_args(certs_dir: str | Path, endpoint: str) -> list[str]:
    """Arguments of ``python -m stack.router`` for the secure router on ``endpoint``."""
    path = Path(certs_dir) / "zenoh-router.json5"
    if not path.exists():
        raise ConfigError(f"{path}: missing; run `curbside certs --out {certs_dir}` first")
    return ["--config", str(path), "--listen", secure_endpoint(endpoint)]


@dataclass(frozen=True)
class SecureProfile:
    """What the supervisor needs to start the stack under ``--secure``."""

    certs_dir: Path

    def __post_init__(self) -> None:
        missing = [
            p.name
            for p in [self.certs_dir / "zenoh-router.json5"]
            + [self.certs_dir / f"zenoh-{r}.json5" for r in ROLES]
            if not p.exists()
        ]
        if missing:
            raise ConfigError(
                f"{self.certs_dir}: missing {', '.join(missing)}; "
                f"run `curbside certs --out {self.certs_dir}` first"
            )

    def endpoint(self, endpoint: str) -> str:
        return secure_endpoint(endpoint)

    def router_args(self, endpoint: str) -> list[str]:
        return secure_router_args(self.certs_dir, endpoint)

    def process_args(self, name: str) -> list[str]:
        """Bus flags for process ``name``: its role's config, as a client."""
        path = _client_config_path(self.certs_dir, role_of_process(name))
        return ["--config", str(path), "--mode", "client"]

    def bus_config(self, role: str, endpoint: str) -> BusConfig:
        return secure_bus_config(role, self.certs_dir, endpoint)


# ---------------------------------------------------------------------------------------------
# Denials in the router's log
#
# zenoh 1.10 logs every access-control decision at TRACE on one target, and nothing at a higher
# level; rejected TLS handshakes (no certificate, one of another CA) at WARN on zenoh_link_tls.
# It writes its log to the process's standard output. The watcher reads those lines from a pipe
# and keeps what matters: each denied attempt becomes a WARNING of this module's logger (once
# per subject, action and key; repeats are counted), the TRACE lines of allowed messages are
# dropped, and every other line passes through to the real standard output.
#
# Declaring a key expression makes the router evaluate every action on it at once (a burst of
# decisions on one key within microseconds, a dozen lines); those are not attempts. A message
# on a declared key is decided from the cache ("Using cached result: ..."); a message on an
# undeclared key is decided alone. So a lone decision or a cached one is an attempt, a burst is
# a declaration.

ACL_LOG_TARGET = "zenoh::net::routing::interceptor::access_control"
ROUTER_RUST_LOG = f"warn,{ACL_LOG_TARGET}=trace"
_ANSI = re.compile(r"\x1b\[[0-9;]*m")
_DECISION = re.compile(
    r"(?P<cached>Using cached result: )?(?P<zid>[0-9a-f]+)(?: on (?P<subject>\S+))? "
    r"is (?P<verdict>authorized|unauthorized) to (?P<action>.+?) \((?P<flow>ingress|egress)\) "
    r"on (?P<key>\S+)"
)
_CN = re.compile(r"CertCommonName\(([^)]*)\)")
_USER = re.compile(r"Username\(([^)]*)\)")
_TLS_WARN = re.compile(r"\b(?:WARN|ERROR)\b.*zenoh_link_tls\S*: (?P<msg>.*?)(?:\. Hint:.*)?$")
_UNMATCHED = re.compile(r"(?P<zid>[0-9a-f]+) did not match any configured ACL subject")
_BURST = 3  # decisions on one key at once: a declaration, not an attempt


@dataclass(frozen=True)
class Denial:
    """One denied attempt: who (certificate common name or user), what, where."""

    subject: str
    zid: str
    action: str
    flow: str
    key: str


@dataclass
class ZenohLogWatcher:
    """Turns zenoh's log lines into denial and rejection counts (``feed`` is pure parsing)."""

    window_s: float = 0.05
    denials: collections.Counter[Denial] = field(default_factory=collections.Counter)
    rejections: collections.Counter[str] = field(default_factory=collections.Counter)
    declarations: int = 0
    unmatched: set[str] = field(default_factory=set)  # zids that match no subject
    _subjects: dict[str, str] = field(default_factory=dict)
    _pending: dict[tuple[str, str], tuple[float, list[Any]]] = field(default_factory=dict)

    def _subject(self, zid: str) -> str:
        return self._subjects.get(zid, f"zid {zid}")

    def _attempt(self, m: re.Match[str], out: list[Denial]) -> None:
        if m["verdict"] != "unauthorized":
            return
        d = Denial(self._subject(m["zid"]), m["zid"], m["action"], m["flow"], m["key"])
        self.denials[d] += 1
        out.append(d)

    def flush(self, now_s: float, force: bool = False) -> list[Denial]:
        """Decide the groups of fresh decisions older than ``window_s``: attempts or a burst."""
        out: list[Denial] = []
        for k in [k for k, (t, _) in self._pending.items() if force or now_s - t >= self.window_s]:
            _, group = self._pending.pop(k)
            if len(group) >= _BURST:
                self.declarations += 1
                continue
            for m in group:
                self._attempt(m, out)
        return out

    def feed(self, line: str, now_s: float) -> tuple[list[Denial], str | None, bool]:
        """Parse one log line read at ``now_s``.

        Returns (new denied attempts, a notice to log or None, whether to drop the line: the
        access-control trace is dropped, everything else passes through).
        """
        line = _ANSI.sub("", line).rstrip("\n")
        out = self.flush(now_s)
        if ACL_LOG_TARGET in line:
            m = _DECISION.search(line)
            if m is None:
                u = _UNMATCHED.search(line)
                if u is None:
                    return out, None, True
                self.unmatched.add(u["zid"])
                return (
                    out,
                    (
                        f"access denied: client zid {u['zid']} matches no subject of the rules "
                        "(its certificate names no listed role); everything it sends is denied"
                    ),
                    True,
                )
            if m["subject"]:
                cn, user = _CN.search(m["subject"]), _USER.search(m["subject"])
                self._subjects[m["zid"]] = (cn or user)[1] if (cn or user) else m["subject"]
            if m["cached"]:
                self._attempt(m, out)
            else:
                self._pending.setdefault((m["zid"], m["key"]), (now_s, []))[1].append(m)
            return out, None, True
        t = _TLS_WARN.search(line)
        if t is not None:
            self.rejections[t["msg"]] += 1
            return out, f"rejected a TLS connection: {t['msg']}", False
        return out, None, False


_watcher: ZenohLogWatcher | None = None
_watch_lock = threading.Lock()


def watch_zenoh_log(rust_log: str = ROUTER_RUST_LOG) -> ZenohLogWatcher:
    """Start zenoh's log in this process with denials reported through ``logging``.

    Call once, before opening the session (the router does). ``RUST_LOG``, when set, is kept
    and the access-control directive appended. Idempotent: later calls return the same watcher.
    """
    global _watcher
    with _watch_lock:
        if _watcher is not None:
            return _watcher
        watcher = ZenohLogWatcher()
        env = os.environ.get("RUST_LOG")
        os.environ["RUST_LOG"] = f"{env},{ACL_LOG_TARGET}=trace" if env else rust_log
        read_fd, write_fd = os.pipe()
        real_stdout = os.dup(1)
        with contextlib.suppress(Exception):
            sys.stdout.flush()
        os.dup2(write_fd, 1)
        os.close(write_fd)
        thread = threading.Thread(
            target=_pump, args=(watcher, read_fd, real_stdout), name="zenoh-log", daemon=True
        )
        thread.start()
        zenoh.init_log_from_env_or("warn")
        _watcher = watcher
        return watcher


def _report(denials: list[Denial], watcher: ZenohLogWatcher) -> None:
    for d in denials:
        n = watcher.denials[d]
        if n == 1:
            log.warning(
                "access denied: %s may not %s (%s) on %s; further attempts are counted",
                d.subject,
                d.action,
                d.flow,
                d.key,
            )
        elif n in (10, 100, 1000) or n % 10000 == 0:
            log.warning("access denied: %s %s on %s, %d attempts", d.subject, d.action, d.key, n)


def _pump(watcher: ZenohLogWatcher, read_fd: int, real_stdout: int) -> None:
    """The watcher's thread: split the pipe into lines, report, pass the rest through."""
    buf = b""
    while True:
        ready, _, _ = select.select([read_fd], [], [], 0.1)
        now = time.monotonic()
        if not ready:
            _report(watcher.flush(now), watcher)
            continue
        chunk = os.read(read_fd, 65536)
        if not chunk:
            break
        buf += chunk
        *lines, buf = buf.split(b"\n")
        for raw in lines:
            denials, notice, drop = watcher.feed(raw.decode("utf-8", "replace"), now)
            _report(denials, watcher)
            if notice is not None:
                # a bare TCP probe of the port (the supervisor's readiness check) is no attack
                level = logging.DEBUG if notice.endswith("handshake eof") else logging.WARNING
                log.log(level, "%s", notice)
            if not drop:
                os.write(real_stdout, raw + b"\n")


# ---------------------------------------------------------------------------------------------
# `curbside certs`


def cmd_certs(args: argparse.Namespace) -> int:
    roles = tuple(args.roles) if args.roles else ROLES
    if args.days < 1:
        raise ConfigError(f"--days must be at least 1, got {args.days}")
    unknown = sorted(set(roles) - set(ROLES))
    if unknown:
        raise ConfigError(f"unknown role(s) {unknown}; roles are {', '.join(ROLES)}")
    paths = make_certs(args.out, roles=roles, days=args.days)
    print(f"CA            {paths.ca_cert}")
    print(f"router        {paths.router_cert}  config {paths.router_config}")
    for role in roles:
        print(f"{role:<14}{paths.client_certs[role][0]}  config {paths.client_configs[role]}")
    return 0


def add_cli(subparsers: Any) -> None:
    """Register ``curbside certs --out DIR [--days N] [--roles ...]``."""
    p = subparsers.add_parser("certs", help="make the secure profile's CA, certificates, configs")
    p.add_argument(
        "--out", type=Path, default=DEFAULT_CERTS_DIR, help=f"output folder ({DEFAULT_CERTS_DIR})"
    )
    p.add_argument("--days", type=int, default=365, help="validity of every certificate")
    p.add_argument("--roles", nargs="*", default=None, help=f"default: {' '.join(ROLES)}")
    p.set_defaults(func=cmd_certs)
