"""Every message that crosses Zenoh, as frozen dataclasses with versioned msgpack encoding.

A payload is a msgpack map ``{"v": SCHEMA_VERSION, "type": <tag>, <short field keys>...}``.
Floats travel as float64 and round-trip bit-exactly. ``decode`` raises MessageError for any
bad payload; constructors validate the same way, so an invalid message can never be sent.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import operator
import re
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, ClassVar, TypeVar

import msgpack

from bus.keys import ID_PATTERN, parse_key

SCHEMA_VERSION = 4
"""Raised with every change of the wire format (2: ``Reward`` carries the broadcaster's
``dropped``; 3: ``Control`` carries the launcher's ``reason``; 4: ``Status`` carries the
module's ``unrewarded``)."""
MAX_PAYLOAD_BYTES = 64 * 1024
CONNECTOR_PATTERN = r"[ab]\.(end|left|right|front|back)"
STOP = "stop"
COMMANDS = (STOP,)


class MessageError(ValueError):
    """A payload or field value that is not a valid message."""


def _show(value: object) -> str:
    text = repr(value)
    return text if len(text) <= 80 else text[:77] + "..."


class _Invalid(Exception):
    """Raised by field checks; turned into MessageError naming type and field."""


MESSAGE_COUNT_LIMIT = 2**64
"""Ticks, windows and iterations in messages are below this: msgpack's uint64."""

MAX_TICKS = 10**8
"""The longest run in control ticks (23 days of robot time at 20 ms; the engines and the world
process keep a number per tick, 0.8 GB at this length)."""


def _count(value: object) -> int:
    """Tick and window indices: ints that fit msgpack's uint64."""
    try:
        if isinstance(value, bool):
            raise TypeError
        number = operator.index(value)
    except TypeError:
        raise _Invalid("an int") from None
    if not 0 <= number < MESSAGE_COUNT_LIMIT:
        raise _Invalid("an int in [0, 2**64)")
    return number


def _finite(value: object) -> float:
    if not isinstance(value, float) or not math.isfinite(value):
        raise _Invalid("a finite float")
    return float(value)


def _time(value: object) -> float:
    """Simulation times in s."""
    seconds = _finite(value)
    if seconds < 0:
        raise _Invalid("a finite float >= 0")
    return seconds


def _floats(length: int) -> Callable[[object], tuple[float, ...]]:
    def check(value: object) -> tuple[float, ...]:
        try:
            if isinstance(value, (str, bytes, dict)):
                raise TypeError
            items = tuple(_finite(item) for item in value)
        except (TypeError, _Invalid):
            items = ()
        if len(items) != length:
            raise _Invalid(f"a sequence of {length} finite floats")
        return items

    return check


def _matching(pattern: str) -> Callable[[object], str]:
    regex = re.compile(pattern)

    def check(value: object) -> str:
        if not isinstance(value, str) or not regex.fullmatch(value):
            raise _Invalid(f"a string matching {pattern}")
        return value

    return check


_module_id = _matching(ID_PATTERN.pattern)
_connector = _matching(CONNECTOR_PATTERN)


def _connectors(value: object) -> dict[str, str]:
    if not isinstance(value, dict):
        raise _Invalid("a map of connector -> module id")
    try:
        return dict(sorted((_connector(k), _module_id(v)) for k, v in value.items()))
    except _Invalid:
        raise _Invalid(f"a map of {CONNECTOR_PATTERN} -> module id") from None


def _flag(value: object) -> bool:
    if not isinstance(value, bool):
        raise _Invalid("a bool")
    return value


WINDOW_KIND = re.compile(r"[a-z][a-z_]{0,31}")
"""A learner's word for a window (plus, minus, random, frozen, …), as Status carries it."""
UNREPORTED = "unreported"
"""rewards.csv's kind of a window that no module reported the start of (the zenoh engine's),
so no learner's."""
_kind = _matching(WINDOW_KIND.pattern)


def _not_json(constant: str) -> float:
    raise ValueError(f"{constant} is not JSON")


def _finite_json_number(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):  # 1e999: Python reads it as inf, and writes it back as Infinity
        raise ValueError(f"{text} is out of a float's range")
    return value


def _json_object(value: object) -> str:
    if isinstance(value, str):
        try:
            if isinstance(json.loads(value, parse_constant=_not_json, parse_float=_finite_json_number), dict):
                return value
        except (ValueError, RecursionError):  # RecursionError: nested deeper than the parser goes
            pass
    raise _Invalid("a JSON object as text (no NaN or Infinity)")


MAX_REASON_CHARS = 2000


def _reason(value: object) -> str:
    if not isinstance(value, str) or len(value) > MAX_REASON_CHARS:
        raise _Invalid(f"a string of at most {MAX_REASON_CHARS} characters")
    return value


def _command(value: object) -> str:
    if value not in COMMANDS:
        raise _Invalid(f"one of {COMMANDS}")
    return value


def _field(wire: str, check: Callable[[object], Any], **default) -> Any:
    """Declare a message field with its wire key and its check-and-normalise function
    (and optionally ``default=``: the value when constructed without it; it is always sent)."""
    return dataclasses.field(metadata={"wire": wire, "check": check}, **default)


M = TypeVar("M", bound="Message")


@dataclass(frozen=True)
class Message:
    """Base of all messages: validation on construction, encode and decode."""

    TYPE: ClassVar[str]

    @classmethod
    @functools.cache
    def _fields(cls) -> tuple[tuple[str, str, Callable[[object], Any]], ...]:
        """(field name, wire key, check) per field, looked up once per class (hot path)."""
        return tuple((f.name, f.metadata["wire"], f.metadata["check"]) for f in dataclasses.fields(cls))

    def __post_init__(self) -> None:
        for name, _, check in self._fields():
            value = getattr(self, name)
            try:
                object.__setattr__(self, name, check(value))
            except _Invalid as bad:
                raise MessageError(
                    f"{type(self).__name__}.{name} must be {bad}, got {_show(value)}"
                ) from None

    def encode(self) -> bytes:
        """msgpack bytes of this message."""
        body = {"v": SCHEMA_VERSION, "type": self.TYPE}
        body.update((wire, getattr(self, name)) for name, wire, _ in self._fields())
        payload = msgpack.packb(body, use_bin_type=True, use_single_float=False)
        if len(payload) > MAX_PAYLOAD_BYTES:  # every receiver would drop it
            raise MessageError(f"{type(self).__name__}: payload of {len(payload)} bytes exceeds {MAX_PAYLOAD_BYTES}")
        return payload

    @classmethod
    def decode(cls: type[M], payload: bytes) -> M:
        """Message from msgpack bytes; MessageError for anything but a valid ``cls``."""
        name = cls.__name__
        body = _unpack(name, payload)
        if body.get("type") != cls.TYPE:
            raise MessageError(f"{name}: type must be {cls.TYPE!r}, got {_show(body.get('type'))}")
        fields = cls._fields()
        if len(body) != len(fields) + 2 or not all(wire in body for _, wire, _ in fields):
            expected = {wire for _, wire, _ in fields} | {"v", "type"}
            missing = sorted(expected - body.keys())
            extra = sorted(map(str, body.keys() - expected))
            raise MessageError(f"{name}: missing fields {missing}, unexpected fields {extra}")
        return cls(**{field: body[wire] for field, wire, _ in fields})


def _unpack(name: str, payload: bytes) -> dict:
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        raise MessageError(f"{name}: payload must be bytes, got {type(payload).__name__}")
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise MessageError(f"{name}: payload of {len(payload)} bytes exceeds {MAX_PAYLOAD_BYTES}")
    try:
        body = msgpack.unpackb(payload, raw=False, use_list=False, strict_map_key=True)
    except (ValueError, TypeError) as bad:
        raise MessageError(f"{name}: payload is not msgpack: {str(bad) or type(bad).__name__}") from None
    if not isinstance(body, dict):
        raise MessageError(f"{name}: payload must be a msgpack map, got {_show(body)}")
    version = body.get("v")
    if type(version) is not int or version != SCHEMA_VERSION:
        raise MessageError(
            f"{name}: schema version v must be {SCHEMA_VERSION}, got {_show(version)}"
        )
    return body


@dataclass(frozen=True)
class Tick(Message):
    """World -> everyone: modules may compute control tick ``tick`` (at ``sim_time_s``).

    Published as soon as the world has every set-point of the previous tick, before it steps
    the physics, so that the modules compute while the world simulates; at a tick where a
    module is attached or detached, after the physics and the change.
    """

    TYPE: ClassVar[str] = "tick"
    tick: int = _field("k", _count)
    sim_time_s: float = _field("t", _time)


@dataclass(frozen=True)
class Pose(Message):
    """World -> reward broadcaster: the robot's centre of mass at the start of ``tick``.

    ``com_xy`` is in m, unwrapped (terrain-period shifts included).
    """

    TYPE: ClassVar[str] = "pose"
    tick: int = _field("k", _count)
    sim_time_s: float = _field("t", _time)
    com_xy: tuple[float, float] = _field("c", _floats(2))


@dataclass(frozen=True)
class ClockState(Message):
    """Module ``sender`` -> physical neighbour ``receiver``: clock oscillator state at ``tick``."""

    TYPE: ClassVar[str] = "clock"
    sender: str = _field("s", _module_id)
    receiver: str = _field("r", _module_id)
    tick: int = _field("k", _count)
    x: float = _field("x", _finite)
    y: float = _field("y", _finite)

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.sender == self.receiver:
            raise MessageError(
                f"ClockState.receiver must differ from sender, got {self.receiver!r}"
            )


@dataclass(frozen=True)
class SetPoints(Message):
    """Module -> world: the three joint angle set-points in rad for ``tick``."""

    TYPE: ClassVar[str] = "setpoints"
    module: str = _field("m", _module_id)
    tick: int = _field("k", _count)
    angles_rad: tuple[float, float, float] = _field("a", _floats(3))


@dataclass(frozen=True)
class Reward(Message):
    """Broadcaster -> modules and launcher: reward of window ``window`` (ended at sim time
    ``t_end_s``). ``dropped`` counts the malformed or unexpected messages the broadcaster has
    dropped since it started."""

    TYPE: ClassVar[str] = "reward"
    window: int = _field("w", _count)
    t_end_s: float = _field("t", _time)
    reward_m_s: float = _field("r", _finite)
    dropped: int = _field("x", _count)


@dataclass(frozen=True)
class Neighbours(Message):
    """World -> module: connector (``a.end``, ``b.left``...) -> module id plugged into it.
    The reply to a module's neighbour query, and the payload of the world's query on the
    module's rewire key when a module is attached or detached while the robot runs.
    ``attached`` False: this module has been detached from the robot (its process ends)."""

    TYPE: ClassVar[str] = "neighbours"
    module: str = _field("m", _module_id)
    connectors: dict[str, str] = _field("n", _connectors)
    attached: bool = _field("a", _flag, default=True)


@dataclass(frozen=True)
class Control(Message):
    """Launcher -> all: a command from COMMANDS. ``reason``: why the launcher gave the run up
    ("" when it ended or was stopped), for the processes started by hand to say."""

    TYPE: ClassVar[str] = "control"
    command: str = _field("c", _command)
    reason: str = _field("r", _reason, default="")


@dataclass(frozen=True)
class Status(Message):
    """Module -> launcher, at the start of each reward window: the window's kind, the scaled
    parameters run in it, and the learner's estimate θ after ``iteration`` updates.
    ``final`` marks the last report, sent once the final window's reward has been used.
    ``dropped`` counts the malformed or unexpected messages the module has dropped so far,
    ``unrewarded`` the windows it ran whole whose reward did not reach it in time, so that it
    skipped their update (both since its process started)."""

    TYPE: ClassVar[str] = "status"
    module: str = _field("m", _module_id)
    window: int = _field("w", _count)
    kind: str = _field("d", _kind)
    iteration: int = _field("i", _count)
    theta: tuple[float, ...] = _field("th", _floats(9))
    theta_run: tuple[float, ...] = _field("tr", _floats(9))
    final: bool = _field("f", _flag)
    dropped: int = _field("x", _count)
    unrewarded: int = _field("u", _count, default=0)


@dataclass(frozen=True)
class Halt(Message):
    """Module -> launcher and world: the run cannot go on at ``tick``, for ``reason`` (the
    module's oscillators diverged, or its learner failed; the in-process engine's error). The
    module keeps its liveliness token until the launcher's stop, and the world releases no
    further tick, so that no module is locked."""

    TYPE: ClassVar[str] = "halt"
    module: str = _field("m", _module_id)
    tick: int = _field("k", _count)
    reason: str = _field("r", _reason)


@dataclass(frozen=True)
class Settings(Message):
    """World's reply to a settings query: the run's controller settings as JSON text."""

    TYPE: ClassVar[str] = "settings"
    json_text: str = _field("j", _json_object)


@dataclass(frozen=True)
class Event(Message):
    """World -> launcher: something that happened at ``sim_time_s`` (``fields_json``: a JSON object)."""

    TYPE: ClassVar[str] = "event"
    sim_time_s: float = _field("t", _time)
    event: str = _field("e", _matching(r"[a-z_]{1,64}"))
    fields_json: str = _field("f", _json_object)


@dataclass(frozen=True)
class Refusal(Message):
    """The payload of an error reply to a query that can never be answered (a neighbours query
    for a module the robot does not have): why. Zenoh's own error replies (a timeout) are no
    Refusal."""

    TYPE: ClassVar[str] = "refusal"
    reason: str = _field("r", _matching(r"[^\x00-\x1f]{1,1000}"))


MESSAGE_TYPES: dict[str, type[Message]] = {
    cls.TYPE: cls for cls in (Tick, Pose, ClockState, SetPoints, Reward, Neighbours, Control, Status, Halt, Settings,
                              Event)
}
"""Message class per key kind (see ``bus.keys.parse_key``); a Refusal travels on the key of the
query it refuses."""


def decode_any(key: str, payload: bytes) -> Message:
    """Decode ``payload`` as the message type that travels on ``key``; MessageError otherwise."""
    try:
        kind = parse_key(key).kind
    except ValueError as bad:
        raise MessageError(str(bad)) from None
    if kind not in MESSAGE_TYPES:
        raise MessageError(f"no message type travels on {kind!r} key {key!r}")
    return MESSAGE_TYPES[kind].decode(payload)
