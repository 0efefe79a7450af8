"""Morphology files: every kind of broken file raises MorphologyError naming file and entry."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from world_sim.model_builder import build_robot
from world_sim.morphology import MorphologyError, load_morphology, parse_morphology
from world_sim.terrain import Terrain
from world_sim.world import World


def spine_with_legs(*connections, extra_modules=()):
    ids = ["spine", "l1", "l2", "l3", *extra_modules]
    return {
        "name": "test",
        "root": "spine",
        "modules": [{"id": i, "pose": [0, 0, 0]} for i in ids],
        "connections": [{"connectors": list(c), "rotation": 0} for c in connections],
    }


GOOD = [("spine.a.end", "l1.a.end"), ("spine.b.end", "l2.a.end"), ("spine.b.left", "l3.a.end")]

BROKEN = {
    "unknown_connector": (
        spine_with_legs(GOOD[0], GOOD[1], ("spine.b.top", "l3.a.end")),
        ["connections[2]", "unknown connector 'spine.b.top'"],
    ),
    "unknown_module": (
        spine_with_legs(GOOD[0], ("spine.b.end", "nobody.a.end"), GOOD[2]),
        ["connections[1]", "'nobody'"],
    ),
    "connector_used_twice": (
        spine_with_legs(GOOD[0], ("spine.b.end", "l2.a.end"), ("spine.b.end", "l3.a.end")),
        ["connections[2]", "spine.b.end", "connections[1]"],
    ),
    "module_attached_twice": (
        spine_with_legs(GOOD[0], GOOD[1], GOOD[2], ("spine.a.left", "l1.b.end")),
        ["connections[3]", "'spine'", "'l1'", "twice"],
    ),
    "disconnected": (
        spine_with_legs(GOOD[0], GOOD[1]),
        ["connections", "l3", "not connected"],
    ),
    "loop": (
        spine_with_legs(GOOD[0], GOOD[1], GOOD[2], ("l1.b.end", "l2.b.end")),
        ["connections[3]", "loop"],
    ),
    "attached_to_itself": (
        spine_with_legs(GOOD[0], GOOD[1], GOOD[2], ("spine.a.left", "spine.b.right")),
        ["connections[3]", "'spine'", "itself"],
    ),
    "duplicate_module_id": (
        {"modules": [{"id": "a"}, {"id": "b"}, {"id": "a"}], "connections": []},
        ["modules[2]", "'a'"],
    ),
    "bad_pose": (
        {"modules": [{"id": "a"}, {"id": "b", "pose": [0, 7, 0]}], "connections": [{"connectors": ["a.a.end", "b.a.end"]}]},
        ["modules[1]", "pose"],
    ),
    "pose_past_three": (
        {"modules": [{"id": "a"}, {"id": "b", "pose": [0, 0, 4]}], "connections": [{"connectors": ["a.a.end", "b.a.end"]}]},
        ["modules[1] (b)", "pose must be three integers in [-3, 3], got [0, 0, 4]"],
    ),
    "pose_below_minus_three": (
        {"modules": [{"id": "a"}, {"id": "b", "pose": [-4, 0, 0]}], "connections": [{"connectors": ["a.a.end", "b.a.end"]}]},
        ["modules[1] (b)", "pose must be three integers in [-3, 3], got [-4, 0, 0]"],
    ),
    "module_without_id": (
        {"modules": [{"id": "a"}, {"pose": [0, 1, 0]}], "connections": []},
        ["modules[1]", "must be an object with an 'id'"],
    ),
    "pose_of_booleans": (
        {"modules": [{"id": "a"}, {"id": "b", "pose": [0, True, 0]}], "connections": [{"connectors": ["a.a.end", "b.a.end"]}]},
        ["modules[1]", "pose"],
    ),
    "rotation_a_boolean": (
        {"modules": [{"id": "a"}, {"id": "b"}], "connections": [{"connectors": ["a.a.end", "b.a.end"], "rotation": True}]},
        ["connections[0]", "rotation"],
    ),
    "bad_rotation": (
        spine_with_legs(*GOOD) | {
            "connections": [
                {"connectors": list(GOOD[0])},
                {"connectors": list(GOOD[1]), "rotation": 5},
                {"connectors": list(GOOD[2])},
            ]
        },
        ["connections[1]", "rotation"],
    ),
    "rotation_past_three": (
        {"modules": [{"id": "a"}, {"id": "b"}], "connections": [{"connectors": ["a.a.end", "b.a.end"], "rotation": 4}]},
        ["connections[0]", "rotation must be an integer 0-3, got 4"],
    ),
    "unknown_root": (
        spine_with_legs(*GOOD) | {"root": "tail"},
        ["root", "'tail'"],
    ),
    "unknown_field": (
        spine_with_legs(*GOOD) | {"colour": "red"},
        ["top level", "colour"],
    ),
    "misspelt_module_field": (
        {"modules": [{"id": "a"}, {"id": "b", "psoe": [0, 1, 0]}], "connections": [{"connectors": ["a.a.end", "b.a.end"]}]},
        ["modules[1] (b)", "'psoe'", "known: id, pose"],
    ),
    "misspelt_connection_field": (
        spine_with_legs(*GOOD) | {
            "connections": [
                {"connectors": list(GOOD[0])},
                {"connectors": list(GOOD[1]), "rotaton": 1},
                {"connectors": list(GOOD[2])},
            ]
        },
        ["connections[1]", "'rotaton'", "known: connectors, rotation"],
    ),
    "no_modules": ({"modules": [], "connections": []}, ["modules: must be a non-empty list"]),
    "name_not_a_string": (spine_with_legs(*GOOD) | {"name": None}, ["name: must be a string, got None"]),
    "description_not_a_string": (spine_with_legs(*GOOD) | {"description": {"x": 1}},
                                 ["description: must be a string, got {'x': 1}"]),
    "connections_not_a_list": (spine_with_legs(*GOOD) | {"connections": None}, ["connections: must be a list"]),
    "root_not_a_name": (spine_with_legs(*GOOD) | {"root": ["spine"]}, ["root", "unknown module ['spine']"]),
    "name_with_a_lone_surrogate": (spine_with_legs(*GOOD) | {"name": "t\ud800"}, ["name: must be Unicode text"]),
    "description_with_a_lone_surrogate": (spine_with_legs(*GOOD) | {"description": "\udc80"},
                                          ["description: must be Unicode text"]),
    "name_with_a_control_character": (spine_with_legs(*GOOD) | {"name": "t\x00"},  # MuJoCo's XML parser refused it
                                      ["name: must be printable", "'t\\x00'"]),
    "id_with_a_line_break": (  # accepted once, it ran in process and hung the zenoh engine, whose keys refuse it
        {"modules": [{"id": "a"}, {"id": "b\n"}], "connections": [{"connectors": ["a.a.end", "b.a.end"]}]},
        ["modules[1]", "id must match", "'b\\n'"],
    ),
}


@pytest.mark.parametrize("case", sorted(BROKEN))
def test_broken_file_names_file_and_entry(tmp_path, case):
    document, expected = BROKEN[case]
    path = tmp_path / f"{case}.json"
    path.write_text(json.dumps(document))
    with pytest.raises(MorphologyError) as caught:
        load_morphology(str(path))
    message = str(caught.value)
    assert message.startswith(f"{path}: "), message
    problem = message.removeprefix(f"{path}: ")  # the file is named after its case: not a match
    for fragment in expected:
        assert fragment in problem, f"{fragment!r} not in {problem!r}"


def test_good_document_parses():
    morphology = parse_morphology(spine_with_legs(*GOOD), "good.json")
    assert morphology.module_ids == ("spine", "l1", "l2", "l3")
    assert morphology.neighbours()["spine"] == ["l1", "l2", "l3"]
    build_robot(morphology, Terrain())  # no overlap either


def test_a_document_without_a_root_is_rooted_at_its_first_module():
    """The root anchors the robot (and cannot be detached): a file that names none gets the
    module it lists first, whichever that is."""
    document = spine_with_legs(*GOOD)
    del document["root"]
    assert parse_morphology(document, "rootless.json").root == "spine"
    document["modules"].reverse()
    assert parse_morphology(document, "rootless.json").root == "l3"


def test_poses_of_plus_or_minus_three_steps_and_rotation_three_are_accepted():
    """The ends of the documented ranges, pose [-3, 3] and rotation 0-3, are valid values."""
    document = {"modules": [{"id": "a", "pose": [3, -3, 3]}, {"id": "b", "pose": [-3, 3, -3]}],
                "connections": [{"connectors": ["a.a.end", "b.a.end"], "rotation": 3}]}
    morphology = parse_morphology(document, "ends.json")
    assert [m.pose for m in morphology.modules] == [(3, -3, 3), (-3, 3, -3)]
    assert morphology.connections[0].rotation == 3


OVERLAPPING = {
    "name": "overlap",
    "modules": [{"id": "spine"}, {"id": "l1"}, {"id": "l2"}],
    "connections": [
        # l1 hangs off the spine's end by its side connector, lying across the spine's
        # left side, where l2 (on the spine's left connector) sticks out.
        {"connectors": ["spine.a.end", "l1.a.right"]},
        {"connectors": ["spine.a.left", "l2.a.left"]},
    ],
}


def test_overlapping_modules(tmp_path):
    path = tmp_path / "overlap.json"
    path.write_text(json.dumps(OVERLAPPING))
    morphology = load_morphology(str(path))  # the graph itself is fine
    for build in (lambda: build_robot(morphology, Terrain()), lambda: World(morphology)):
        with pytest.raises(MorphologyError) as caught:
            build()
        message = str(caught.value)
        assert message.startswith(f"{path}: ")
        assert "l1" in message and "l2" in message and "overlap" in message


@pytest.mark.parametrize("text, where, field", [
    ('{"modules": [{"id": "a"}, {"id": "b", "id": "c"}], "connections": []}', "modules[1]", "id"),
    ('{"modules": [{"id": "a"}], "modules": [{"id": "b"}]}', "top level", "modules"),
    ('{"modules": [{"id": "a"}, {"id": "b"}], "connections": [{"connectors": ["a.b.end", "b.a.end"], "rotation": 0, '
     '"rotation": 1}]}', "connections[0]", "rotation"),
    ('{"name": {"x": 1, "x": 2}, "modules": [{"id": "a", "id": "b"}]}', "name", "x"),  # the first in the file
    ('[{"id": "a", "id": "b"}]', "[0]", "id"),
])
def test_a_field_named_twice_in_one_object_is_refused_naming_the_entry(text, where, field, tmp_path):
    """json.loads keeps the last, so the file would build another robot than it seems to say.
    The message named no entry, where every other one of a file does."""
    path = tmp_path / "twice.json"
    path.write_text(text)
    with pytest.raises(MorphologyError, match=re.escape(f"{path}: {where}: the field {field!r} appears twice in one object")):
        load_morphology(str(path))


def test_invalid_json(tmp_path):
    path = tmp_path / "bad.json"
    path.write_text('{"modules": [{"id": "a"},]\n')
    with pytest.raises(MorphologyError) as caught:
        load_morphology(str(path))
    message = str(caught.value)
    assert message.startswith(f"{path}: ")
    assert "JSON" in message and "line 1" in message


def test_missing_file(tmp_path):
    path = tmp_path / "nowhere.json"
    with pytest.raises(MorphologyError) as caught:
        load_morphology(str(path))
    assert str(path) in str(caught.value)
    assert "type1" in str(caught.value)  # lists what is shipped


def test_a_directory_is_named_as_one(tmp_path):
    path = tmp_path / "robot.json"
    path.mkdir()
    with pytest.raises(MorphologyError) as caught:
        load_morphology(str(path))
    assert str(caught.value) == f"{path}: is a directory, not a morphology file"
    with pytest.raises(MorphologyError, match="^: no such morphology file"):  # not the working directory
        load_morphology("")


def test_top_level_not_an_object(tmp_path):
    path = tmp_path / "list.json"
    path.write_text("[1, 2]")
    with pytest.raises(MorphologyError, match="top level"):
        load_morphology(str(path))


def test_morphology_error_is_value_error():
    assert issubclass(MorphologyError, ValueError)


def test_a_file_that_is_not_text_is_named(tmp_path):
    path = tmp_path / "robot.json"
    path.write_bytes(b"\xff\xfe{")
    with pytest.raises(MorphologyError, match=re.escape(f"{path}: not a UTF-8 text file")):
        load_morphology(str(path))


def test_a_file_that_cannot_be_read_is_named(tmp_path, monkeypatch):
    path = tmp_path / "robot.json"
    path.write_text("{}")
    def refuse(self, *args, **kwargs):
        raise PermissionError(13, "Permission denied", str(self))
    monkeypatch.setattr(Path, "read_text", refuse)  # chmod 000 does not stop root
    with pytest.raises(MorphologyError, match=re.escape(f"{path}: cannot be read: Permission denied")):
        load_morphology(str(path))


def test_json_nested_too_deep_to_read_is_named(tmp_path):
    path = tmp_path / "robot.json"
    path.write_text("[" * 100_000 + "]" * 100_000)
    with pytest.raises(MorphologyError, match=re.escape(f"{path}: not a morphology: its JSON nests too deep")):
        load_morphology(str(path))


@pytest.mark.parametrize("name, modules", [("type1", 5), ("chain:2", 2)])
def test_a_name_means_its_robot_even_beside_a_file_of_that_name(tmp_path, monkeypatch, name, modules):
    monkeypatch.chdir(tmp_path)
    (tmp_path / name).write_text(json.dumps(spine_with_legs(*GOOD)))
    assert len(load_morphology(name).modules) == modules
    assert len(load_morphology(f"./{name}").modules) == 4, "./NAME reads the file"


def test_a_bad_generator_beside_a_file_of_that_name_says_how_to_read_the_file(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "chain:x").write_text(json.dumps(spine_with_legs(*GOOD)))
    with pytest.raises(MorphologyError, match=r"chain:N or legged:S .*; to read the file chain:x, write \./chain:x$"):
        load_morphology("chain:x")
    assert len(load_morphology("./chain:x").modules) == 4


def test_a_robot_whose_name_holds_xml_markup_builds():
    """The name goes into the model's XML: quoted there, not a parse error's traceback."""
    document = spine_with_legs(*GOOD) | {"name": 'my "robot" <&>'}
    morphology = parse_morphology(document, "quoted.json")
    assert build_robot(morphology, Terrain()).compile().nbody > 1
