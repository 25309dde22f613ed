"""Typed stage configurations, named presets and strict merging.

Each stage module defines a dataclass (fields documented with a docstring-style comment) with its
defaults. A preset is a YAML file shipped in the package (``mvs_pipeline/presets/``, read through
:mod:`importlib.resources`, so an installed wheel finds it as an editable install does) whose top-level
keys are stage names
(``sfm``, ``views``, ``depth``, ``fuse``, ``mesh``, ...) and whose values override that stage's defaults.
Unknown keys are an error that lists the valid ones. Every numeric option has its range in the
config class's ``BOUNDS`` table (:class:`Bounds`), checked by :func:`check_bounds` in ``__post_init__``,
so an out-of-range value is refused when the config is loaded, before any stage starts.
"""

from __future__ import annotations

import dataclasses
import difflib
import types
import typing
from importlib import resources
from importlib.resources.abc import Traversable
from pathlib import Path
from typing import Any, TypeVar

import yaml

from .errors import ConfigError

T = TypeVar("T")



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


def preset_dir() -> Traversable:
    """The folder of the shipped presets, wherever the package is installed."""
    return resources.files("mvs_pipeline") / "presets"


def preset_names() -> list[str]:
    """Names of the shipped presets (file stems of ``mvs_pipeline/presets/*.yaml``)."""
    return sorted(p.name[:-5] for p in preset_dir().iterdir() if p.name.endswith(".yaml"))


def preset_file(name: str) -> Traversable | None:
    """The shipped preset ``name`` (``fast`` or ``fast.yaml``), or None when there is none."""
    stem = name[:-5] if name.endswith(".yaml") else name
    if not stem or "/" in stem or "\\" in stem:
        return None
    path = preset_dir() / f"{stem}.yaml"
    return path if path.is_file() else None


def load_config_file(preset_or_path: str | Path | None) -> dict[str, Any]:
    """Read a preset name (e.g. ``fast``) or a YAML path into a dict of sections.

    A ``base:`` key names the file it extends: a path relative to the file, or a preset name (a
    ``base: train_synthetic.yaml`` that is not beside the file is the shipped preset of that name)."""
    data, _ = load_config_chain(preset_or_path)
    return data


def load_config_chain(preset_or_path: str | Path | None) -> tuple[dict[str, Any], list[tuple[str, dict]]]:
    """:func:`load_config_file` plus where each layer came from: ``(merged, [(origin, data), ...])``,
    base first, each origin ``preset NAME`` or ``file PATH``."""
    if preset_or_path is None:
        preset_or_path = "default"
    source: Path | Traversable
    path = Path(preset_or_path)
    if not path.suffix and not path.exists():
        found = preset_file(str(preset_or_path))
        if found is None:
            raise ConfigError(
                f"unknown config preset '{preset_or_path}'; presets: {', '.join(preset_names())}, "
                "or give a path to a YAML file"
            )
        source, origin = found, f"preset {preset_or_path}"
    else:
        if not path.is_file():
            raise ConfigError(f"config file not found: {path}")
        source, origin = path, f"file {path}"
    try:
        data = yaml.safe_load(source.read_text(encoding="utf-8")) or {}
    except yaml.YAMLError as exc:
        first = str(exc).splitlines()[0] if str(exc) else "parse error"
        raise ConfigError(f"config file {source} is not valid YAML: {first}") from None
    except OSError as exc:
        raise ConfigError(f"config file {source} cannot be read: {exc.strerror or exc}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"config file {source} must be a mapping of stage names to options")
    layers: list[tuple[str, dict]] = []
    base = data.pop("base", None)
    if base is not None:
        parent, layers = load_config_chain(_base_source(str(base), source))
        data_merged = merge_sections(parent, data)
    else:
        data_merged = data
    return data_merged, [*layers, (origin, data)]


def _base_source(base: str, child: Path | Traversable) -> str | Path:
    """Where ``base:`` points: a preset name as it is; a file name relative to the child file when it is
    there, else the shipped preset with that file name."""
    if Path(base).suffix == "":
        return base
    candidate = Path(base) if Path(base).is_absolute() else (
        Path(str(child)).parent / base if isinstance(child, Path) else None)
    if candidate is not None and candidate.is_file():
        return candidate
    if preset_file(Path(base).name) is not None:
        return Path(base).name[:-5] if base.endswith(".yaml") else Path(base).stem
    return candidate if candidate is not None else base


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
        hint = nearest(unknown[0], valid)
        raise ConfigError(
            f"unknown section(s) {', '.join(unknown)} in {where}"
            + (f" (did you mean {hint}?)" if hint else "")
            + f"; valid sections: {', '.join(valid)}"
        )


def from_dict(cls: type[T], data: dict[str, Any] | None, where: str = "") -> T:
    """Build dataclass ``cls`` from defaults overridden by ``data``, checking keys and value types."""
    data = dict(data or {})
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(data) - set(fields))
    label = where or cls.__name__
    if unknown:
        hint = nearest(unknown[0], list(fields))
        raise ConfigError(
            f"unknown key(s) {', '.join(unknown)} in {label}"
            + (f" (did you mean {label}.{hint}?)" if hint else "")
            + f"; valid keys: {', '.join(sorted(fields))}"
        )
    hints = typing.get_type_hints(cls)
    kwargs = {name: _coerce(value, hints[name], f"{label}.{name}") for name, value in data.items()}
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"invalid {label}: {exc}") from None


def nearest(name: str, choices: list[str]) -> str | None:
    """The valid name closest to a mistyped one, or None when nothing is close.

    >>> nearest("refien", ["refine", "refine_rounds", "method"])
    'refine'
    """
    close = difflib.get_close_matches(name, choices, n=1, cutoff=0.6)
    return close[0] if close else None


def field_defaults(cls: type) -> dict[str, Any]:
    """The default value of every field of config dataclass ``cls`` (as :func:`to_dict` writes them)."""
    return to_dict(cls())


def parse_value(cls: type, key: str, text: str, label: str) -> Any:
    """The value of ``--set SECTION.KEY=TEXT`` for field ``key`` of ``cls``: TEXT read as a YAML scalar
    or list (``3``, ``0.5``, ``false``, ``[1, 2]``, ``null``), or kept as the string when the field takes
    a string and YAML would read it as something else (``depth.adapt=on`` stays ``'on'``)."""
    hint = typing.get_type_hints(cls)[key]
    try:
        parsed = yaml.safe_load(text) if text.strip() else text
    except yaml.YAMLError:
        parsed = text
    try:
        return _coerce(parsed, hint, label)
    except ConfigError as first:
        if isinstance(parsed, str):
            raise
        try:
            return _coerce(text, hint, label)
        except ConfigError:
            raise first from None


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
