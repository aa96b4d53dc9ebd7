"""Typed overrides for frozen config dataclasses: ``key=value`` strings from the CLI or a config file.

Keys are locked: a misspelled key fails with the close matches instead of being silently ignored.
"""
from __future__ import annotations

import dataclasses
import json
import typing
from pathlib import Path
from typing import Any, Mapping

from bench.errors import UserError, close_matches

EXAMPLE_OBJECT = ('write it as a JSON object: {"dmc": 5, ...} for a per-suite setting, {"weights": "PATH"} for an '
                  "encoder's settings")


def _coerce(value: Any, hint: Any, key: str) -> Any:
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if origin is typing.Union or (origin is not None and str(origin) == "<class 'types.UnionType'>"):
        non_none = [a for a in args if a is not type(None)]
        if value is None or (isinstance(value, str) and value.lower() in ("none", "null")):
            return None
        return _coerce(value, non_none[0], key)
    if origin is typing.Literal:
        if value not in args:
            raise UserError(f"bad value {value!r} for {key}", f"choose one of: {', '.join(map(str, args))}")
        return value
    if hint in (tuple, list, dict):
        origin = hint
    if origin in (tuple, list):
        items = value
        if isinstance(value, str) and value.strip().startswith("["):  # JSON's list syntax, as a config file's
            try:
                items = json.loads(value)
            except json.JSONDecodeError as e:
                raise UserError(f"bad value {value!r} for {key}: not a JSON list",
                                "write it comma-separated (e.g. 0,1,2) or as a JSON list ([0, 1, 2])") from e
        elif isinstance(value, str):
            items = [v for v in value.split(",") if v.strip() != ""]
        elif not isinstance(value, (list, tuple)):  # a config file's scalar: one item
            items = [value]
        inner = args[0] if args else str
        return tuple(_coerce(v, inner, key) for v in items)
    if origin is dict:
        if isinstance(value, str):
            try:
                value = json.loads(value)
            except json.JSONDecodeError as e:
                raise UserError(f"bad value {value!r} for {key}: not a JSON object", EXAMPLE_OBJECT) from e
        if not isinstance(value, Mapping):
            raise UserError(f"bad value {value!r} for {key}: not a mapping", EXAMPLE_OBJECT)
        return dict(value)
    try:
        if hint is bool:
            if isinstance(value, bool):
                return value
            if str(value).lower() in ("1", "true", "yes", "on"):
                return True
            if str(value).lower() in ("0", "false", "no", "off"):
                return False
            raise ValueError(value)
        if hint is int:
            if isinstance(value, bool) or (isinstance(value, float) and not value.is_integer()):
                raise ValueError(value)  # a config file's true is not 1 epoch
            return int(value)
        if hint is float:
            if isinstance(value, bool):
                raise ValueError(value)
            return float(value)
        if hint is str:
            return str(value)
    except (TypeError, ValueError) as e:
        kind = {"int": "an integer", "float": "a number", "bool": "true or false", "str": "a string"}.get(
            hint.__name__, f"a {hint.__name__}")
        raise UserError(f"bad value {value!r} for {key}", f"it must be {kind}") from e
    return value


def override(config: Any, values: Mapping[str, Any], where: str = "") -> Any:
    """Return a copy of the frozen dataclass ``config`` with ``values`` (strings or typed) applied."""
    if not values:
        return config
    hints = typing.get_type_hints(type(config))
    names = [f.name for f in dataclasses.fields(config) if f.init and f.name != "name"]
    changes = {}
    for key, value in values.items():
        label = f"{where}{key}"
        if key == "name":  # what the config is found by (and records are filed under), not a setting of it
            raise UserError(f"{label!r} cannot be set: it is the name the config is registered under",
                            "pick another entry by its own flag instead (--profile, --method, --cond, --encoder)")
        if key not in names:
            near = close_matches(key, names)
            hint = f"did you mean {', '.join(near)}? " if near else ""
            raise UserError(f"unknown setting {label!r}", f"{hint}valid settings: {', '.join(names)}" if names
                            else f"{where.rstrip('.') or 'it'} ({type(config).__name__}) has no settings")
        changes[key] = _coerce(value, hints[key], label)
    return dataclasses.replace(config, **changes)


def parse_assignments(items: list[str] | None) -> dict[str, str]:
    """``["profile.epochs=5", "encoder.timestep=100"]`` -> ``{"profile.epochs": "5", ...}``."""
    out: dict[str, str] = {}
    for item in items or []:
        if "=" not in item:
            raise UserError(f"bad --set {item!r}", "write it as --set section.key=value, e.g. --set profile.epochs=5")
        key, value = item.split("=", 1)
        out[key.strip()] = value.strip()
    return out


def load_config_file(path: str | Path) -> dict[str, Any]:
    """A JSON or YAML file of sections: ``{"profile": {"epochs": 5}, "encoder": {"timestep": 100}}``."""
    path = Path(path)
    if not path.exists():
        raise UserError(f"config file {str(path)!r} not found", "give the path of a .json or .yaml file")
    if not path.is_file():
        raise UserError(f"config file {str(path)!r} is a folder, not a file", "give the path of a .json or .yaml file")
    if path.suffix.lower() not in (".json", ".yaml", ".yml"):
        raise UserError(f"config file {str(path)!r} is not .json or .yaml", "write the settings as JSON or YAML "
                        'sections, e.g. {"profile": {"epochs": 5}}, in a file named *.json or *.yaml')
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise UserError(f"cannot read config file {str(path)!r}: {e}", "give a readable .json or .yaml text file") from e
    try:
        if path.suffix.lower() in (".yaml", ".yml"):
            import yaml

            data = yaml.safe_load(text)
        else:
            data = json.loads(text)
    except Exception as e:  # noqa: BLE001 - any parse error is the user's file
        mark = getattr(e, "problem_mark", None)  # YAML's errors span lines: the problem and where, in one
        why = f"{getattr(e, 'problem', None) or e} at line {mark.line + 1}, column {mark.column + 1}" if mark else \
            " ".join(str(e).split())
        raise UserError(f"config file {str(path)!r} does not parse: {why}", "fix its syntax") from e
    if not isinstance(data, dict):
        raise UserError(f"config file {str(path)!r} must hold a mapping of sections", 'e.g. {"profile": {"epochs": 5}}')
    flat: dict[str, Any] = {}
    for section, values in data.items():
        dotted = "." in str(section)
        if not dotted and not isinstance(values, dict):
            raise UserError(f"config file {str(path)!r}: section {section!r} is a {type(values).__name__}, not a mapping",
                            f'write it as {{"{section}": {{"key": value}}}} (or "{section}.key": value)')
        pairs = [(str(section), values)] if dotted else [(f"{section}.{k}", v) for k, v in values.items()]
        for key, value in pairs:  # "profile.demos": {...} is one setting whose value is a mapping
            if key in flat:
                raise UserError(f"config file {str(path)!r} sets {key!r} twice", "keep one of the two")
            flat[key] = value
    return flat


def split_sections(flat: Mapping[str, Any], sections: tuple[str, ...]) -> dict[str, dict[str, Any]]:
    out: dict[str, dict[str, Any]] = {s: {} for s in sections}
    for key, value in flat.items():
        section, _, rest = key.partition(".")
        if not rest or section not in sections:
            raise UserError(f"unknown setting {key!r}", f"prefix it with one of: {', '.join(s + '.' for s in sections)}")
        out[section][rest] = value
    return out
