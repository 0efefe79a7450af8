"""docs/wire.md, the wire protocol for writing a module or a world in another language, says
what the code does: every message's wire keys, types and patterns, every key expression, the
constants, the settings served, the examples and the test vectors. No Zenoh session."""

from __future__ import annotations

import dataclasses
import functools
import inspect
import json
import re
from pathlib import Path

import msgpack
import pytest

from bus import keys, schema
from bus.schema import MESSAGE_TYPES, Refusal

DOC = Path(__file__).resolve().parents[3] / "docs" / "wire.md"
MESSAGES = [*MESSAGE_TYPES.values(), Refusal]
MESSAGE_HEADING = re.compile(r"^### (\w+) \(`([a-z]+)`\)$", re.MULTILINE)

# Ids that key builders accept, standing for the doc's placeholders.
PLACEHOLDERS = {"R0B0T": "<robot>", "M0D": "<id>", "FR0M": "<from>", "T0T0": "<to>"}
ARGUMENTS = {"robot": "R0B0T", "module": "M0D", "sender": "FR0M", "receiver": "T0T0"}


@functools.cache
def doc() -> str:
    return DOC.read_text(encoding="utf-8")


def as_documented(key: str) -> str:
    for sentinel, placeholder in PLACEHOLDERS.items():
        key = key.replace(sentinel, placeholder)
    return key


def section(heading: str) -> str:
    """The text under the heading line ``heading`` up to the next heading of its level or above."""
    text = doc()
    match = re.search(rf"^{re.escape(heading)}$", text, re.MULTILINE)
    assert match, f"docs/wire.md has no heading {heading!r}"
    level = len(heading) - len(heading.lstrip("#"))
    end = re.compile(rf"^#{{1,{level}}} ", re.MULTILINE).search(text, match.end())
    return text[match.end():end.start() if end else len(text)]


def numbered_section(number: int) -> str:
    match = re.search(rf"^## {number}\. .*$", doc(), re.MULTILINE)
    assert match, f"docs/wire.md has no section {number}"
    return section(match.group(0))


def message_section(cls: type[schema.Message]) -> str:
    return section(f"### {cls.__name__} (`{cls.TYPE}`)")


def table_rows(text: str) -> list[list[str]]:
    """The cells of each table row in ``text`` past the header and its separator."""
    rows = []
    for line in text.splitlines():
        if not line.startswith("|") or re.fullmatch(r"\|(\s*:?-+:?\s*\|)+", line):
            continue
        rows.append([cell.strip() for cell in re.split(r"(?<!\\)\|", line.strip())[1:-1]])
    return [row for row in rows if row[0].startswith("`")]  # the header's first cell is a word


def field_rows(cls: type[schema.Message]) -> list[list[str]]:
    """The message table's rows: the first table of its section."""
    text = message_section(cls)
    first_table = re.search(r"(^\|.*\n)+", text, re.MULTILINE)
    assert first_table, f"{cls.__name__}'s section has no table"
    return table_rows(first_table.group(0))


def wire_fields(cls: type[schema.Message]) -> list[tuple[str, str, object]]:
    """(wire key, field name, check) per field, in the dataclass's order."""
    return [(f.metadata["wire"], f.name, f.metadata["check"]) for f in dataclasses.fields(cls)]


def closure(check) -> dict:
    return {name: cell.cell_contents for name, cell in zip(check.__code__.co_freevars, check.__closure__ or ())}


def msgpack_type(check) -> str:
    """How the doc's tables write the msgpack type a field's check takes."""
    if check is schema._count:
        return "uint"
    if check in (schema._finite, schema._time):
        return "float64"
    if check.__qualname__.startswith("_floats."):
        return f"array of {closure(check)['length']} float64"
    if check is schema._flag:
        return "bool"
    if check is schema._connectors:
        return "map str → str"
    return "str"


def code_block(text: str, index: int = 0) -> str:
    blocks = re.findall(r"^```[a-z]*\n(.*?)^```$", text, re.MULTILINE | re.DOTALL)
    assert len(blocks) > index, "code block missing"
    return blocks[index]


def json_lines(text: str) -> list[dict]:
    return [json.loads(line) for line in text.splitlines() if line.startswith("{")]


def test_every_message_has_a_section_named_by_its_type_tag():
    documented = {(name, tag) for name, tag in MESSAGE_HEADING.findall(doc())}
    assert documented == {(cls.__name__, cls.TYPE) for cls in MESSAGES}


@pytest.mark.parametrize("cls", MESSAGES, ids=lambda cls: cls.TYPE)
def test_each_table_lists_exactly_the_wire_keys_and_fields(cls):
    rows = [(row[0], row[1]) for row in field_rows(cls)]
    assert rows == [(f"`{wire}`", f"`{name}`") for wire, name, _ in wire_fields(cls)]


@pytest.mark.parametrize("cls", MESSAGES, ids=lambda cls: cls.TYPE)
def test_each_row_gives_the_msgpack_type_the_check_takes(cls):
    for row, (wire, _, check) in zip(field_rows(cls), wire_fields(cls)):
        assert row[2] == msgpack_type(check), f"{cls.__name__} `{wire}`"


@pytest.mark.parametrize("cls", MESSAGES, ids=lambda cls: cls.TYPE)
def test_each_string_pattern_and_limit_is_in_its_row(cls):
    for row, (wire, _, check) in zip(field_rows(cls), wire_fields(cls)):
        constraints = row[-1]
        if check.__qualname__.startswith("_matching."):
            pattern = closure(check)["pattern"]
            expected = "id" if pattern == keys.ID_PATTERN.pattern else f"`{pattern}`"
            assert expected in constraints, f"{cls.__name__} `{wire}`: {expected}"
        elif check is schema._reason:
            assert f"at most {schema.MAX_REASON_CHARS} characters" in constraints
        elif check is schema._command:
            assert all(f"`{command}`" in constraints for command in schema.COMMANDS)
        elif check is schema._json_object:
            assert "a JSON object" in constraints and "no NaN or Infinity" in constraints
        if check is schema._time:
            assert "≥ 0" in constraints, f"{cls.__name__} `{wire}`"
        elif check is schema._finite or check.__qualname__.startswith("_floats."):
            assert "finite" in constraints, f"{cls.__name__} `{wire}`"


def test_framing_states_the_constants():
    framing = numbered_section(1)
    assert f"`SCHEMA_VERSION = {schema.SCHEMA_VERSION}`" in framing
    assert f"the msgpack integer {schema.SCHEMA_VERSION}" in framing
    assert f'"v": {schema.SCHEMA_VERSION}' in framing
    assert f"`MAX_PAYLOAD_BYTES = {schema.MAX_PAYLOAD_BYTES}`" in framing
    assert f"`{keys.ID_PATTERN.pattern}`" in framing
    assert schema.MESSAGE_COUNT_LIMIT == 2**64 and "[0, 2⁶⁴)" in framing


def test_the_framing_example_is_what_encode_writes():
    lines = code_block(numbered_section(1), 1).splitlines()
    message = schema.SetPoints.decode(bytes.fromhex(lines[0]))
    assert message.encode().hex() == lines[0]
    assert msgpack.unpackb(bytes.fromhex(lines[0])) == json.loads(lines[1].removeprefix("= "))


def test_what_framing_says_of_decoding_holds():
    """Ints for floats, floats for ints, bools for ints, a missing defaulted key and an extra
    key are dropped; float32 is taken."""
    def decodes(cls, **body) -> bool:
        try:
            cls.decode(msgpack.packb({"v": schema.SCHEMA_VERSION, "type": cls.TYPE, **body}))
        except schema.MessageError:
            return False
        return True

    assert decodes(schema.Tick, k=1, t=0.02)
    assert not decodes(schema.Tick, k=1, t=0)
    assert not decodes(schema.Tick, k=1.0, t=0.0)
    assert not decodes(schema.Tick, k=True, t=0.0)
    assert not decodes(schema.Tick, k=1, t=0.0, z=0)
    assert not decodes(schema.Tick, k=1, t=-1.0)
    assert not decodes(schema.Tick, k=1, t=float("nan"))
    assert not decodes(schema.Control, c="stop")
    assert not decodes(schema.Neighbours, m="a", n={}, a=1)
    assert not decodes(schema.SetPoints, m="a", k=0, a=[0.0, 1, 0.0])
    float32 = msgpack.packb({"v": schema.SCHEMA_VERSION, "type": "tick", "k": 1, "t": 0.5}, use_single_float=True)
    assert b"\xca" in float32 and schema.Tick.decode(float32).sim_time_s == 0.5
    with pytest.raises(schema.MessageError, match="schema version"):
        schema.Tick.decode(msgpack.packb({"v": float(schema.SCHEMA_VERSION), "type": "tick", "k": 1, "t": 0.0}))


MESSAGE_KEYS = {
    "tick": [keys.tick_key("R0B0T")],
    "pose": [keys.pose_key("R0B0T")],
    "clock": [keys.clock_link_key("R0B0T", "FR0M", "T0T0")],
    "setpoints": [keys.setpoints_key("R0B0T", "M0D")],
    "reward": [keys.reward_key("R0B0T")],
    "neighbours": [keys.neighbours_key("R0B0T", "M0D"), keys.rewire_key("R0B0T", "M0D")],
    "control": [keys.control_key("R0B0T")],
    "status": [keys.status_key("R0B0T", "M0D")],
    "halt": [keys.halt_key("R0B0T", "M0D")],
    "settings": [keys.settings_key("R0B0T")],
    "event": [keys.event_key("R0B0T")],
    "refusal": [],
}


@pytest.mark.parametrize("cls", MESSAGES, ids=lambda cls: cls.TYPE)
def test_each_message_section_names_the_keys_it_travels_on(cls):
    for key in MESSAGE_KEYS[cls.TYPE]:
        assert f"`{as_documented(key)}`" in message_section(cls)


def key_builders():
    """Every public function of bus.keys that builds a key of a robot."""
    return [function for name, function in vars(keys).items()
            if inspect.isfunction(function) and function.__module__ == keys.__name__ and not name.startswith("_")
            and next(iter(inspect.signature(function).parameters)) == "robot"]


def test_the_keys_table_has_every_key_builder():
    table = numbered_section(2)
    builders = key_builders()
    assert len(builders) >= 19
    for builder in builders:
        parameters = list(inspect.signature(builder).parameters)
        if "role" in parameters:  # the liveliness keys, one per role
            key = keys.liveliness_prefix("R0B0T", "world").replace("/world/", "/<role>/")
        else:
            key = builder(*(ARGUMENTS[p] for p in parameters))
        assert f"`{as_documented(key)}`" in table, builder.__name__


def test_the_key_kinds_in_the_keys_table_are_the_message_tags():
    kinds = set(re.findall(r"\| put, `([a-z]+)` \|", numbered_section(2)))
    assert kinds == set(MESSAGE_TYPES) - {"settings", "neighbours"}


def test_queries_name_their_keys_and_replies():
    rows = {row[0]: row for row in table_rows(numbered_section(4))}
    assert set(rows) == {f"`{as_documented(key)}`" for key in (
        keys.settings_key("R0B0T"), keys.neighbours_key("R0B0T", "M0D"), keys.rewire_key("R0B0T", "M0D"),
        keys.receipt_key("R0B0T"))}
    settings, neighbours, rewire, _ = (rows[f"`{as_documented(key)}`"] for key in (
        keys.settings_key("R0B0T"), keys.neighbours_key("R0B0T", "M0D"), keys.rewire_key("R0B0T", "M0D"),
        keys.receipt_key("R0B0T")))
    assert "`Settings`" in settings[3]
    assert f"`{as_documented(keys.all_neighbours('R0B0T'))}`" in neighbours[1]
    assert "`Neighbours`" in neighbours[3] and "`Refusal`" in neighbours[4]
    assert "`Neighbours`" in rewire[2]


def test_liveliness_tokens():
    text = numbered_section(5)
    tokens = [row[0] for row in table_rows(text)]
    assert tokens == [f"`{as_documented(keys.liveliness_key('R0B0T', role, ident))}`"
                      for role, ident in (("world", "world"), ("reward", "reward"), ("module", "M0D"))]
    assert set(keys.ROLES) == {"world", "reward", "module"}
    for watched in (keys.liveliness_prefix("R0B0T", "module"), keys.liveliness_prefix("R0B0T", "reward")):
        assert f"`{as_documented(watched)}`" in text


def test_connector_names():
    from world_sim.module_geometry import CONNECTORS

    constraints = field_rows(schema.Neighbours)[1][-1]
    named = re.findall(r"`([ab]\.[a-z]+)`", constraints)
    assert named == list(CONNECTORS)
    assert all(re.fullmatch(schema.CONNECTOR_PATTERN, name) for name in named)


def test_events_name_what_the_world_sends_and_the_launcher_takes():
    from launch.distributed import TIMING_FIELDS
    from world_sim.morphosis import KINDS

    text = message_section(schema.Event)
    rows = {row[0]: row for row in table_rows(text.split("The events the world sends", 1)[1])}
    source = (Path(schema.__file__).resolve().parents[1] / "world_sim" / "__main__.py").read_text()
    sent = set(re.findall(r'_event\("([a-z_]+)"', source)) | set(re.findall(r'_fail\([a-z_]+, "([a-z_]+)"\)', source))
    sent |= {f"module_{kind}ed" for kind in KINDS}
    assert sent <= {name.strip("`") for name in rows}
    assert "turned_over" in rows["`turned_over`, `righted`"][0]
    assert re.findall(r"`([a-z_0-9]+)`", rows["`timing`"][2]) == list(TIMING_FIELDS)


def test_the_settings_example_is_what_the_world_serves():
    from launch.config import RunConfig
    from launch.distributed import world_spec
    from world_sim.morphology import load_morphology

    text = numbered_section(6)
    call = ('world_spec(RunConfig(robot="type1", duration_s=10.0, seed=0, engine="zenoh"), load_morphology("type1"), '
            '"5f0c9e1d2b3a4c6e")["serve"]')
    assert f"`{call}`" in text
    served = world_spec(RunConfig(robot="type1", duration_s=10.0, seed=0, engine="zenoh"), load_morphology("type1"),
                        "5f0c9e1d2b3a4c6e")
    example = json.loads(code_block(text))
    assert example == served["serve"]
    assert json.dumps(example, indent=2) == code_block(text).strip()  # the same order, too
    # Every setting served is described (an object of settings as NAME.*).
    described = " ".join(row[0] for row in table_rows(text))
    for name, value in example.items():
        inner = value.items() if isinstance(value, dict) else ()
        paths = [f"`{name}.{key}.*`" if isinstance(v, dict) else f"`{name}.{key}`" for key, v in inner] or [f"`{name}`"]
        for path in paths:
            assert path in described


def test_the_check_value_of_the_random_stream():
    from module_agent.settings import module_rng

    delta = module_rng(0, "front").integers(0, 2, size=9).astype(float) * 2.0 - 1.0
    documented = re.search(r"seed 0, module `front`, the first Δ is\s+`(\[[^`]*\])`", numbered_section(7))
    assert documented and json.loads(documented.group(1)) == delta.tolist()


@pytest.fixture(scope="module")
def type1_controllers():
    """The five modules of Type 1 run as section 7 says, ticks 0 to 125, without physics (the
    set-points and clocks do not depend on it, nor, before tick 250, on the rewards)."""
    from launch.config import RunConfig
    from module_agent.settings import ControllerSettings, build_controller
    from world_sim.morphology import load_morphology

    graph = load_morphology("type1").neighbours()
    settings = ControllerSettings.from_dict(RunConfig(robot="type1", duration_s=10.0, seed=0).controller_settings().to_dict())
    controllers = {module: build_controller(module, graph[module], settings) for module in graph}
    clocks, history = {}, []
    for tick in range(126):
        reward = 0.0 if tick == 125 else None  # window 0's: a plus window, learnt from at tick 250
        outputs = {module: controller.on_tick(tick, {n: clocks[n] for n in graph[module] if clocks}, reward)
                   for module, controller in controllers.items()}
        clocks = {module: out.clock for module, out in outputs.items()}
        history.append(outputs)
    return controllers, history


def test_the_test_vectors(type1_controllers):
    from launch.config import RunConfig
    from module_agent.settings import ControllerSettings, build_controller

    _, history = type1_controllers
    vectors = json_lines(code_block(numbered_section(7)))
    assert [vector["tick"] for vector in vectors] == [0, 1]
    settings = ControllerSettings.from_dict(RunConfig(robot="type1", duration_s=10.0, seed=0).controller_settings().to_dict())
    front = build_controller("front", ["spine"], settings)
    for vector in vectors:
        out = front.on_tick(vector["tick"], {n: tuple(xy) for n, xy in vector["clocks_in"].items()})
        assert list(out.setpoints_rad) == vector["setpoints"] and list(out.clock) == vector["clock"]
    assert list(history[0]["spine"].clock) == vectors[1]["clocks_in"]["spine"]


def test_the_example_tick_decodes_and_follows_from_the_controllers(type1_controllers):
    controllers, history = type1_controllers
    example = code_block(numbered_section(9))
    messages = [MESSAGE_TYPES[body["type"]].decode(msgpack.packb(body)) for body in json_lines(example)]
    # Each message is put on the key its annotation names.
    put_on = re.findall(r"→ (roombots/[^\s:]+)", example)
    tick, pose, reward, setpoints, clock, status = messages[1:]
    assert put_on == [keys.tick_key("robot"), keys.pose_key("robot"), keys.reward_key("robot"),
                      keys.setpoints_key("robot", "front"), keys.clock_link_key("robot", "front", "spine"),
                      keys.status_key("robot", "front")]
    assert (tick.tick, pose.tick, reward.window, setpoints.tick, clock.tick) == (125, 125, 0, 125, 125)
    spine = messages[0]
    assert (spine.sender, spine.receiver, spine.tick, (spine.x, spine.y)) == ("spine", "front", 124, history[124]["spine"].clock)
    assert setpoints.angles_rad == history[125]["front"].setpoints_rad
    assert (clock.x, clock.y) == history[125]["front"].clock
    started = controllers["front"].last_window
    assert (status.window, status.kind, status.iteration) == (started.window, started.kind, started.iteration)
    assert status.theta == tuple(started.theta_estimate) and status.theta_run == tuple(started.theta_run)
