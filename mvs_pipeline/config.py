"""Typed stage configurations, named presets and strict merging.

Each stage module defines a dataclass (fields documented with a docstring-style comment) with its
defaults. A preset is a YAML file in ``configs/`` whose top-level keys are stage names
(``sfm``, ``views``, ``depth``, ``fuse``, ``mesh``, ...) and whose values override that stage's defaults.
Unknown keys are an error that lists the valid ones. Every numeric option has its range in the
config class's ``BOUNDS`` table (:class:`Bounds`), checked by :func:`check_bounds` in ``__post_init__``,
so an out-of-range value is refused when the config is loaded, before any stage starts.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from pathlib import Path
from typing import Any, TypeVar

import yaml

from .errors import ConfigError

T = TypeVar("T")

CONFIG_DIR = Path(__file__).resolve().parent.parent / "configs"


@dataclasses.dataclass(frozen=True)
class Bounds:
    """The valid range of a numeric option: ``lo <= v <= hi`` (strict with ``lo_open`` / ``hi_open``;
    None = unbounded), plus single special values in ``also`` (e.g. -1 = all cores).

    >>> Bounds(0, 1, hi_open=True).describe()
    'in [0, 1)'
    >>> Bounds(64, also=(-1,)).describe()
    '-1 or >= 64'
    """

    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False
    also: tuple[float, ...] = ()

    def ok(self, value: float) -> bool:
        if value in self.also:
            return True
        if self.lo is not None and (value <= self.lo if self.lo_open else value < self.lo):
            return False
        return not (self.hi is not None and (value >= self.hi if self.hi_open else value > self.hi))

    def describe(self) -> str:
        if self.lo is not None and self.hi is not None:
            text = f"in {'(' if self.lo_open else '['}{self.lo:g}, {self.hi:g}{')' if self.hi_open else ']'}"
        elif self.lo is not None:
            text = f"{'>' if self.lo_open else '>='} {self.lo:g}"
        elif self.hi is not None:
            text = f"{'<' if self.hi_open else '<='} {self.hi:g}"
        else:
            text = "any number"
        return " or ".join([*(f"{v:g}" for v in self.also), text])


def check_bounds(cfg: Any) -> None:
    """Raise ValueError naming the first field of ``cfg`` outside its ``BOUNDS`` entry."""
    for name, bounds in getattr(type(cfg), "BOUNDS", {}).items():
        value = getattr(cfg, name)
        if value is None:
            continue
        values = value if isinstance(value, (list, tuple)) else [value]
        for v in values:
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not bounds.ok(v):
                raise ValueError(f"{name} must be {bounds.describe()}, got {value!r}")


def preset_names() -> list[str]:
    """Names of the presets shipped in ``configs/`` (file stems)."""
    return sorted(p.stem for p in CONFIG_DIR.glob("*.yaml"))


def load_config_file(preset_or_path: str | Path | None) -> dict[str, Any]:
    """Read a preset name (e.g. ``fast``) or a YAML path into a dict of sections."""
    if preset_or_path is None:
        preset_or_path = "default"
    path = Path(preset_or_path)
    if not path.suffix and not path.exists():
        path = CONFIG_DIR / f"{preset_or_path}.yaml"
        if not path.exists():
            raise ConfigError(
                f"unknown config preset '{preset_or_path}'; presets: {', '.join(preset_names())}, "
                "or give a path to a YAML file"
            )
    if not path.is_file():
        raise ConfigError(f"config file not found: {path}")
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8")) or {}
    except yaml.YAMLError as exc:
        first = str(exc).splitlines()[0] if str(exc) else "parse error"
        raise ConfigError(f"config file {path} is not valid YAML: {first}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"config file {path} must be a mapping of stage names to options")
    base = data.pop("base", None)
    if base is not None:
        parent = load_config_file(base if Path(str(base)).suffix == "" else path.parent / str(base))
        data = merge_sections(parent, data)
    return data


def merge_sections(base: dict[str, Any], override: dict[str, Any]) -> dict[str, Any]:
    """Merge two section dicts one level deep: ``{**base[s], **override[s]}`` per section."""
    out = {k: dict(v) if isinstance(v, dict) else v for k, v in base.items()}
    for key, value in override.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = {**out[key], **value}
        else:
            out[key] = value
    return out


def check_sections(data: dict[str, Any], valid: list[str], where: str = "config") -> None:
    """Raise if ``data`` has top-level keys outside ``valid``."""
    unknown = sorted(set(data) - set(valid))
    if unknown:
        raise ConfigError(
            f"unknown section(s) {', '.join(unknown)} in {where}; valid sections: {', '.join(valid)}"
        )


def from_dict(cls: type[T], data: dict[str, Any] | None, where: str = "") -> T:
    """Build dataclass ``cls`` from defaults overridden by ``data``, checking keys and value types."""
    data = dict(data or {})
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(data) - set(fields))
    label = where or cls.__name__
    if unknown:
        raise ConfigError(
            f"unknown key(s) {', '.join(unknown)} in {label}; valid keys: {', '.join(sorted(fields))}"
        )
    hints = typing.get_type_hints(cls)
    kwargs = {name: _coerce(value, hints[name], f"{label}.{name}") for name, value in data.items()}
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"invalid {label}: {exc}") from None


def to_dict(cfg: Any) -> dict[str, Any]:
    """A dataclass config as a plain, YAML/JSON-serialisable dict."""
    return dataclasses.asdict(cfg)


def _coerce(value: Any, hint: Any, label: str) -> Any:
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _coerce(value, arg, label)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(errors[0] if errors else f"bad value for {label}: {value!r}")
    if origin is typing.Literal:
        if value not in args:
            raise ConfigError(f"bad value for {label}: {value!r}; expected one of {', '.join(map(repr, args))}")
        return value
    if origin in (list, tuple):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"bad value for {label}: {value!r}; expected a list")
        inner = args[0] if args else Any
        items = [_coerce(v, inner, label) for v in value]
        return tuple(items) if origin is tuple else items
    if origin is dict or hint is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"bad value for {label}: {value!r}; expected a mapping")
        return dict(value)
    if hint is Any:
        return value
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"bad value for {label}: {value!r}; expected true or false")
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"bad value for {label}: {value!r}; expected an integer")
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"bad value for {label}: {value!r}; expected a number")
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"bad value for {label}: {value!r}; expected a string")
        return value
    return value
