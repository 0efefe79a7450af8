"""Messages round-trip bit-exactly and every malformed payload raises MessageError only."""

import contextlib
import json
import math
import struct

import msgpack
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bus import keys
from bus.schema import (
    MAX_PAYLOAD_BYTES,
    MESSAGE_TYPES,
    SCHEMA_VERSION,
    ClockState,
    Control,
    MessageError,
    Neighbours,
    Reward,
    Event,
    Halt,
    Pose,
    SetPoints,
    Settings,
    Status,
    Tick,
    decode_any,
)

ids = st.from_regex(keys.ID_PATTERN, fullmatch=True)
finite = st.floats(allow_nan=False, allow_infinity=False)
times = st.floats(min_value=0.0, allow_nan=False, allow_infinity=False)
counts = st.integers(min_value=0, max_value=2**64 - 1)
connectors = st.from_regex(r"[ab]\.(end|left|right|front|back)", fullmatch=True)

messages = st.one_of(
    st.builds(Tick, counts, times),
    st.builds(Pose, counts, times, st.tuples(finite, finite)),
    st.builds(ClockState, st.just("m1"), st.just("m2"), counts, finite, finite),
    st.builds(SetPoints, ids, counts, st.tuples(finite, finite, finite)),
    st.builds(Reward, counts, times, finite, counts),
    st.builds(Neighbours, ids, st.dictionaries(connectors, ids, max_size=10), st.booleans()),
    st.builds(Control, st.just("stop"), st.text(max_size=200)),
    st.builds(Status, ids, counts, st.sampled_from(["plus", "minus", "random", "frozen", "trial"]), counts,
              st.tuples(*[finite] * 9), st.tuples(*[finite] * 9), st.booleans(), counts),
    st.builds(Halt, ids, counts, st.text(max_size=200)),
    st.builds(Settings, st.dictionaries(ids, finite, max_size=4).map(json.dumps)),
    st.builds(Event, times, st.just("module_failed"), st.dictionaries(ids, ids, max_size=3).map(json.dumps)),
)

SAMPLES = {
    Tick: Tick(7, 0.35),
    Pose: Pose(7, 0.35, (0.125, -1.5)),
    ClockState: ClockState("leg_fl", "hip_l", 7, 0.5, -0.25),
    SetPoints: SetPoints("leg_fl", 7, (0.1, 0.2, -0.3)),
    Reward: Reward(2, 30.0, 0.0125, 0),
    Neighbours: Neighbours("leg_fl", {"a.end": "hip_l", "b.left": "leg_hl"}),
    Control: Control("stop"),
    Status: Status("leg_fl", 4, "plus", 2, (0.5,) * 9, (0.525,) * 9, False, 0),
    Halt: Halt("leg_fl", 2, "module leg_fl's oscillators diverged (NaN/Inf) at tick 2"),
    Settings: Settings('{"learner": "spsa"}'),
    Event: Event(12.5, "module_failed", '{"module": "leg_fl"}'),
}
KEYS = {
    Tick: keys.tick_key("r"),
    Pose: keys.pose_key("r"),
    ClockState: keys.clock_link_key("r", "leg_fl", "hip_l"),
    SetPoints: keys.setpoints_key("r", "leg_fl"),
    Reward: keys.reward_key("r"),
    Neighbours: keys.neighbours_key("r", "leg_fl"),
    Control: keys.control_key("r"),
    Status: keys.status_key("r", "leg_fl"),
    Halt: keys.halt_key("r", "leg_fl"),
    Settings: keys.settings_key("r"),
    Event: keys.event_key("r"),
}


def bits(value):
    """Value with every float replaced by its IEEE-754 bytes, so -0.0 != 0.0."""
    if isinstance(value, float):
        return struct.pack("<d", value)
    if isinstance(value, (tuple, list)):
        return tuple(bits(v) for v in value)
    if isinstance(value, dict):
        return {k: bits(v) for k, v in value.items()}
    return value


def fields(message):
    return {name: bits(getattr(message, name)) for name in message.__dataclass_fields__}


def wire(message):
    return msgpack.unpackb(message.encode())


def test_every_message_type_has_a_sample_and_a_key():
    assert set(MESSAGE_TYPES.values()) == set(SAMPLES) == set(KEYS)


@settings(max_examples=150, deadline=None)
@given(messages)
def test_round_trip_is_bit_exact(message):
    decoded = type(message).decode(message.encode())
    assert type(decoded) is type(message)
    assert fields(decoded) == fields(message)


@pytest.mark.parametrize("cls", SAMPLES)
def test_decode_any_picks_the_type_from_the_key(cls):
    assert decode_any(KEYS[cls], SAMPLES[cls].encode()) == SAMPLES[cls]


def test_encoding_is_a_versioned_tagged_map():
    body = wire(SAMPLES[Pose])
    assert body == {"v": SCHEMA_VERSION, "type": "pose", "k": 7, "t": 0.35, "c": [0.125, -1.5]}


def test_special_floats_survive():
    tiny = Pose(0, 5e-324, (-0.0, 1.7976931348623157e308))
    assert fields(Pose.decode(tiny.encode())) == fields(tiny)


def test_constructor_normalises_sequences_to_tuples():
    assert SetPoints("m", 1, [0.0, 1.0, 2.0]).angles_rad == (0.0, 1.0, 2.0)


DROP = object()


def patched(cls, **changes):
    """The sample of ``cls`` on the wire with fields changed, or dropped where ``DROP``."""
    body = wire(SAMPLES[cls])
    body.update(changes)
    return msgpack.packb({k: v for k, v in body.items() if v is not DROP})


@pytest.mark.parametrize(
    "cls, payload, expected",
    [
        (Tick, b"\xc1", "not msgpack"),
        (Tick, b"", "not msgpack"),
        (Tick, msgpack.packb([1, 2]), "must be a msgpack map"),
        (Tick, SAMPLES[Tick].encode() + b"\x00", "not msgpack"),
        (Tick, patched(Tick, v=DROP), f"version v must be {SCHEMA_VERSION}, got None"),
        (Tick, patched(Tick, v=SCHEMA_VERSION - 1), f"version v must be {SCHEMA_VERSION}, got {SCHEMA_VERSION - 1}"),
        (Tick, patched(Tick, v=True), "got True"),
        (Tick, SAMPLES[Reward].encode(), "type must be 'tick', got 'reward'"),
        (Tick, patched(Tick, k=DROP), "missing fields ['k']"),
        (Tick, patched(Tick, z=1), "unexpected fields ['z']"),
        (Tick, patched(Tick, k=-1), "Tick.tick must be an int in [0, 2**64), got -1"),
        (Tick, patched(Tick, k=1.0), "Tick.tick must be an int"),
        (Tick, patched(Tick, k="1"), "Tick.tick must be an int, got '1'"),
        (Tick, patched(Tick, k=True), "Tick.tick must be an int"),
        (Tick, patched(Tick, t=1), "Tick.sim_time_s must be a finite float, got 1"),
        (Tick, patched(Tick, t=-0.5), "Tick.sim_time_s must be a finite float >= 0"),
        (Pose, patched(Pose, c=[0.0]), "Pose.com_xy must be a sequence of 2"),
        (Pose, patched(Pose, c=[0.0, 1.0, 2.0]), "Pose.com_xy must be a sequence of 2"),
        (Pose, patched(Pose, c="ab"), "Pose.com_xy"),
        (Pose, patched(Pose, c=[0.0, math.nan]), "got (0.0, nan)"),
        (Reward, patched(Reward, r=math.inf), "Reward.reward_m_s must be a finite float, got inf"),
        (Reward, patched(Reward, w=-3), "Reward.window must be an int in [0, 2**64), got -3"),
        (SetPoints, patched(SetPoints, m="a/b"), "SetPoints.module must be a string matching"),
        (SetPoints, patched(SetPoints, m=b"leg"), "got b'leg'"),
        (SetPoints, patched(SetPoints, a=[0.0, 0.0, -math.inf]), "SetPoints.angles_rad"),
        (
            ClockState,
            patched(ClockState, r="leg_fl"),
            "ClockState.receiver must differ from sender",
        ),
        (ClockState, patched(ClockState, s="x" * 65), "ClockState.sender"),
        (Neighbours, patched(Neighbours, n={"c.end": "m"}), "Neighbours.connectors"),
        (Neighbours, patched(Neighbours, n={"a.end": "m*"}), "Neighbours.connectors"),
        (Neighbours, patched(Neighbours, n=["a.end"]), "Neighbours.connectors"),
        (Neighbours, patched(Neighbours, a=1), "Neighbours.attached"),
        (Control, patched(Control, c="go"), "Control.command must be one of ('stop',), got 'go'"),
        (Control, patched(Control, r=7), "Control.reason must be a string of at most 2000 characters, got 7"),
        (Settings, patched(Settings, j='{"a": ' + "[" * 20_000 + "]" * 20_000 + "}"), "Settings.json_text must be a JSON object"),
        (Event, patched(Event, f='{"module": "spine", "x": NaN}'), "Event.fields_json must be a JSON object as text"),
        (Event, patched(Event, f='{"x": -Infinity}'), "Event.fields_json must be a JSON object"),
        (Settings, patched(Settings, j='{"x": 1e999}'), "Settings.json_text must be a JSON object"),
        pytest.param(Tick, b"\x91" * 2000 + b"\xc0", "payload is not msgpack: StackError", id="nested-too-deep"),
        (Status, patched(Status, d="Plus"), "Status.kind must be a string matching"),
        (Status, patched(Status, d=""), "Status.kind must be a string matching"),
        (Status, patched(Status, d="x" * 33), "Status.kind must be a string matching"),
        (Tick, msgpack.packb({"v": SCHEMA_VERSION, "type": "tick", "pad": "x" * MAX_PAYLOAD_BYTES}), "exceeds"),
    ],
)
def test_bad_payloads_raise_message_error_naming_the_problem(cls, payload, expected):
    with pytest.raises(MessageError) as info:
        cls.decode(payload)
    assert expected in str(info.value)
    assert cls.__name__ in str(info.value)


def test_a_message_no_receiver_would_take_cannot_be_encoded():
    with pytest.raises(MessageError, match=f"Settings: payload of 700.. bytes exceeds {MAX_PAYLOAD_BYTES}"):
        Settings(json.dumps({"x": "a" * 70_000})).encode()


def test_constructors_validate_like_decode():
    with pytest.raises(MessageError, match=r"Tick\.tick must be an int in \[0, 2\*\*64\), got -1"):
        Tick(-1, 0.0)
    with pytest.raises(MessageError, match=r"SetPoints\.angles_rad"):
        SetPoints("m", 0, (0.0, 0.0))


def test_counts_must_fit_uint64():
    assert Tick(2**64 - 1, 0.0).encode()
    with pytest.raises(MessageError, match=r"in \[0, 2\*\*64\), got 18446744073709551616"):
        Tick(2**64, 0.0)


def test_non_bytes_payload_is_a_message_error():
    with pytest.raises(MessageError, match="payload must be bytes"):
        Tick.decode("not bytes")


@pytest.mark.parametrize(
    "key", ["roombots/r/alive/module/m", "roombots/r/nope", "elsewhere/r/world/tick", ""]
)
def test_decode_any_rejects_keys_without_a_message_type(key):
    with pytest.raises(MessageError):
        decode_any(key, SAMPLES[Tick].encode())


def test_decode_any_rejects_a_payload_of_another_type():
    with pytest.raises(MessageError, match="type must be 'reward'"):
        decode_any(keys.reward_key("r"), SAMPLES[Tick].encode())


# Fuzzing: whatever arrives, decoding raises MessageError or returns a message.

leaves = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(min_value=-(2**63), max_value=2**64 - 1),
    st.floats(),
    st.text(max_size=8),
    st.binary(max_size=8),
    st.sampled_from(["stop", "leg_fl", "a.end", "tick", 1]),
)
structures = st.recursive(
    leaves,
    lambda inner: (
        st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=2), inner, max_size=4)
    ),
    max_leaves=12,
)


@st.composite
def near_valid(draw):
    """A real message's map with some values replaced, some keys dropped, some added."""
    body = wire(draw(st.sampled_from(list(SAMPLES.values()))))
    for key in draw(st.lists(st.sampled_from(sorted(body)), unique=True)):
        if draw(st.booleans()):
            del body[key]
        else:
            body[key] = draw(structures)
    body.update(draw(st.dictionaries(st.text(max_size=2), structures, max_size=2)))
    return msgpack.packb(body)


def decodes_or_raises_message_error(payload):
    for cls, key in KEYS.items():
        with contextlib.suppress(MessageError):
            assert isinstance(cls.decode(payload), cls)
        with contextlib.suppress(MessageError):
            assert isinstance(decode_any(key, payload), cls)


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=64))
def test_fuzz_random_bytes(payload):
    decodes_or_raises_message_error(payload)


@settings(max_examples=200, deadline=None)
@given(structures.map(msgpack.packb))
def test_fuzz_random_msgpack_structures(payload):
    decodes_or_raises_message_error(payload)


@settings(max_examples=200, deadline=None)
@given(near_valid())
def test_fuzz_near_valid_maps(payload):
    decodes_or_raises_message_error(payload)
