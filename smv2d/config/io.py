"""TOML dump / strict load of experiment configs and typed ``section.field=value`` overrides.

- ``to_toml(cfg)`` -> text; ``from_toml(text)`` -> config; dump -> load -> dump is byte-identical.
- Loading is strict: an unknown key is an error listing the valid keys of its section; a value of
  the wrong type names the field and the expected type. A key left out takes its default.
- ``apply_overrides(cfg, ["model.fusion=avg"])`` coerces each value to the field's type.
"""

from __future__ import annotations

import dataclasses
import functools
import sys
import typing
from pathlib import Path
from typing import Any, Iterable, Literal, Mapping

import tomli_w

from smv2d.config.schema import RETIRED_FIELDS, RETIRED_VALUES, SECTIONS, ExperimentConfig, field_docs, retired_message
from smv2d.errors import ConfigError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

HEADER = "# smv2d experiment config (load with `smv2d train FILE.toml`; keys left out take their defaults)\n"


@functools.cache
def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def type_name(tp: Any) -> str:
    """A readable name of a field type: `int`, `one of "a", "b"`, `list of 2 int`."""
    origin = typing.get_origin(tp)
    if origin is Literal:
        return "one of " + ", ".join(f'"{v}"' for v in typing.get_args(tp))
    if origin is tuple:
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return f"list of {args[0].__name__}"
        return f"list of {len(args)} {args[0].__name__}"
    return tp.__name__


def check_value(value: Any, tp: Any, where: str) -> Any:
    """Return ``value`` as type ``tp`` (lists become tuples, ints widen to float) or raise ConfigError."""

    def fail() -> typing.NoReturn:
        raise ConfigError(f"{where}: expected {type_name(tp)}, got {value!r} ({type(value).__name__})")

    origin = typing.get_origin(tp)
    if origin is Literal:
        if isinstance(value, str) and value in typing.get_args(tp):
            return value
        fail()
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            fail()
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            elem_types = [args[0]] * len(value)
        elif len(value) != len(args):
            fail()
        else:
            elem_types = list(args)
        return tuple(check_value(v, t, f"{where}[{i}]") for i, (v, t) in enumerate(zip(value, elem_types)))
    if tp is bool:
        if isinstance(value, bool):
            return value
        fail()
    if tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        fail()
    if tp is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        fail()
    if tp is str:
        if isinstance(value, str):
            return value
        fail()
    raise TypeError(f"unsupported config field type {tp!r} at {where}")  # a bug in schema.py


def _without_retired(values: Mapping[str, Any], section: str) -> dict[str, Any]:
    """``values`` less the retired keys set to today's behaviour; a retired key or value set otherwise is an error."""
    kept = {}
    for key, value in values.items():
        name = f"{section}.{key}"
        if name in RETIRED_FIELDS:
            if value != RETIRED_FIELDS[name][0]:
                raise ConfigError(retired_message(name))
            continue
        if name in RETIRED_VALUES and isinstance(value, str) and value in RETIRED_VALUES[name]:
            raise ConfigError(retired_message(name, value))
        kept[key] = value
    return kept


def _build_section(cls: type, values: Mapping[str, Any], section: str, base: Any = None) -> Any:
    names = [f.name for f in dataclasses.fields(cls)]
    values = _without_retired(values, section)
    unknown = [k for k in values if k not in names]
    if unknown:
        raise ConfigError(f"unknown key {section}.{unknown[0]}; valid keys of [{section}]: {', '.join(names)}")
    hints = _hints(cls)
    checked = {k: check_value(v, hints[k], f"{section}.{k}") for k, v in values.items()}
    return dataclasses.replace(base, **checked) if base is not None else cls(**checked)


def from_dict(data: Mapping[str, Any], base: ExperimentConfig | None = None) -> ExperimentConfig:
    """Build a config from nested plain values, strictly; keys left out come from ``base`` (or the defaults)."""
    base = base or ExperimentConfig()
    valid = ["name", *SECTIONS]
    unknown = [k for k in data if k not in valid]
    if unknown:
        raise ConfigError(f"unknown top-level key {unknown[0]!r}; valid keys: {', '.join(valid)}")
    kwargs: dict[str, Any] = {}
    if "name" in data:
        kwargs["name"] = check_value(data["name"], str, "name")
    for section, cls in SECTIONS.items():
        if section in data:
            if not isinstance(data[section], Mapping):
                raise ConfigError(f"[{section}] must be a table of keys, got {data[section]!r}")
            kwargs[section] = _build_section(cls, data[section], section, getattr(base, section))
    return dataclasses.replace(base, **kwargs)


def to_dict(cfg: ExperimentConfig) -> dict[str, Any]:
    """Nested plain values (tuples become lists), as written to TOML and stored in checkpoints."""

    def plain(v: Any) -> Any:
        return [plain(x) for x in v] if isinstance(v, tuple) else v

    out: dict[str, Any] = {"name": cfg.name}
    for section in SECTIONS:
        out[section] = {k: plain(v) for k, v in dataclasses.asdict(getattr(cfg, section)).items()}
    return out


def _toml_value(value: Any) -> str:
    """One TOML value; arrays stay on one line (tomli_w splits them one element per line)."""
    if isinstance(value, list):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    return tomli_w.dumps({"v": value})[len("v = ") :].rstrip("\n")


def to_toml(cfg: ExperimentConfig, comments: bool = True) -> str:
    """The config as TOML; with ``comments`` each key is preceded by its field's docstring."""
    data = to_dict(cfg)
    parts = [HEADER, f"name = {_toml_value(data['name'])}\n"]
    for section, cls in SECTIONS.items():
        docs = field_docs(cls) if comments else {}
        parts.append(f"\n[{section}]\n")
        for key, value in data[section].items():
            if key in docs:
                parts.append(f"# {docs[key]}\n")
            parts.append(f"{key} = {_toml_value(value)}\n")
    return "".join(parts)


def from_toml(text: str, source: str = "<string>", base: ExperimentConfig | None = None) -> ExperimentConfig:
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{source}: not valid TOML: {e}") from None
    try:
        return from_dict(data, base)
    except ConfigError as e:
        raise ConfigError(f"{source}: {e}") from None


def load(path: str | Path) -> ExperimentConfig:
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{path}: config file not found") from None
    except UnicodeDecodeError as e:
        raise ConfigError(
            f"{path}: not a text file (byte {e.start} is not UTF-8); a config is a TOML file (smv2d config show)"
        ) from None
    except OSError as e:
        raise ConfigError(f"{path}: cannot read config file: {e.strerror}") from None
    return from_toml(text, str(path))


def dump(cfg: ExperimentConfig, path: str | Path, comments: bool = True) -> Path:
    """Write the TOML atomically (temp file + rename)."""
    from smv2d.utils.io import atomic_write_text

    return atomic_write_text(Path(path), to_toml(cfg, comments))


def _field_type(key: str) -> tuple[str, str | None, Any]:
    parts = key.split(".")
    if parts == ["name"]:
        return "name", None, str
    if len(parts) != 2 or not all(parts):
        raise ConfigError(f"override key {key!r} must be section.field (sections: {', '.join(SECTIONS)}) or name")
    section, name = parts
    if section not in SECTIONS:
        raise ConfigError(f"unknown section {section!r} in {key!r}; valid sections: {', '.join(SECTIONS)}")
    cls = SECTIONS[section]
    hints = _hints(cls)
    if key in RETIRED_FIELDS:
        raise ConfigError(retired_message(key))
    if name not in hints:
        names = [f.name for f in dataclasses.fields(cls)]
        raise ConfigError(f"unknown key {key}; valid keys of [{section}]: {', '.join(names)}")
    return section, name, hints[name]


def parse_value(raw: str, tp: Any, where: str) -> Any:
    """Coerce a command-line string to the field type: TOML syntax, plus `704x256`, `1,2,3` and bare words."""
    raw = raw.strip()
    origin = typing.get_origin(tp)
    if tp is str or origin is Literal:
        if len(raw) >= 2 and raw[0] == raw[-1] and raw[0] in "'\"":
            raw = raw[1:-1]
        if where in RETIRED_VALUES and raw in RETIRED_VALUES[where]:
            raise ConfigError(retired_message(where, raw))
        return check_value(raw, tp, where)
    if tp is bool and raw.lower() in ("true", "false", "yes", "no", "on", "off", "1", "0"):
        return raw.lower() in ("true", "yes", "on", "1")
    if origin is tuple and not raw.startswith("["):
        raw = "[" + raw.replace("x", ",") + "]"
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        raise ConfigError(f"{where}: cannot read {raw!r} as {type_name(tp)}") from None
    return check_value(value, tp, where)


def set_fields(cfg: ExperimentConfig, values: Mapping[str, Any]) -> ExperimentConfig:
    """Return ``cfg`` with ``{"section.field": value}`` replaced (values type-checked): a one-line diff."""
    nested: dict[str, Any] = {}
    for key, value in values.items():
        section, name, tp = _field_type(key)
        if name is None:
            nested["name"] = check_value(value, tp, key)
        else:
            nested.setdefault(section, {})[name] = check_value(value, tp, key)
    return from_dict(nested, cfg)


def apply_overrides(cfg: ExperimentConfig, overrides: Iterable[str]) -> ExperimentConfig:
    """Apply ``--set section.field=value`` strings in order."""
    values: dict[str, Any] = {}
    for item in overrides:
        key, sep, raw = item.partition("=")
        if not sep:
            raise ConfigError(f"override {item!r} must look like section.field=value")
        key = key.strip()
        _, _, tp = _field_type(key)
        values[key] = parse_value(raw, tp, key)
    return set_fields(cfg, values)
