"""Typed configuration sections loaded from YAML.

Every process has one section (a pydantic model with defaults in code and units in field names).
Loading is strict: an unknown key, a wrong type or an out-of-range value raises ``ConfigError``
naming the file, the key path and the offending value, before any Zenoh session opens.
"""

from __future__ import annotations

import difflib
from pathlib import Path
from typing import Any, TypeVar

import yaml
from pydantic import BaseModel, ConfigDict, ValidationError

__all__ = ["ConfigError", "Section", "dump_yaml", "load_section", "load_yaml", "parse_section"]

S = TypeVar("S", bound="Section")


class ConfigError(ValueError):
    """A configuration file or value is invalid; the message names file, key and value."""


class Section(BaseModel):
    """Base of every config section: strict keys, validated on assignment, immutable."""

    model_config = ConfigDict(extra="forbid", frozen=True, validate_default=True)


def load_yaml(path: str | Path) -> dict[str, Any]:
    """Read a YAML mapping; errors name the file."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read config file ({exc.strerror})") from exc
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: invalid YAML: {exc}") from exc
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: top level must be a mapping, got {type(data).__name__}")
    return data


def _known_keys(model: type[BaseModel], loc: tuple[Any, ...]) -> list[str]:
    """Field names at a location inside a (possibly nested) model, for suggestions."""
    current: Any = model
    for part in loc[:-1]:
        field = current.model_fields.get(part) if isinstance(part, str) else None
        if field is None or not isinstance(field.annotation, type):
            return []
        if not issubclass(field.annotation, BaseModel):
            return []
        current = field.annotation
    return list(current.model_fields)


def _format_error(model: type[BaseModel], source: str, err: dict[str, Any]) -> str:
    loc = tuple(err.get("loc", ()))
    key = ".".join(str(p) for p in loc) or "<root>"
    value = err.get("input")
    if err.get("type") == "extra_forbidden":
        known = _known_keys(model, loc)
        close = difflib.get_close_matches(str(loc[-1]), known, n=1) if loc else []
        hint = f"; did you mean '{close[0]}'?" if close else ""
        return f"{source}: unknown key '{key}' (value {value!r}){hint}"
    return f"{source}: key '{key}' has invalid value {value!r}: {err.get('msg')}"


def parse_section(model: type[S], data: dict[str, Any] | None, source: str = "<config>") -> S:
    """Validate a mapping into a section, raising ``ConfigError`` with a specific message."""
    try:
        return model.model_validate(data or {})
    except ValidationError as exc:
        msgs = [_format_error(model, source, e) for e in exc.errors()]
        raise ConfigError("\n".join(msgs)) from None


def load_section(model: type[S], path: str | Path | None, key: str | None = None) -> S:
    """Load one section from a YAML file (optionally from a top-level ``key`` of it).

    ``path=None`` gives the defaults in code.
    """
    if path is None:
        return parse_section(model, {}, "defaults")
    data = load_yaml(path)
    source = str(path)
    if key is not None:
        if key not in data:
            return parse_section(model, {}, f"{path} [{key}]")
        data = data[key]
        source = f"{path} [{key}]"
        if not isinstance(data, dict):
            raise ConfigError(f"{source}: must be a mapping, got {type(data).__name__}")
    return parse_section(model, data, source)


def dump_yaml(section: BaseModel, path: str | Path) -> None:
    """Write the effective config of a run, so the run can be repeated."""
    Path(path).write_text(yaml.safe_dump(section.model_dump(mode="json"), sort_keys=False))
