"""Typed scenario: schema, YAML loader, ``--set`` overrides, built-ins, peg course generation.

A scenario is loaded once (a built-in name or a YAML file), command-line overrides
``dotted.key=value`` are layered on the raw mapping, and the result is validated into frozen
dataclasses. Every validation error is one :class:`ScenarioError` with a one-line message that
names the dotted field, the value and what is allowed.

Frames and units: world frame x forward, y left, z up [m]; the robot starts with its base at
the origin in the home pose. Times [s], forces [N], masses [kg].

The simulator and the controller both use this module; neither imports the other's package.
"""

from __future__ import annotations

import copy
import dataclasses
import importlib.resources
import math
import re
import typing
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from go2.constants import HIP_OFFSET, LEGS, PAIRS, THIGH_OFFSET_Y

# Course timing used to schedule peg appearance (the gait sequencer follows the same figures).
COURSE_T_START_S = 2.0  #: stand-up before the first step [s]
COURSE_TWO_LEG_S = 10.0  #: two-leg phase of one course step: shift, lift, hold, lower [s]
#: Largest distance between consecutive footholds of one leg [m]: a foot steps every other course
#: step (2 × 0.10 m) plus the two pegs' jitter (≤ 2 × 0.03 m). Whether a given foothold is reachable
#: at the planned body pose is the gait's check (controller.gait: joint ranges, leg length).
LEG_REACH_M = 0.26

_MAX_SHOW = 80


class ScenarioError(ValueError):
    """A scenario that cannot be loaded: bad field, bad file, bad override (one-line message).

    ``field`` is the dotted field path when the error concerns one field, else ``None``.
    """

    def __init__(self, message: str, field: str | None = None, detail: str | None = None) -> None:
        super().__init__(message)
        self.field = field
        self.detail = detail

    @classmethod
    def at(cls, field_path: str, detail: str) -> ScenarioError:
        """Error about one field: ``scenario field 'a.b': <detail>``. A path with characters that
        do not print (a YAML key may hold a newline) is shown escaped, so the message stays one
        line; ``field`` keeps the path as it is."""
        shown = field_path if field_path.isprintable() else repr(field_path)[1:-1]
        return cls(f"scenario field '{shown}': {detail}", field_path, detail)

    def under(self, prefix: str) -> ScenarioError:
        """The same error with its field path below ``prefix`` (a field name or ``[i]``)."""
        if self.field is None or self.detail is None:
            return self
        if not self.field:
            path = prefix
        elif self.field.startswith("["):
            path = prefix + self.field
        else:
            path = f"{prefix}.{self.field}"
        return ScenarioError.at(path, self.detail)


def _show(value: Any) -> str:
    """One-line, bounded repr of a value for an error message."""
    if isinstance(value, tuple):
        value = list(value)
    text = " ".join(repr(value).split())
    return text if len(text) <= _MAX_SHOW else text[: _MAX_SHOW - 3] + "..."


# ---------------------------------------------------------------------------------------------
# Field validators: each takes the raw value and returns the normalised one, or raises
# ScenarioError.at("", ...) (the field itself) / at("[i]...", ...) (an item of it).


def _fmt(x: float) -> str:
    return f"{x:g}"


def _number_text(lo: float | None, hi: float | None, lo_open: bool, hi_open: bool) -> str:
    if lo is not None and hi is not None:
        return f"a number in {'(' if lo_open else '['}{_fmt(lo)}, {_fmt(hi)}{')' if hi_open else ']'}"
    if lo is not None:
        return f"a number {'>' if lo_open else '>='} {_fmt(lo)}"
    if hi is not None:
        return f"a number {'<' if hi_open else '<='} {_fmt(hi)}"
    return "a finite number"


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float | np.integer | np.floating) and not isinstance(v, bool | np.bool_)


def _number(
    lo: float | None = None, hi: float | None = None, *, lo_open: bool = False, hi_open: bool = False
) -> Callable[[Any], float]:
    allowed = _number_text(lo, hi, lo_open, hi_open)

    def check(v: Any) -> float:
        if not _is_number(v):
            raise ScenarioError.at("", f"{_show(v)} is not a number; allowed: {allowed}")
        x = float(v)
        ok = math.isfinite(x)
        if ok and lo is not None:
            ok = x > lo if lo_open else x >= lo
        if ok and hi is not None:
            ok = x < hi if hi_open else x <= hi
        if not ok:
            raise ScenarioError.at("", f"{_show(v)} is out of range; allowed: {allowed}")
        return x

    return _allow(check, allowed)


def _allow(check: Callable[[Any], Any], allowed: str) -> Callable[[Any], Any]:
    """Attach the 'allowed' text of a validator (used for missing fields and list items)."""
    check.allowed = allowed  # type: ignore[attr-defined]
    return check


def _allowed(check: Callable[[Any], Any]) -> str:
    return getattr(check, "allowed", "a value")


def _integer(lo: int, hi: int | None = None) -> Callable[[Any], int]:
    allowed = f"an integer in [{lo}, {hi}]" if hi is not None else f"an integer >= {lo}"

    def check(v: Any) -> int:
        if not isinstance(v, int | np.integer) or isinstance(v, bool | np.bool_):
            raise ScenarioError.at("", f"{_show(v)} is not an integer; allowed: {allowed}")
        if int(v) < lo or (hi is not None and int(v) > hi):
            raise ScenarioError.at("", f"{_show(v)} is out of range; allowed: {allowed}")
        return int(v)

    return _allow(check, allowed)


def _choice(*options: str) -> Callable[[Any], str]:
    allowed = ", ".join(options)

    def check(v: Any) -> str:
        if not isinstance(v, str) or v not in options:
            raise ScenarioError.at("", f"{_show(v)} is not allowed; allowed: {allowed}")
        return v

    return _allow(check, allowed)


def _text(*, empty: bool) -> Callable[[Any], str]:
    allowed = "one line of text" if empty else "a non-empty line of text"

    def check(v: Any) -> str:
        if not isinstance(v, str) or "\n" in v or "\r" in v or (not empty and not v.strip()):
            raise ScenarioError.at("", f"{_show(v)} is not allowed; allowed: {allowed}")
        return v

    return _allow(check, allowed)


def _vector(n: int, item: Callable[[Any], float]) -> Callable[[Any], tuple[float, ...]]:
    allowed = f"a list of {n} numbers, each {_allowed(item)}"

    def check(v: Any) -> tuple[float, ...]:
        if not isinstance(v, list | tuple):
            raise ScenarioError.at("", f"{_show(v)} is not a list; allowed: {allowed}")
        if len(v) != n:
            raise ScenarioError.at("", f"{_show(v)} has {len(v)} items; allowed: {allowed}")
        out = []
        for i, x in enumerate(v):
            try:
                out.append(item(x))
            except ScenarioError as e:
                raise ScenarioError.at(f"[{i}]", f"{_show(x)} is not allowed; allowed: {allowed}") from e
        return tuple(out)

    return _allow(check, allowed)


def _interval(lo: float, hi: float, *, strict: bool) -> Callable[[Any], tuple[float, float]]:
    order = "<" if strict else "<="
    allowed = f"a list [a, b] of two numbers in [{_fmt(lo)}, {_fmt(hi)}] with a {order} b"
    vec = _vector(2, _number(lo, hi))

    def check(v: Any) -> tuple[float, float]:
        try:
            a, b = vec(v)
        except ScenarioError as e:
            raise ScenarioError.at("", f"{_show(v)} is not allowed; allowed: {allowed}") from e
        if (a >= b) if strict else (a > b):
            raise ScenarioError.at("", f"{_show(v)} is not ordered; allowed: {allowed}")
        return (a, b)

    return _allow(check, allowed)


def _optional(inner: Callable[[Any], Any]) -> Callable[[Any], Any]:
    def check(v: Any) -> Any:
        if v is None:
            return None
        try:
            return inner(v)
        except ScenarioError as e:
            if e.detail is None:
                raise
            raise ScenarioError.at("", e.detail.replace("allowed: ", "allowed: null or ", 1)) from None

    return check


def _items(cls: type) -> Callable[[Any], tuple[Any, ...]]:
    def check(v: Any) -> tuple[Any, ...]:
        if not isinstance(v, list | tuple):
            raise ScenarioError.at("", f"{_show(v)} is not a list; allowed: a list of {_mapping_text(cls)}")
        out = []
        for i, item in enumerate(v):
            try:
                out.append(_build(cls, item))
            except ScenarioError as e:
                raise e.under(f"[{i}]") from None
        return tuple(out)

    return check


def _nested(cls: type) -> Callable[[Any], Any]:
    return lambda v: _build(cls, v)


def _mapping_text(cls: type) -> str:
    return "mappings with keys " + ", ".join(f.name for f in dataclasses.fields(cls))


def _build(cls: type, raw: Any) -> Any:
    """A ``cls`` instance from a mapping (unknown and missing keys rejected) or as given."""
    if isinstance(raw, cls):
        return raw
    known = [f.name for f in dataclasses.fields(cls)]
    if not isinstance(raw, Mapping):
        allowed = f"a mapping with keys {', '.join(known)}"
        raise ScenarioError.at("", f"{_show(raw)} is not a mapping; allowed: {allowed}")
    for key in raw:
        if key not in known:
            raise ScenarioError.at(str(key), f"unknown field; allowed: {', '.join(known)}")
    for f in dataclasses.fields(cls):
        no_default = f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
        if no_default and f.name not in raw:
            raise ScenarioError.at(f.name, f"missing; allowed: {_allowed(_VALIDATORS[cls][f.name])}")
    return cls(**raw)


def _validate(obj: Any) -> None:
    """Run the validators of a frozen dataclass instance, normalising its fields in place."""
    for name, check in _VALIDATORS[type(obj)].items():
        try:
            value = check(getattr(obj, name))
        except ScenarioError as e:
            raise e.under(name) from None
        object.__setattr__(obj, name, value)


# ---------------------------------------------------------------------------------------------
# Schema


@dataclass(frozen=True)
class Patch:
    """A slippery rectangle of ground: x, y ranges [m, world] and its sliding friction [-]."""

    x: tuple[float, float]
    y: tuple[float, float]
    friction: float = 0.3

    def __post_init__(self) -> None:
        _validate(self)


@dataclass(frozen=True)
class Terrain:
    """Ground: ``flat`` or ``pegs``; friction of ground and pegs [-]; slippery patches."""

    kind: str = "pegs"
    friction: float = 0.8
    patches: tuple[Patch, ...] = ()

    def __post_init__(self) -> None:
        _validate(self)


@dataclass(frozen=True)
class PegListEntry:
    """One explicit peg: top centre x, y, z [m, world], radius [m], appear time [s]."""

    x: float
    y: float
    z: float = 0.0
    radius: float = 0.04
    t_appear: float = 0.0

    def __post_init__(self) -> None:
        _validate(self)


@dataclass(frozen=True)
class PegsConfig:
    """Peg layout: a generated straight ``course`` or an explicit ``list``.

    steps: diagonal steps; step_length_m: forward advance per step [m]; radius_m, height_m:
    peg radius and top above ground [m]; jitter_m: radius of the random xy offset disc [m];
    appear: ``all`` at t = 0 or ``sequential``; appear_delay_s: [lo, hi] lead time before a
    peg is needed [s].
    """

    layout: str = "course"
    steps: int = 12
    step_length_m: float = 0.10
    radius_m: float = 0.04
    height_m: float = 0.0
    jitter_m: float = 0.01
    appear: str = "sequential"
    appear_delay_s: tuple[float, float] = (0.5, 3.0)
    list: tuple[PegListEntry, ...] = ()

    def __post_init__(self) -> None:
        _validate(self)
        travel_m = 2.0 * (self.step_length_m + self.jitter_m)
        if travel_m > LEG_REACH_M + 1e-12:
            raise ScenarioError.at(
                "step_length_m",
                f"{_show(self.step_length_m)} with jitter_m {_show(self.jitter_m)} lets a foot travel "
                f"{travel_m:.3f} m between footholds; allowed: 2*(step_length_m + jitter_m) <= {LEG_REACH_M}",
            )


@dataclass(frozen=True)
class Push:
    """A force on the base: start t_s [s], force_n [fx, fy, fz] [N, world], duration_s [s]."""

    t_s: float
    force_n: tuple[float, float, float]
    duration_s: float = 0.1

    def __post_init__(self) -> None:
        _validate(self)


@dataclass(frozen=True)
class Faults:
    """Transport faults the simulator injects on the commands it receives (go2.transport.FaultInjector).

    drop_rate: probability that a whole command message (all of its CAN frames) is lost [-];
    corrupt_rate: probability that one bit of a command message is flipped (the CRC then drops
    it) [-]; latency_ms, jitter_ms: added delay and its uniform ± spread [ms, simulated time in
    lockstep]; outage_ms: every command arriving in a window of that length starting at
    outage_at_s [s] is lost (``None``: no outage). In lockstep a lost or delayed command costs
    the robot what it would cost on hardware (the motors keep the previous setpoint, the
    watchdog damps after 20 ms without a valid one) and no wall time.
    """

    drop_rate: float = 0.0
    corrupt_rate: float = 0.0
    latency_ms: float = 0.0
    jitter_ms: float = 0.0
    outage_ms: float = 0.0
    outage_at_s: float | None = None

    def __post_init__(self) -> None:
        _validate(self)


@dataclass(frozen=True)
class Gait:
    """Balance and gait schedule: four-leg settle [s], two-leg hold [s], swing lift [m], and
    the support pairs in turn (named by their supporting legs)."""

    settle_s: float = 4.0
    hold_s: float = 20.0
    lift_height_m: float = 0.08
    pairs: tuple[str, ...] = ("rflh", "lfrh")

    def __post_init__(self) -> None:
        _validate(self)


@dataclass(frozen=True)
class Scenario:
    """One run's world: terrain, pegs, pushes, payload, noise, faults, gait schedule, seed."""

    name: str = "pegs"
    description: str = ""
    seed: int = 0
    duration_s: float = 120.0
    start: str = "stand"
    terrain: Terrain = field(default_factory=Terrain)
    pegs: PegsConfig = field(default_factory=PegsConfig)
    pushes: tuple[Push, ...] = ()
    payload_kg: float = 0.0
    payload_pos_m: tuple[float, float, float] = (0.0, 0.0, 0.08)
    sensor_noise: str = "default"
    faults: Faults = field(default_factory=Faults)
    gait: Gait = field(default_factory=Gait)

    def __post_init__(self) -> None:
        _validate(self)
        if self.terrain.kind == "pegs" and self.pegs.layout == "list" and not self.pegs.list:
            raise ScenarioError.at(
                "pegs.list",
                "[] is empty; allowed: at least one entry when terrain.kind is pegs and pegs.layout is list",
            )


@dataclass(frozen=True)
class Foothold:
    """A peg top: id, centre x, y [m, world], top surface z [m], radius [m], appear time [s]."""

    id: int
    x: float
    y: float
    z: float
    radius: float
    t_appear: float


def _pairs(v: Any) -> tuple[str, ...]:
    allowed = "a non-empty list of lfrh, rflh"
    if not isinstance(v, list | tuple) or not v:
        raise ScenarioError.at("", f"{_show(v)} is not allowed; allowed: {allowed}")
    for i, p in enumerate(v):
        if p not in PAIRS:
            raise ScenarioError.at(f"[{i}]", f"{_show(p)} is not allowed; allowed: {', '.join(PAIRS)}")
    return tuple(v)


_VALIDATORS: dict[type, dict[str, Callable[[Any], Any]]] = {
    Patch: {
        "x": _interval(-100.0, 100.0, strict=True),
        "y": _interval(-100.0, 100.0, strict=True),
        "friction": _number(0.0, 2.0, lo_open=True),
    },
    Terrain: {
        "kind": _choice("flat", "pegs"),
        "friction": _number(0.0, 2.0, lo_open=True),
        "patches": _items(Patch),
    },
    PegListEntry: {
        "x": _number(-100.0, 100.0),
        "y": _number(-100.0, 100.0),
        "z": _number(0.0, 0.5),
        "radius": _number(0.0, 0.5, lo_open=True),
        "t_appear": _number(0.0),
    },
    PegsConfig: {
        "layout": _choice("course", "list"),
        "steps": _integer(0, 200),
        "step_length_m": _number(0.0, 0.125),
        "radius_m": _number(0.01, 0.15),
        "height_m": _number(0.0, 0.3),
        "jitter_m": _number(0.0, 0.05),
        "appear": _choice("all", "sequential"),
        "appear_delay_s": _interval(0.0, 60.0, strict=False),
        "list": _items(PegListEntry),
    },
    Push: {
        "t_s": _number(0.0),
        "force_n": _vector(3, _number(-1000.0, 1000.0)),
        "duration_s": _number(0.0, 60.0, lo_open=True),
    },
    Faults: {
        "drop_rate": _number(0.0, 1.0),
        "corrupt_rate": _number(0.0, 1.0),
        "latency_ms": _number(0.0),
        "jitter_ms": _number(0.0),
        "outage_ms": _number(0.0),
        "outage_at_s": _optional(_number(0.0)),
    },
    Gait: {
        "settle_s": _number(0.0, 60.0),
        "hold_s": _number(0.0, 600.0, lo_open=True),
        "lift_height_m": _number(0.0, 0.2, lo_open=True),
        "pairs": _pairs,
    },
    Scenario: {
        "name": _text(empty=False),
        "description": _text(empty=True),
        "seed": _integer(0),
        "duration_s": _number(0.0, 86400.0, lo_open=True),
        "start": _choice("stand", "lying"),
        "terrain": _nested(Terrain),
        "pegs": _nested(PegsConfig),
        "pushes": _items(Push),
        "payload_kg": _number(0.0, 20.0),
        "payload_pos_m": _vector(3, _number(-0.5, 0.5)),
        "sensor_noise": _choice("none", "default"),
        "faults": _nested(Faults),
        "gait": _nested(Gait),
    },
}


# ---------------------------------------------------------------------------------------------
# Dict conversion


def _plain(value: Any) -> Any:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, tuple | list):
        return [_plain(v) for v in value]
    return value


def scenario_to_dict(sc: Scenario) -> dict:
    """Plain JSON-able dict of every field (tuples as lists); ``scenario_from_dict`` inverts it."""
    return _plain(sc)


def scenario_from_dict(raw: dict) -> Scenario:
    """Validated :class:`Scenario` from a raw mapping; missing fields take their defaults."""
    return _build(Scenario, raw)


# ---------------------------------------------------------------------------------------------
# YAML


class _Loader(yaml.SafeLoader):
    """Safe loader that reads ``1e-3`` as a float (YAML 1.2) and rejects duplicate keys."""


_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*)(?:\.[0-9_]*)?[eE][-+]?[0-9]+$"),
    list("-+0123456789"),
)


def _construct_mapping(loader: _Loader, node: yaml.MappingNode, deep: bool = False) -> dict:
    seen: set[Any] = set()
    for key_node, _ in node.value:
        key = loader.construct_object(key_node, deep=True)
        if key in seen:
            raise yaml.constructor.ConstructorError(
                None, None, f"duplicate key {key!r}", key_node.start_mark
            )
        seen.add(key)
    return loader.construct_mapping(node, deep=deep)


_Loader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_mapping)


def _yaml_problem(e: yaml.YAMLError) -> tuple[str, int | None]:
    mark = getattr(e, "problem_mark", None) or getattr(e, "context_mark", None)
    problem = getattr(e, "problem", None) or str(e)
    return " ".join(str(problem).split()), (mark.line + 1 if mark is not None else None)


def _parse_yaml_file(text: str, source: str) -> dict:
    try:
        raw = yaml.load(text, Loader=_Loader)  # noqa: S506 - _Loader is a SafeLoader
    except yaml.YAMLError as e:
        problem, line = _yaml_problem(e)
        where = f", line {line}" if line is not None else ""
        raise ScenarioError(
            f"scenario file {source!r}{where}: {problem}; allowed: a YAML mapping of fields"
        ) from None
    if raw is None:
        return {}
    if not isinstance(raw, dict):
        raise ScenarioError(
            f"scenario file {source!r}: top level is {type(raw).__name__}; allowed: a YAML mapping of fields"
        )
    return raw


# ---------------------------------------------------------------------------------------------
# Overrides

_TOKEN = re.compile(r"([A-Za-z_][A-Za-z0-9_]*)((?:\[[0-9]+\])*)$")


def _split_key(key: str, override: str) -> list[str | int]:
    parts: list[str | int] = []
    for chunk in key.split("."):
        if chunk.isdigit():
            parts.append(int(chunk))
            continue
        m = _TOKEN.match(chunk)
        if m is None:
            raise ScenarioError(
                f"override {override!r}: bad key part {chunk!r}; allowed: dotted.key=value "
                "with names and list indices (pushes.0.t_s or pushes[0].t_s)"
            )
        parts.append(m.group(1))
        parts.extend(int(i) for i in re.findall(r"\[([0-9]+)\]", m.group(2)))
    return parts


def _field_kind(cls: type, name: str) -> tuple[str, type | None]:
    """('dataclass', cls) | ('items', item cls) | ('vector', None) | ('scalar', None)."""
    hint = typing.get_type_hints(cls)[name]
    if isinstance(hint, type) and dataclasses.is_dataclass(hint):
        return "dataclass", hint
    if typing.get_origin(hint) is tuple:
        args = typing.get_args(hint)
        if args and isinstance(args[0], type) and dataclasses.is_dataclass(args[0]):
            return "items", args[0]
        return "vector", None
    return "scalar", None


def _default_plain(cls: type, name: str) -> Any:
    f = next(f for f in dataclasses.fields(cls) if f.name == name)
    if f.default_factory is not dataclasses.MISSING:
        return _plain(f.default_factory())
    return _plain(f.default) if f.default is not dataclasses.MISSING else None


def _set_path(raw: dict, parts: list[str | int], value: Any, override: str) -> None:
    node: Any = raw
    cls: type | None = Scenario
    kind = "dataclass"
    path = ""
    for depth, part in enumerate(parts):
        last = depth == len(parts) - 1
        if kind == "dataclass":
            assert cls is not None
            known = [f.name for f in dataclasses.fields(cls)]
            if not isinstance(part, str) or part not in known:
                shown = f"{path}.{part}" if path else str(part)
                raise ScenarioError(
                    f"override {override!r}: scenario field {shown!r} is unknown; "
                    f"allowed: {', '.join(known)}",
                    shown,
                )
            path = f"{path}.{part}" if path else part
            if not isinstance(node, dict):
                raise ScenarioError(f"override {override!r}: scenario field {path!r} sits in a non-mapping; "
                                    "allowed: set the enclosing field to a mapping first")
            child_kind, child_cls = _field_kind(cls, part)
            if last:
                node[part] = value
                return
            if part not in node or node[part] is None:
                node[part] = {} if child_kind == "dataclass" else _default_plain(cls, part)
            node, kind, cls = node[part], child_kind, child_cls
        elif kind in ("items", "vector"):
            if not isinstance(part, int) or not isinstance(node, list) or not 0 <= part < len(node):
                n = len(node) if isinstance(node, list) else 0
                allowed = f"an index in 0..{n - 1}" if n else "no index (empty list; set the whole list)"
                raise ScenarioError(
                    f"override {override!r}: scenario field '{path}[{part}]' has no such item; "
                    f"allowed: {allowed}",
                    f"{path}[{part}]",
                )
            path = f"{path}[{part}]"
            if last:
                node[part] = value
                return
            if kind == "vector":
                raise ScenarioError(
                    f"override {override!r}: scenario field {path!r} is a number; allowed: no sub-field", path
                )
            node, kind = node[part], "dataclass"
        else:
            raise ScenarioError(
                f"override {override!r}: scenario field {path!r} has no sub-field {part!r}; "
                f"allowed: {path}=value",
                path,
            )


def apply_overrides(raw: dict, overrides: Sequence[str]) -> dict:
    """A copy of ``raw`` with each ``dotted.key=value`` applied (value read as YAML).

    Keys are checked against the schema (list items as ``pushes.0.t_s`` or ``pushes[0].t_s``);
    values are validated later, by :func:`scenario_from_dict`.
    """
    out = copy.deepcopy(dict(raw))
    for override in overrides:
        if not isinstance(override, str) or "=" not in override:
            raise ScenarioError(f"override {override!r}: missing '='; allowed: dotted.key=value")
        key, text = override.split("=", 1)
        key = key.strip()
        if not key:
            raise ScenarioError(f"override {override!r}: empty key; allowed: dotted.key=value")
        try:
            value = yaml.load(text, Loader=_Loader)  # noqa: S506 - _Loader is a SafeLoader
        except yaml.YAMLError as e:
            problem, _ = _yaml_problem(e)
            raise ScenarioError(
                f"override {override!r}: value is not valid YAML ({problem}); "
                "allowed: dotted.key=<YAML value>"
            ) from None
        _set_path(out, _split_key(key, override), value, override)
    return out


# ---------------------------------------------------------------------------------------------
# Built-ins and loading


def _builtin_dir() -> Any:
    return importlib.resources.files("go2") / "scenarios"


def builtin_names() -> list[str]:
    """Names of the built-in scenarios (``go2/scenarios/*.yaml``), sorted."""
    return sorted(p.name[: -len(".yaml")] for p in _builtin_dir().iterdir() if p.name.endswith(".yaml"))


def builtin_scenarios() -> list[tuple[str, str]]:
    """(name, one-line description) of every built-in scenario, sorted by name."""
    return [(name, load_scenario(name).description) for name in builtin_names()]


def load_scenario(name_or_path: str, overrides: Sequence[str] = (), seed: int | None = None) -> Scenario:
    """Load a built-in by name or a YAML file by path, apply overrides, then the seed.

    A file without a ``name`` is named after its stem. ``seed``, when not ``None``, replaces
    the scenario's seed.
    """
    name = str(name_or_path)
    looks_like_path = "/" in name or "\\" in name or name.endswith((".yaml", ".yml"))
    if not looks_like_path and name in builtin_names():
        source = f"{name}.yaml (built-in)"
        text = (_builtin_dir() / f"{name}.yaml").read_text(encoding="utf-8")
        stem = name
    else:
        path = Path(name)
        if not path.is_file():
            raise ScenarioError(
                f"scenario {name!r}: not a built-in and no such file; allowed: "
                f"{', '.join(builtin_names())} or a path to a YAML file"
            )
        source, stem = str(path), path.stem
        try:
            text = path.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as e:
            raise ScenarioError(
                f"scenario file {source!r}: cannot be read ({e}); allowed: a UTF-8 YAML file"
            ) from None
    raw = _parse_yaml_file(text, source)
    raw.setdefault("name", stem)
    raw = apply_overrides(raw, overrides)
    if seed is not None:
        raw["seed"] = seed
    return scenario_from_dict(raw)


# ---------------------------------------------------------------------------------------------
# Terrain queries


def nominal_foot_xy(leg: str) -> tuple[float, float]:
    """Nominal foot position of a leg in the home pose, base at the origin [m, world]."""
    hx, hy, _ = HIP_OFFSET[leg]
    side = 1.0 if leg.endswith("L") else -1.0
    return hx, hy + side * THIGH_OFFSET_Y


def lifted_legs(k: int) -> tuple[str, str]:
    """Legs lifted at course step k (k >= 1), interface order: odd k stands on ``rflh``."""
    support = PAIRS["rflh"] if k % 2 == 1 else PAIRS["lfrh"]
    lifted = [leg for leg in LEGS if leg not in support]
    return lifted[0], lifted[1]


def step_need_time_s(sc: Scenario, k: int) -> float:
    """Nominal time [s] at which course step k (k >= 1) needs its pegs (end of its settle).

    t_k = COURSE_T_START_S + (k - 1) * T_step + settle_s, T_step = settle_s + COURSE_TWO_LEG_S.
    """
    t_step = sc.gait.settle_s + COURSE_TWO_LEG_S
    return COURSE_T_START_S + (k - 1) * t_step + sc.gait.settle_s


def resolve_footholds(sc: Scenario) -> list[Foothold]:
    """All footholds of the scenario with their appear times [m, world; s].

    ``pegs.layout: list`` gives the listed pegs (ids by order) on either terrain. A ``course``
    on ``pegs`` terrain gives ids 0..3 under the start feet (FR, FL, RR, RL; t_appear 0), then
    for each step k the two lifted feet's pegs at nominal x + k * step_length_m, each offset
    uniformly in a disc of radius jitter_m (seeded by ``sc.seed``). The course on ``flat``
    terrain gives ``[]``. Raises ScenarioError if a leg's consecutive footholds are farther
    apart than LEG_REACH_M.
    """
    pg = sc.pegs
    if pg.layout == "list":
        return [Foothold(i, e.x, e.y, e.z, e.radius, e.t_appear) for i, e in enumerate(pg.list)]
    if sc.terrain.kind != "pegs":
        return []
    rng = np.random.default_rng(sc.seed)
    footholds: list[Foothold] = []
    last: dict[str, Foothold] = {}
    for leg in LEGS:
        x, y = nominal_foot_xy(leg)
        fh = Foothold(len(footholds), x, y, pg.height_m, pg.radius_m, 0.0)
        footholds.append(fh)
        last[leg] = fh
    lo, hi = pg.appear_delay_s
    for k in range(1, pg.steps + 1):
        t_need = step_need_time_s(sc, k)
        for leg in lifted_legs(k):
            # Draw offset and delay for every peg whatever ``appear`` is, so that the geometry of
            # a seed does not depend on the appear mode.
            r = pg.jitter_m * math.sqrt(rng.uniform())
            theta = rng.uniform(0.0, 2.0 * math.pi)
            delay = rng.uniform(lo, hi)
            x0, y0 = nominal_foot_xy(leg)
            x = x0 + k * pg.step_length_m + r * math.cos(theta)
            y = y0 + r * math.sin(theta)
            t_appear = 0.0 if pg.appear == "all" else max(0.0, t_need - delay)
            fh = Foothold(len(footholds), x, y, pg.height_m, pg.radius_m, t_appear)
            reach = math.dist((fh.x, fh.y, fh.z), (last[leg].x, last[leg].y, last[leg].z))
            if reach > LEG_REACH_M:
                raise ScenarioError.at(
                    "pegs.step_length_m",
                    f"course step {k} moves {leg} by {reach:.3f} m; "
                    f"allowed: at most {LEG_REACH_M} m between consecutive footholds of a leg",
                )
            footholds.append(fh)
            last[leg] = fh
    return footholds


def friction_at(sc: Scenario, x: float, y: float) -> float:
    """Sliding friction [-] of the ground at world point (x, y) [m]: the last listed patch that
    contains the point (edges included) wins, else ``terrain.friction``."""
    for patch in reversed(sc.terrain.patches):
        if patch.x[0] <= x <= patch.x[1] and patch.y[0] <= y <= patch.y[1]:
            return patch.friction
    return sc.terrain.friction
