"""Typed configuration: one frozen dataclass per ``params.yaml`` section, strictly parsed.

Each library package defines the dataclass of its own section (e.g.
``m3tr.synth.config.GenerateConfig``); this module holds the machinery that turns a
section of ``params.yaml`` into such an object:

* unknown keys are an error naming the key path and listing the allowed keys;
* values are checked against the field's annotation (``int``, ``float``, ``str``,
  ``bool``, ``Literal[...]``, ``list[...]``, ``tuple[...]``, ``dict[str, ...]``,
  ``X | None`` and nested dataclasses);
* ranges and other constraints are declared on the field, e.g.
  ``pillar_channels: Annotated[int, Range(ge=4)] = 32``, and checked when the dataclass
  is built (a dataclass derived from :class:`Checked`); the error names the real key path,
  e.g. ``params.yaml:model.lidar.pillar_channels: must be >= 4, got 2``;
* a check that relates several fields stays in ``__post_init__`` and raises
  :class:`FieldError` naming the field, which :func:`from_dict` prefixes with the path;
* missing keys take the dataclass default;
* a number must be finite (``.inf``, ``-.inf`` and ``.nan`` are errors wherever a number is
  expected), and a YAML file read here (:func:`load_yaml`) may not give a key twice in one
  mapping (:class:`StrictLoader`; PyYAML itself keeps the last value).

Profiles (``profiles/<name>.yaml``) are small nested override files applied on top of
``params.yaml``; :func:`profile_overrides` turns one into ``-S key=value`` arguments for
``dvc exp run`` and :func:`apply_profile` writes them into a ``params.yaml`` in place (what
``dvc exp run -S`` does too). A profile may only change keys that ``params.yaml`` has,
except inside the per-model override mappings (:data:`OVERRIDE_MAPPINGS`, e.g.
``models.<name>.train``), which are sparse by design and parsed strictly later; those
overrides are written ``++key=value`` (set whether or not the key exists).
"""

from __future__ import annotations

import abc
import dataclasses
import fnmatch
import functools
import logging
import math
import types
import typing
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import Annotated, Any, Literal, TypeVar, get_args, get_origin, get_type_hints

import yaml

from m3tr.errors import ConfigError, FieldError
from m3tr.io import write_text

T = TypeVar("T")

DEFAULT_PARAMS = Path("params.yaml")

#: Key paths (``fnmatch`` patterns) of sparse override mappings: a profile may add keys there.
OVERRIDE_MAPPINGS: tuple[str, ...] = ("models.*.model", "models.*.train")

__all__ = [
    "OVERRIDE_MAPPINGS", "SECTIONS", "Ascending", "Checked", "ConfigError", "FieldError", "NonEmpty", "Odd", "OneOf",
    "Params", "Range", "StrictLoader", "SumsTo", "Unique", "apply_profile", "check_declared", "check_sections",
    "flatten", "from_dict", "load_section", "load_yaml", "merge_overrides", "profile_overrides", "to_dict",
]


# --------------------------------------------------------------------------- declared constraints


def _fmt(value: Any) -> str:
    if isinstance(value, float) and value.is_integer() and abs(value) < 1e15:
        return repr(value)
    if isinstance(value, tuple):
        return repr(list(value))
    return repr(value)


def _elements(value: Any) -> list[tuple[str, Any]]:
    """The values an element-wise constraint checks, with their key-path suffixes: each value
    of a mapping (``.key``), list or tuple (``[i]``), else the value itself; none for ``None``."""
    if value is None:
        return []
    if isinstance(value, Mapping):
        return [(f".{k}", v) for k, v in value.items()]
    if isinstance(value, (list, tuple)):
        return [(f"[{i}]", v) for i, v in enumerate(value)]
    return [("", value)]


class Constraint(abc.ABC):
    """A declared check of a field's value (the metadata of ``Annotated[type, constraint]``)."""

    @abc.abstractmethod
    def errors(self, value: Any) -> Iterator[tuple[str, str]]:
        """``(key suffix, reason)`` of every violation (suffix ``""`` or e.g. ``"[1]"``)."""


@dataclasses.dataclass(frozen=True)
class Range(Constraint):
    """Bounds of a number; on a list, tuple or mapping, of each of its values.

    ``null`` passes (``X | None`` fields declare whether null is allowed).
    """

    ge: float | None = None
    gt: float | None = None
    le: float | None = None
    lt: float | None = None

    def describe(self) -> str:
        """``>= 4``, ``> 0``, ``in [0, 1]``, ``in (0, 4]``, ..."""
        low = high = None
        if self.ge is not None:
            low = ("[", ">=", self.ge)
        elif self.gt is not None:
            low = ("(", ">", self.gt)
        if self.le is not None:
            high = ("]", "<=", self.le)
        elif self.lt is not None:
            high = (")", "<", self.lt)
        if low and high:
            return f"in {low[0]}{_fmt(low[2])}, {_fmt(high[2])}{high[0]}"
        bound = low or high
        return f"{bound[1]} {_fmt(bound[2])}" if bound else "a number"

    def _ok(self, v: float) -> bool:
        if isinstance(v, float) and math.isnan(v):
            return False
        return not (
            (self.ge is not None and v < self.ge)
            or (self.gt is not None and v <= self.gt)
            or (self.le is not None and v > self.le)
            or (self.lt is not None and v >= self.lt)
        )

    def errors(self, value: Any) -> Iterator[tuple[str, str]]:
        for suffix, v in _elements(value):
            if v is not None and not self._ok(v):
                yield suffix, f"must be {self.describe()}, got {_fmt(v)}"


@dataclasses.dataclass(frozen=True)
class Ascending(Constraint):
    """A sequence in increasing order (``strict``: each value above the previous one)."""

    strict: bool = True

    def errors(self, value: Any) -> Iterator[tuple[str, str]]:
        if value is None:
            return
        pairs = list(zip(value[:-1], value[1:]))
        bad = [a >= b if self.strict else a > b for a, b in pairs]
        if any(bad):
            order = "increasing" if self.strict else "non-decreasing"
            yield "", f"must be {order} (first value {'below' if self.strict else 'at most'} the second), got {_fmt(value)}"


@dataclasses.dataclass(frozen=True)
class NonEmpty(Constraint):
    """A list, tuple or mapping with at least one entry."""

    def errors(self, value: Any) -> Iterator[tuple[str, str]]:
        if value is not None and len(value) == 0:
            yield "", "must not be empty"


@dataclasses.dataclass(frozen=True)
class Unique(Constraint):
    """A sequence without repeated values (for a mapping: without repeated values)."""

    def errors(self, value: Any) -> Iterator[tuple[str, str]]:
        if value is None:
            return
        values = list(value.values()) if isinstance(value, Mapping) else list(value)
        repeated = sorted({str(v) for v in values if values.count(v) > 1})
        if repeated:
            yield "", f"must not repeat a value, got {repeated} more than once in {_fmt(value)}"


@dataclasses.dataclass(frozen=True)
class SumsTo(Constraint):
    """Numbers (a sequence or the values of a mapping) that add up to ``total``."""

    total: float = 1.0
    tol: float = 1e-6

    def errors(self, value: Any) -> Iterator[tuple[str, str]]:
        if value is None:
            return
        values = list(value.values()) if isinstance(value, Mapping) else list(value)
        if abs(sum(values) - self.total) > self.tol:
            yield "", f"must sum to {_fmt(self.total)}, got {_fmt(value)} (sum {sum(values):g})"


@dataclasses.dataclass(frozen=True)
class OneOf(Constraint):
    """A value among ``values`` (for choices that are numbers computed from constants, where
    ``Literal`` would repeat them; on a list, tuple or mapping, each of its values)."""

    values: tuple[Any, ...]

    def errors(self, value: Any) -> Iterator[tuple[str, str]]:
        for suffix, v in _elements(value):
            if v not in self.values:
                yield suffix, f"must be one of {_fmt(list(self.values))}, got {_fmt(v)}"


@dataclasses.dataclass(frozen=True)
class Odd(Constraint):
    """An odd integer (e.g. a line thickness in cells centred on the line)."""

    def errors(self, value: Any) -> Iterator[tuple[str, str]]:
        if value is not None and value % 2 == 0:
            yield "", f"must be odd, got {_fmt(value)}"


@functools.cache
def _declared(cls: type) -> tuple[tuple[str, tuple[Constraint, ...]], ...]:
    hints = get_type_hints(cls, include_extras=True)
    out = []
    for f in dataclasses.fields(cls):
        tp = hints.get(f.name)
        if get_origin(tp) is Annotated:
            constraints = tuple(m for m in tp.__metadata__ if isinstance(m, Constraint))
            if constraints:
                out.append((f.name, constraints))
    return tuple(out)


def check_declared(obj: Any) -> None:
    """Check every constraint declared on the fields of dataclass ``obj``.

    Raises:
        FieldError: the first violation, naming the field (and element).
    """
    for name, constraints in _declared(type(obj)):
        value = getattr(obj, name)
        for constraint in constraints:
            for suffix, reason in constraint.errors(value):
                raise FieldError(f"{name}{suffix}", reason)


class Checked:
    """Base of configuration dataclasses: declared constraints are checked on construction.

    A subclass with checks of its own calls ``super().__post_init__()`` first.
    """

    def __post_init__(self) -> None:
        check_declared(self)


class DuplicateKeyError(yaml.YAMLError):
    """A key given twice in one YAML mapping (YAML says keys are unique; PyYAML keeps the last)."""

    def __init__(self, key: Any, line: int, first_line: int) -> None:
        super().__init__(f"duplicate key {key!r} at line {line} (first given at line {first_line})")
        self.key, self.line, self.first_line = key, line, first_line


class StrictLoader(getattr(yaml, "CSafeLoader", yaml.SafeLoader)):  # type: ignore[misc]
    """PyYAML's safe loader, in C (libyaml) where PyYAML was built with it, that refuses a key
    given twice in one mapping instead of keeping the last value.

    libyaml parses (``params.yaml`` loads in a seventh of the time of the pure-Python parser,
    read by every stage at start-up); only the mapping constructor is Python, as in the safe
    loader itself. Merge keys (``<<``) override as YAML defines.
    """

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict:
        if isinstance(node, yaml.MappingNode):
            seen: dict[Any, int] = {}
            for key_node, _ in node.value:
                if key_node.tag == "tag:yaml.org,2002:merge":
                    continue
                key = self.construct_object(key_node, deep=True)
                line = key_node.start_mark.line + 1
                try:
                    if key in seen:
                        raise DuplicateKeyError(key, line, seen[key])
                    seen[key] = line
                except TypeError:  # an unhashable key: the safe constructor refuses it itself
                    continue
        return super().construct_mapping(node, deep=deep)


def load_yaml(path: str | Path) -> dict:
    """Read a YAML mapping through :class:`StrictLoader`; errors name the file (and the line of
    a duplicate key)."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"parameter file not found: {path}")
    try:
        data = yaml.load(path.read_text(), Loader=StrictLoader) or {}
    except DuplicateKeyError as err:
        raise ConfigError(f"{path}:{err.line}: duplicate key {err.key!r} (first given at line {err.first_line}); "
                          f"a key may appear once in a mapping") from err
    except yaml.YAMLError as err:
        raise ConfigError(f"{path}: not valid YAML: {err}") from err
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping at the top level, got {type(data).__name__}")
    return data


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", None) or str(tp).replace("typing.", "")


def _convert(value: Any, tp: Any, where: str) -> Any:
    origin = get_origin(tp)
    args = get_args(tp)
    if tp is Any:
        return value
    if origin is Annotated:
        return _convert(value, args[0], where)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _convert(value, arg, where)
            except ConfigError as err:
                errors.append(str(err))
        raise ConfigError(errors[0] if len(errors) == 1 else f"{where}: {value!r} matches none of {args}")
    if origin is Literal:
        if value not in args:
            raise ConfigError(f"{where}: {value!r} is not allowed; allowed values: {list(args)}")
        return value
    if dataclasses.is_dataclass(tp):
        return from_dict(tp, value, where)
    if origin in (list, tuple):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(value) != len(args):
                raise ConfigError(f"{where}: expected {len(args)} values, got {len(value)}")
            return tuple(_convert(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
        item = args[0] if args else Any
        out = [_convert(v, item, f"{where}[{i}]") for i, v in enumerate(value)]
        return tuple(out) if origin is tuple else out
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a mapping, got {value!r}")
        kt, vt = args if args else (Any, Any)
        return {_convert(k, kt, f"{where} key"): _convert(v, vt, f"{where}.{k}") for k, v in value.items()}
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        if not math.isfinite(value):
            raise ConfigError(f"{where}: expected a finite number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    if isinstance(tp, type) and not isinstance(value, tp):
        raise ConfigError(f"{where}: expected {_type_name(tp)}, got {value!r}")
    return value


def from_dict(cls: type[T], data: Any, where: str) -> T:
    """Build dataclass ``cls`` from mapping ``data``; ``where`` names it in errors (e.g. ``params.yaml:train``)."""
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: expected a mapping, got {data!r}")
    hints = get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {unknown}; allowed keys: {sorted(fields)}")
    kwargs = {}
    for name, field in fields.items():
        if name in data:
            kwargs[name] = _convert(data[name], hints[name], f"{where}.{name}")
        elif field.default is dataclasses.MISSING and field.default_factory is dataclasses.MISSING:
            raise ConfigError(f"{where}: missing required key {name!r}")
    try:
        return cls(**kwargs)
    except FieldError as err:
        raise ConfigError(f"{where}.{err.key}: {err.reason}") from err
    except ConfigError:
        raise
    except (TypeError, ValueError) as err:
        raise ConfigError(f"{where}: {err}") from err


def to_dict(obj: Any) -> Any:
    """A dataclass (recursively) as plain dicts/lists, e.g. for logging parameters."""
    if dataclasses.is_dataclass(obj):
        return {f.name: to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (list, tuple)):
        return [to_dict(v) for v in obj]
    if isinstance(obj, dict):
        return {k: to_dict(v) for k, v in obj.items()}
    return obj


def flatten(obj: Any, prefix: str = "") -> dict[str, Any]:
    """Flatten nested dicts into ``{"a.b.c": value}`` (lists kept as values)."""
    obj = to_dict(obj)
    out: dict[str, Any] = {}
    if isinstance(obj, dict):
        for k, v in obj.items():
            key = f"{prefix}.{k}" if prefix else str(k)
            if isinstance(v, dict) and v:
                out.update(flatten(v, key))
            else:
                out[key] = v
    else:
        out[prefix] = obj
    return out


#: Every top-level section of ``params.yaml`` -> the class that parses it.
SECTIONS: dict[str, str] = {
    "datasets": "m3tr.study.DatasetSpec (one per dataset)",
    "synthetic": "m3tr.study.check_synthetic (the synthetic worlds the study writes)",
    "generate": "m3tr.synth.config.GenerateConfig",
    "labels": "m3tr.datasets.config.LabelsConfig",
    "generate_nuscenes": "m3tr.synth.nuscenes_config.NuScenesLayoutConfig",
    "labels_nuscenes": "m3tr.datasets.nuscenes_config.NuScenesLabelConfig",
    "split": "m3tr.splits.config.SplitConfig",
    "scenarios": "m3tr.scenarios.config.ScenariosConfig",
    "model": "m3tr.model.config.ModelConfig",
    "train": "m3tr.training.config.TrainConfig",
    "base": "m3tr.training.config.BaseConfig",
    "predict": "m3tr.training.config.PredictConfig",
    "evaluate": "m3tr.evaluation.config.EvaluateConfig",
    "models": "m3tr.study.ModelSpec (one per model)",
    "tables": "m3tr.reports.config.TablesConfig",
    "complete": "m3tr.completion.config.CompleteConfig",
    "stale": "m3tr.changes.config.StaleConfig",
    "changes": "m3tr.changes.config.ChangesConfig",
}


def check_sections(data: dict[str, Any], where: str) -> None:
    """Every top-level key of ``data`` is a section of :data:`SECTIONS`.

    Raises:
        ConfigError: an unknown section, naming it and the known ones.
    """
    unknown = sorted(str(k) for k in data if k not in SECTIONS)
    if unknown:
        raise ConfigError(f"{where}: unknown section(s) {unknown}; sections: {list(SECTIONS)}")


@dataclasses.dataclass(frozen=True)
class Params:
    """``params.yaml`` as a stage reads it: loaded and checked once (:meth:`load`), then handed
    down; nothing below the stage reads the file again.

    Attributes:
        data: the document as written. Typed sections are parsed from it, each once
            (:meth:`section`, :meth:`parsed`); the training identities and plans hash sections
            as written (``m3tr.training.config.training_identity``), so it is kept.
        where: names the file in errors (``params.yaml``; ``params`` for a mapping built in code).
    """

    data: dict[str, Any]
    where: str = "params"
    _parsed: dict[Any, Any] = dataclasses.field(default_factory=dict, init=False, repr=False, compare=False)

    @classmethod
    def load(cls, path: str | Path = DEFAULT_PARAMS) -> Params:
        """Read ``path`` (:func:`load_yaml`: no key twice) and check its sections (:func:`check_sections`)."""
        data = load_yaml(path)
        check_sections(data, str(path))
        return cls(data, str(path))

    def __contains__(self, section: str) -> bool:
        return section in self.data

    def get(self, section: str, default: Any = None) -> Any:
        """Section ``section`` as written (``default`` when absent)."""
        return self.data.get(section, default)

    def parsed(self, key: Any, parse: Callable[[], T]) -> T:
        """``parse()``, computed once per ``key`` for this document (e.g. the ``models:`` specs)."""
        if key not in self._parsed:
            self._parsed[key] = parse()
        return self._parsed[key]

    def section(self, cls: type[T], section: str) -> T:
        """Section ``section`` parsed strictly as ``cls`` (once).

        Raises:
            ConfigError: the section is missing, or a key or value of it is wrong (named by key path).
        """
        def parse() -> T:
            if section not in self.data:
                raise ConfigError(f"{self.where}:{section}: section missing; sections present: {sorted(self.data)}")
            return from_dict(cls, self.data[section], f"{self.where}:{section}")
        return self.parsed((cls, section), parse)


def load_section(cls: type[T], section: str, params: Params) -> T:
    """Parse section ``section`` of ``params`` as ``cls`` (:meth:`Params.section`)."""
    return params.section(cls, section)


def _dataclass_of(tp: Any) -> type | None:
    """The dataclass inside an annotation (``X``, ``X | None``, ``Annotated[X, ...]``), if any."""
    if get_origin(tp) is Annotated:
        return _dataclass_of(get_args(tp)[0])
    if dataclasses.is_dataclass(tp):
        return tp
    if get_origin(tp) in (typing.Union, types.UnionType):
        found = [c for c in map(_dataclass_of, get_args(tp)) if c is not None]
        return found[0] if len(found) == 1 else None
    return None


def _is_open(path: str, open_paths: tuple[str, ...]) -> bool:
    """``path`` is an override mapping of ``open_paths`` or lies inside one."""
    return any(fnmatch.fnmatchcase(path, pat) or fnmatch.fnmatchcase(path, pat + ".*") for pat in open_paths)


def merge_overrides(base: dict, overrides: dict, where: str = "profile", schema: type | None = None,
                    open_paths: tuple[str, ...] = OVERRIDE_MAPPINGS, _path: str = "") -> dict:
    """Deep-merge ``overrides`` into a copy of ``base`` (nested mappings merge, other values replace).

    Args:
        base: the mapping overridden (e.g. ``params.yaml``, or one of its sections).
        overrides: the overrides (a profile, a method preset, a model's own overrides).
        where: names the overrides in errors (e.g. ``params.yaml:models.m3tr_expert.model``).
        schema: the dataclass ``base`` is parsed as. Without it a key absent from ``base`` is
            an error (profiles only change existing keys), except at or below a key path
            matching one of ``open_paths`` (the per-model override mappings, parsed strictly
            later); with it a key must be a field of the dataclass (of the nested dataclass,
            for nested keys).
        open_paths: ``fnmatch`` patterns of the key paths (from the top of ``base``) where a
            schema-less merge may add keys.

    Raises:
        ConfigError: an override names a key that does not exist, naming its path.
    """
    if schema is not None:
        hints = get_type_hints(schema)
        fields = {f.name: _dataclass_of(hints[f.name]) for f in dataclasses.fields(schema) if f.init}
    out = dict(base)
    for key, value in overrides.items():
        path = f"{_path}.{key}" if _path else str(key)
        if schema is not None and key not in fields:
            raise ConfigError(f"{where}: unknown key(s) {[key]}; allowed keys: {sorted(fields)}")
        if schema is None and key not in base:
            if not _is_open(path, open_paths):
                raise ConfigError(f"{where}: key {key!r} does not exist in params.yaml; existing: {sorted(base)}")
            out[key] = value
            continue
        inner = fields[key] if schema is not None else None
        if isinstance(value, dict) and inner is not None:
            out[key] = merge_overrides(base.get(key) or {}, value, f"{where}.{key}", inner)
        elif isinstance(value, dict) and isinstance(base.get(key), dict):
            # a mapping-valued parameter (e.g. ``evaluate.dims``) takes new entries
            out[key] = ({**base[key], **value} if schema is not None
                        else merge_overrides(base[key], value, f"{where}.{key}", None, open_paths, path))
        else:
            out[key] = value
    return out


def for_study(overrides: dict, params: dict) -> tuple[dict, list[str]]:
    """A profile's overrides without its ``models:`` entries of models the study does not have
    (a one-dataset study has no model of the other dataset); returns them and the names left out."""
    models = overrides.get("models")
    if not isinstance(models, dict):
        return overrides, []
    present = params.get("models") or {}
    skipped = [name for name in models if name not in present]
    kept = {name: entry for name, entry in models.items() if name in present}
    out = {k: v for k, v in overrides.items() if k != "models"}
    if kept:
        out["models"] = kept
    return out, skipped


def profile_overrides(profile: str | Path, open_paths: tuple[str, ...] = OVERRIDE_MAPPINGS,
                      params: str | Path | None = None) -> list[str]:
    """The overrides of a profile file as ``key.path=value`` strings (for ``dvc exp run -S``).

    Keys inside an override mapping of ``open_paths`` may be new to ``params.yaml``; they
    are written ``++key.path=value`` (Hydra's add-or-override), the others ``key.path=value``.
    With ``params``, the overrides of models that file does not have are left out (:func:`for_study`).
    """
    data = load_yaml(profile)
    if params is not None:
        data, skipped = for_study(data, load_yaml(params))
        if skipped:
            logging.getLogger(__name__).warning("%s: left out the overrides of models not in %s: %s", profile, params, skipped)
    flat = flatten(data)
    out = []
    for k, v in flat.items():
        text = yaml.safe_dump(v, default_flow_style=True).strip().removesuffix("...").strip()
        out.append(f"{'++' if _is_open(k, open_paths) else ''}{k}={text}")
    return out


def apply_profile(profile: str | Path, params: str | Path = DEFAULT_PARAMS) -> dict:
    """Apply a profile's overrides to ``params`` in place; returns the merged mapping.

    The file is rewritten through a ruamel.yaml round trip (the YAML library DVC itself
    edits ``params.yaml`` with), so its comments, key order and flow-style lists stay; only
    the overridden values change.
    """
    current = load_yaml(params)
    overrides, skipped = for_study(load_yaml(profile), current)
    if skipped:
        logging.getLogger(__name__).warning("%s: left out the overrides of models not in %s: %s", profile, params, skipped)
    merged = merge_overrides(current, overrides, str(profile))
    write_text(params, _round_trip_update(Path(params).read_text(), overrides))
    return merged


def _round_trip_update(text: str, overrides: dict) -> str:
    """``text`` (YAML) with ``overrides`` merged in as :func:`merge_overrides` merges them,
    everything else (comments, order, styles) as it was."""
    import io

    from ruamel.yaml import YAML
    from ruamel.yaml.comments import CommentedMap, CommentedSeq

    rt = YAML()
    rt.width = 4096  # a flow-style list stays on one line (one written over several lines is joined)
    rt.indent(mapping=2, sequence=4, offset=2)
    rt.representer.add_representer(type(None), lambda r, _: r.represent_scalar("tag:yaml.org,2002:null", "null"))

    def update(node: CommentedMap, values: dict) -> None:
        for key, value in values.items():
            old = node.get(key)
            if isinstance(value, dict) and isinstance(old, dict):
                update(old, value)
            elif isinstance(value, list) and isinstance(old, CommentedSeq) and old.fa.flow_style():
                node[key] = CommentedSeq(value)
                node[key].fa.set_flow_style()
            else:
                node[key] = value

    doc = rt.load(text)
    update(doc, overrides)
    out = io.StringIO()
    rt.dump(doc, out)
    return out.getvalue()
