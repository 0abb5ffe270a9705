"""The secure profile: mutual TLS, access control by role, denials in the router's log.

A real secure router runs as a subprocess (``stack.router`` with the config ``curbside certs``
writes, and the log watcher on), on a free loopback port; sessions of the test connect to it
with the certificates of their roles, or with none, or with wrong ones.
"""

from __future__ import annotations

import argparse
import json
import os
import stat
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh
from cryptography import x509
from cryptography.x509.oid import NameOID

from stack import msgs, security
from stack.bus import Bus, BusConfig, ServiceError, data_key
from stack.config import ConfigError
from stack.launch import wait_for_port
from stack.paths import REPO_ROOT
from tests.conftest import free_port
from tests.waiting import wait_until

ROUTER_CODE = (
    "import sys\n"
    "from stack import security\n"
    "security.watch_zenoh_log()\n"
    "from stack.router import main\n"
    "sys.exit(main(sys.argv[1:]))\n"
)
TWIST = "geometry_msgs/msg/TwistStamped"


def _twist(x: float) -> Any:
    return msgs.from_dict(TWIST, {"twist": {"linear": {"x": x}}})


@pytest.fixture(scope="module")
def certs(tmp_path_factory: pytest.TempPathFactory) -> security.CertPaths:
    return security.make_certs(tmp_path_factory.mktemp("certs"))


@pytest.fixture(scope="module")
def rogue(tmp_path_factory: pytest.TempPathFactory) -> security.CertPaths:
    """Another CA with the same name and the same roles: wrong credentials that look right."""
    return security.make_certs(tmp_path_factory.mktemp("rogue"))


class RouterProc:
    def __init__(self, certs_dir: Path, log_path: Path) -> None:
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.tls = security.secure_endpoint(self.endpoint)
        self.log_path = log_path
        env = {k: v for k, v in os.environ.items() if k != "RUST_LOG"}
        env["PYTHONPATH"] = str(REPO_ROOT)
        self._log = open(log_path, "wb")  # noqa: SIM115
        self.proc = subprocess.Popen(
            [sys.executable, "-c", ROUTER_CODE, *security.secure_router_args(certs_dir, self.tls)],
            cwd=REPO_ROOT,
            env=env,
            stdout=self._log,
            stderr=subprocess.STDOUT,
        )
        if not wait_for_port(self.endpoint, 15.0):
            self.stop()
            raise RuntimeError(f"secure router did not come up:\n{self.log()}")

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")

    def wait_log(self, text: str, timeout_s: float = 5.0) -> bool:
        return wait_until(lambda: text in self.log(), timeout_s)

    def stop(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(5.0)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        self._log.close()


@pytest.fixture(scope="module")
def router(
    certs: security.CertPaths, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[RouterProc]:
    r = RouterProc(certs.out_dir, tmp_path_factory.mktemp("router") / "router.log")
    yield r
    r.stop()


def _bus(name: str, role: str, certs: security.CertPaths, router: RouterProc) -> Bus:
    return Bus(name, security.secure_bus_config(role, certs.out_dir, router.endpoint))


def _text_goal_handler(calls: list[str]) -> Any:
    def handler(req: Any) -> Any:
        calls.append(req.text)
        return msgs.from_dict(
            "curbside_msgs/srv/TextGoal_Response", {"accepted": True, "label": req.text}
        )

    return handler


# ---------------------------------------------------------------------------------------------
# Authorised processes work unchanged


def test_authorised_roles_round_trip(certs: security.CertPaths, router: RouterProc) -> None:
    got_cmd: list[float] = []
    got_estop: list[bool] = []
    calls: list[str] = []
    driver = _bus("sim", "driver", certs, router)
    planner = _bus("planner", "planner", certs, router)
    operator = _bus("operator_tool", "operator", certs, router)
    slam = _bus("slam", "slam", certs, router)
    try:
        driver.subscriber("/cmd_vel", callback=lambda r: got_cmd.append(r.message.twist.linear.x))
        planner.subscriber("/safety/estop", callback=lambda r: got_estop.append(r.message.data))
        imu_sub = slam.subscriber("/imu/data")
        planner.service("/goal/text", _text_goal_handler(calls))
        cmd = planner.publisher("/cmd_vel")
        estop = operator.publisher("/safety/estop")
        imu = driver.publisher("/imu/data")
        client = operator.client("/goal/text")
        self_client = planner.client("/goal/text")
        time.sleep(0.5)
        for i in range(5):
            cmd.publish(_twist(0.1 * (i + 1)))
        estop.publish(msgs.from_dict("std_msgs/msg/Bool", {"data": True}))
        imu.publish(msgs.to_imu(7, "imu", msgs.np.array([0.0, 0.0, 9.81]), msgs.np.zeros(3)))
        assert wait_until(lambda: len(got_cmd) == 5 and got_estop == [True])
        assert got_cmd == pytest.approx([0.1, 0.2, 0.3, 0.4, 0.5])
        item = imu_sub.recv(timeout_s=5.0)
        assert item is not None and item.message.linear_acceleration.z == 9.81
        reply = client.call(client.request(text="the library entrance"), timeout_s=5.0)
        assert reply.accepted and reply.label == "the library entrance"
        reply = self_client.call(self_client.request(text="the bike racks"), timeout_s=5.0)
        assert reply.accepted and calls == ["the library entrance", "the bike racks"]
    finally:
        for b in (slam, operator, planner, driver):
            b.close()


# ---------------------------------------------------------------------------------------------
# Roles without the right: samples never arrive, the attempt is in the router's log


def test_other_roles_cannot_command_or_call(certs: security.CertPaths, router: RouterProc) -> None:
    got_cmd: list[float] = []
    got_estop: list[bool] = []
    calls: list[str] = []
    driver = _bus("sim", "driver", certs, router)
    planner = _bus("planner", "planner", certs, router)
    perception = _bus("perception", "perception", certs, router)
    recorder = _bus("recorder", "recorder", certs, router)
    slam = _bus("slam", "slam", certs, router)
    try:
        cmd_sub = driver.subscriber(
            "/cmd_vel", callback=lambda r: got_cmd.append(r.message.twist.linear.x)
        )
        planner.subscriber("/safety/estop", callback=lambda r: got_estop.append(r.message.data))
        imu_sub = slam.subscriber("/imu/data")
        planner.service("/goal/text", _text_goal_handler(calls))
        bad_cmd = perception.publisher("/cmd_vel")
        bad_estop = perception.publisher("/safety/estop")
        bad_imu = perception.publisher("/imu/data")
        good_cmd = planner.publisher("/cmd_vel")
        bad_client = recorder.client("/goal/text")
        time.sleep(0.5)
        for _ in range(20):
            bad_cmd.publish(_twist(9.0))
            bad_estop.publish(msgs.from_dict("std_msgs/msg/Bool", {"data": True}))
            bad_imu.publish(msgs.to_imu(1, "imu", msgs.np.zeros(3), msgs.np.zeros(3)))
        # a raw put on a key of /cmd_vel that no publisher declared, with a valid attachment
        key = data_key(0, "/cmd_vel", TWIST, msgs.ros_type_hash(TWIST))
        perception.session.put(key, bytes(msgs.encode(_twist(8.0), TWIST)), attachment=b"\x01" * 33)
        with pytest.raises(ServiceError):
            bad_client.call(bad_client.request(text="drive into the road"), timeout_s=1.0)
        good_cmd.publish(_twist(0.25))  # after the bad ones: when it is in, they would be too
        assert wait_until(lambda: got_cmd == [0.25]), got_cmd
        time.sleep(0.3)
        assert got_cmd == [0.25] and cmd_sub.counters.received == 1
        assert got_estop == [] and calls == []
        assert imu_sub.try_recv() is None
        assert router.wait_log("access denied: perception may not Put (ingress) on 0/cmd_vel/")
        assert router.wait_log("access denied: perception may not Put (ingress) on 0/safety/estop")
        assert router.wait_log("access denied: perception may not Put (ingress) on 0/imu/data/")
        assert router.wait_log("access denied: recorder may not Query (ingress) on 0/goal/text/")
        log = router.log()
        # only attempts are reported, not the router's evaluation of declared keys
        assert "access denied: planner" not in log and "access denied: sim" not in log
        assert "access denied: driver" not in log and "access denied: slam" not in log
    finally:
        for b in (slam, recorder, perception, planner, driver):
            b.close()


def test_unlisted_common_name_gets_nothing(certs: security.CertPaths, router: RouterProc) -> None:
    """A certificate of our CA for a name the rules do not list: connected, but denied all."""
    cert, _key = security.issue_client_cert(certs.out_dir, "visitor")
    assert (
        x509.load_pem_x509_certificate(cert.read_bytes())
        .subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0]
        .value
        == "visitor"
    )
    got: list[float] = []
    driver = _bus("sim", "driver", certs, router)
    visitor = Bus(
        "visitor",
        BusConfig(
            config_path=str(certs.out_dir / "zenoh-visitor.json5"),
            connect=[router.tls],
            mode="client",
        ),
    )
    planner = _bus("planner", "planner", certs, router)
    try:
        driver.subscriber("/cmd_vel", callback=lambda r: got.append(r.message.twist.linear.x))
        bad = visitor.publisher("/cmd_vel")
        good = planner.publisher("/cmd_vel")
        time.sleep(0.5)
        for _ in range(10):
            bad.publish(_twist(5.0))
        good.publish(_twist(0.5))
        assert wait_until(lambda: got == [0.5]), got
        time.sleep(0.3)
        assert got == [0.5]
        zid = str(visitor.session.zid())
        assert router.wait_log(f"access denied: client zid {zid} matches no subject")
    finally:
        for b in (planner, visitor, driver):
            b.close()


# ---------------------------------------------------------------------------------------------
# No credentials, or wrong ones: no session at all, and the rejection is logged


def _client_config(
    path: Path, certs: security.CertPaths, values: dict[str, Any], router: RouterProc
) -> BusConfig:
    security._fill(security.SECURE_CLIENT_TEMPLATE, values, path)
    return BusConfig(config_path=str(path), connect=[router.tls], mode="client")


def test_without_or_with_wrong_credentials_no_session(
    certs: security.CertPaths,
    rogue: security.CertPaths,
    router: RouterProc,
    tmp_path: Path,
) -> None:
    got: list[float] = []
    calls: list[str] = []
    driver = _bus("sim", "driver", certs, router)
    planner = _bus("planner", "planner", certs, router)
    try:
        driver.subscriber("/cmd_vel", callback=lambda r: got.append(r.message.twist.linear.x))
        planner.service("/goal/text", _text_goal_handler(calls))
        ca = str(certs.ca_cert)
        attempts = {
            # plain TCP, the default profile, against the TLS port
            "plain": BusConfig(connect=[router.endpoint], mode="client"),
            # TLS that trusts our CA (it is public) but presents no certificate
            "no certificate": _client_config(
                tmp_path / "nocert.json5",
                certs,
                {
                    "transport/link/tls/root_ca_certificate": ca,
                    "transport/link/tls/enable_mtls": False,
                },
                router,
            ),
            # a 'planner' certificate of another CA
            "wrong CA": _client_config(
                tmp_path / "rogue.json5",
                certs,
                {
                    "transport/link/tls/root_ca_certificate": ca,
                    "transport/link/tls/connect_certificate": str(rogue.client_certs["planner"][0]),
                    "transport/link/tls/connect_private_key": str(rogue.client_certs["planner"][1]),
                },
                router,
            ),
            # our CA's planner certificate with another key
            "stolen certificate": _client_config(
                tmp_path / "stolen.json5",
                certs,
                {
                    "transport/link/tls/root_ca_certificate": ca,
                    "transport/link/tls/connect_certificate": str(certs.client_certs["planner"][0]),
                    "transport/link/tls/connect_private_key": str(rogue.client_certs["planner"][1]),
                },
                router,
            ),
        }
        for what, cfg in attempts.items():
            with pytest.raises(zenoh.ZError):
                intruder = Bus("planner", cfg)
                # not reached when the router refuses; if it were, it would try to command
                intruder.publisher("/cmd_vel").publish(_twist(9.0))
                intruder.close()
                pytest.fail(f"{what}: session opened")
        time.sleep(0.3)
        assert got == [] and calls == []
        assert router.wait_log("rejected a TLS connection: peer sent no certificates")
        assert router.wait_log("rejected a TLS connection: invalid peer certificate")
        assert router.wait_log("rejected a TLS connection: received corrupt message")
    finally:
        planner.close()
        driver.close()


# ---------------------------------------------------------------------------------------------
# The rules, checked against the registry (no router needed)


def _acl() -> dict[str, Any]:
    conf = zenoh.Config.from_file(str(security.SECURE_ROUTER_TEMPLATE))
    return json.loads(conf.get_json("access_control"))


def _allowed(acl: dict[str, Any], common_name: str, message: str, key: str) -> bool:
    """Whether an ingress ``message`` on ``key`` from ``common_name`` is explicitly allowed."""
    rules = {r["id"]: r for r in acl["rules"]}
    subjects = {
        s["id"] for s in acl["subjects"] if common_name in (s.get("cert_common_names") or [])
    }
    for policy in acl["policies"]:
        if not subjects & set(policy["subjects"]):
            continue
        for rid in policy["rules"]:
            r = rules[rid]
            if (
                r["permission"] == "allow"
                and message in r["messages"]
                and "ingress" in (r.get("flows") or ["ingress"])
                and any(zenoh.KeyExpr(k).includes(zenoh.KeyExpr(key)) for k in r["key_exprs"])
            ):
                return True
    return False


def test_rules_cover_the_registry_and_restrict_commands() -> None:
    acl = _acl()
    assert acl["enabled"] and acl["default_permission"] == "deny"
    listed = set(next(s for s in acl["subjects"] if s["id"] == "members")["cert_common_names"])
    assert listed == set(security.ROLES)
    sensors = {
        "/lidar/points",
        "/imu/data",
        "/camera/image_raw",
        "/camera/camera_info",
        "/camera/depth/image_raw",
        "/tf_static",
        "/clock",
    }
    for spec in msgs.TOPICS.values():
        key = data_key(3, spec.name, spec.type, msgs.ros_type_hash(spec.type))
        message = "query" if spec.service else "put"
        allowed = {r for r in security.ROLES if _allowed(acl, r, message, key)}
        assert allowed, f"no role may {message} {spec.name}"
        if spec.name == "/cmd_vel":
            assert allowed == {"planner"}
        elif spec.name == "/goal/text":
            assert allowed == {"planner", "operator"}
            served = {r for r in security.ROLES if _allowed(acl, r, "declare_queryable", key)}
            assert served == {"planner"}
        elif spec.name == "/safety/estop":
            assert allowed == {"planner", "operator"}
        elif spec.name in sensors:
            assert allowed == {"driver"}, spec.name
        elif spec.name == "/diagnostics":
            assert allowed == set(security.ROLES)
    # a key of another type or of a longer name on a restricted topic is restricted too
    assert not _allowed(acl, "perception", "put", "0/cmd_vel/x/y")
    assert not _allowed(acl, "visitor", "put", "0/diagnostics/x/y")


# ---------------------------------------------------------------------------------------------
# Certificates, configs, the supervisor's helpers, `curbside certs`


def test_certificates_chain_and_names(certs: security.CertPaths) -> None:
    ca = x509.load_pem_x509_certificate(certs.ca_cert.read_bytes())
    router_cert = x509.load_pem_x509_certificate(certs.router_cert.read_bytes())
    router_cert.verify_directly_issued_by(ca)
    san = router_cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert "localhost" in san.get_values_for_type(x509.DNSName)
    assert [str(ip) for ip in san.get_values_for_type(x509.IPAddress)][:1] == ["127.0.0.1"]
    assert set(certs.client_certs) == set(security.ROLES)
    for role, (cert_path, key_path) in certs.client_certs.items():
        cert = x509.load_pem_x509_certificate(cert_path.read_bytes())
        cert.verify_directly_issued_by(ca)
        assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == role
        assert stat.S_IMODE(key_path.stat().st_mode) == 0o600
        conf = zenoh.Config.from_file(str(certs.client_configs[role]))
        tls = json.loads(conf.get_json("transport/link/tls"))
        assert tls["connect_certificate"] == str(cert_path.resolve()) and tls["enable_mtls"]
        assert json.loads(conf.get_json("mode")) == "client"
    rconf = zenoh.Config.from_file(str(certs.router_config))
    assert json.loads(rconf.get_json("access_control/enabled")) is True


def test_profile_helpers(certs: security.CertPaths, tmp_path: Path) -> None:
    prof = security.SecureProfile(certs.out_dir)
    assert prof.endpoint("tcp/127.0.0.1:7447") == "tls/127.0.0.1:7447"
    args = prof.router_args("tcp/127.0.0.1:7447")
    assert args == ["--config", str(certs.router_config), "--listen", "tls/127.0.0.1:7447"]
    assert prof.process_args("sim") == [
        "--config",
        str(certs.client_configs["driver"]),
        "--mode",
        "client",
    ]
    assert prof.process_args("planner")[1] == str(certs.client_configs["planner"])
    cfg = prof.bus_config("launcher", "tcp/127.0.0.1:7447")
    assert cfg.mode == "client" and cfg.connect == ["tls/127.0.0.1:7447"]
    with pytest.raises(ConfigError, match="no role"):
        prof.process_args("teleop_joystick")
    with pytest.raises(ConfigError, match="curbside certs"):
        security.SecureProfile(tmp_path)
    with pytest.raises(ConfigError, match="tcp or tls"):
        security.secure_endpoint("udp/127.0.0.1:7447")


def test_certs_command(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    parser = argparse.ArgumentParser()
    security.add_cli(parser.add_subparsers(dest="cmd", required=True))
    args = parser.parse_args(["certs", "--out", str(tmp_path / "c"), "--roles", "planner"])
    assert args.func(args) == 0
    assert (tmp_path / "c" / "zenoh-planner.json5").exists()
    assert (tmp_path / "c" / "zenoh-router.json5").exists()
    assert not (tmp_path / "c" / "zenoh-driver.json5").exists()
    assert "planner" in capsys.readouterr().out
    bad = parser.parse_args(["certs", "--out", str(tmp_path / "d"), "--roles", "mallory"])
    with pytest.raises(ConfigError, match="unknown role"):
        bad.func(bad)
    bad = parser.parse_args(["certs", "--out", str(tmp_path / "d"), "--days", "0"])
    with pytest.raises(ConfigError, match="days"):
        bad.func(bad)


# ---------------------------------------------------------------------------------------------
# The log watcher's parsing (pure)

_ZID = "66fae3afcc0e106a2d4c8be596a5401c"
_SUBJ = f"{_ZID} on Interface(lo)+CertCommonName(perception)+Transport(Tls)+{_ZID}"
_PFX = "2026-01-01T00:00:00.000000Z TRACE rx-0 ThreadId(08) " + security.ACL_LOG_TARGET + ": "
_KEY = "0/cmd_vel/geometry_msgs::msg::dds_::TwistStamped_/RIHS01_ab"


def test_watcher_tells_attempts_from_declarations() -> None:
    w = security.ZenohLogWatcher(window_s=0.05)
    # a declaration: the router evaluates every action on the key at once
    burst = ["Put", "Delete", "Query", "Declare/Undeclare Queryable", "Liveliness Query"]
    for action in burst:
        denials, rejection, drop = w.feed(
            f"{_PFX}{_SUBJ} is unauthorized to {action} (ingress) on {_KEY}", 0.0
        )
        assert denials == [] and rejection is None and drop
    assert w.flush(1.0) == [] and w.declarations == 1
    # then each message on it is decided from the cache: an attempt, attributed to its name
    denials, _, _ = w.feed(
        f"{_PFX}Using cached result: {_ZID} is unauthorized to Put (ingress) on {_KEY}", 1.0
    )
    assert [(d.subject, d.action, d.flow, d.key) for d in denials] == [
        ("perception", "Put", "ingress", _KEY)
    ]
    # an allowed message is dropped silently
    denials, _, drop = w.feed(
        f"{_PFX}Using cached result: {_ZID} is authorized to Put (ingress) on x", 1.0
    )
    assert denials == [] and drop
    # a lone fresh decision (a query on an undeclared key) is an attempt, once its window passes
    q = f"{_PFX}{_SUBJ} is unauthorized to Query (ingress) on 0/goal/text/a/b"
    assert w.feed(q, 2.0)[0] == []
    late = w.flush(2.1)
    assert [d.action for d in late] == ["Query"] and w.denials[late[0]] == 1
    # TLS rejections pass through and are reported; other lines pass through untouched
    tls = "2026-01-01T00:00:00Z  WARN acc-0 zenoh_link_tls::unicast: peer sent no certificates."
    assert w.feed(tls + " Hint: x", 3.0) == (
        [],
        "rejected a TLS connection: peer sent no certificates",
        False,
    )
    unmatched = f"{_PFX}{_ZID} did not match any configured ACL subject. Default permission"
    denials, notice, drop = w.feed(unmatched, 3.0)
    assert denials == [] and drop and notice is not None and f"zid {_ZID} matches no" in notice
    assert w.unmatched == {_ZID}
    assert w.feed("2026 INFO something else", 3.0) == ([], None, False)
    assert w.feed("\x1b[2m" + _PFX + "garbage\x1b[0m", 3.0) == ([], None, True)


def test_watcher_thread_is_quiet_on_allowed_traffic() -> None:
    """The pump forwards denials and drops allowed decisions (run on a pipe, not fd 1)."""
    r, w_fd = os.pipe()
    out_r, out_w = os.pipe()
    watcher = security.ZenohLogWatcher(window_s=0.01)
    t = threading.Thread(target=security._pump, args=(watcher, r, out_w), daemon=True)
    t.start()
    lines = [f"{_PFX}Using cached result: {_ZID} is authorized to Put (ingress) on x"] * 50
    lines += [f"{_PFX}Using cached result: {_ZID} is unauthorized to Put (ingress) on {_KEY}"] * 3
    lines += ["plain line"]
    os.write(w_fd, ("\n".join(lines) + "\n").encode())
    os.close(w_fd)
    t.join(5.0)
    assert not t.is_alive()
    os.close(out_w)
    passed = os.read(out_r, 65536).decode()
    os.close(out_r)
    os.close(r)
    assert passed == "plain line\n"
    assert sum(watcher.denials.values()) == 3
