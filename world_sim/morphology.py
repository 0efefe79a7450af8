"""Robot morphologies as data: which connector of which module is attached to which.

A morphology file is JSON::

    {
      "name": "type1",
      "description": "...",
      "root": "spine",                       # the module whose frame anchors the robot
      "modules": [{"id": "spine", "pose": [0, 0, 0]}, ...],
      "connections": [{"connectors": ["spine.b.end", "front.a.end"], "rotation": 0}, ...]
    }

``pose`` gives each module's zero posture in lattice steps of its joints (outer joints:
120°, central joint: 90°); the servos' zero angle is that posture. A connection joins two
connector faces face to face; ``rotation`` (0–3) turns the second module about the first
connector's normal in 90° steps. Connections must form a tree (one piece, no loops).
"""

from __future__ import annotations

import dataclasses
import json
from collections import deque
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

from bus.keys import ID_PATTERN
from world_sim.module_geometry import CONNECTORS

SHIPPED = ("type1", "type2", "type2star")


class MorphologyError(ValueError):
    """A morphology file that cannot describe a robot; the message names file, entry and problem."""


@dataclass(frozen=True)
class ModuleSpec:
    id: str
    pose: tuple[int, int, int] = (0, 0, 0)


@dataclass(frozen=True)
class Connection:
    """Connector ``first`` (module, connector) attached face to face to ``second``."""

    first: tuple[str, str]
    second: tuple[str, str]
    rotation: int = 0


@dataclass(frozen=True)
class Morphology:
    name: str
    root: str
    modules: tuple[ModuleSpec, ...]
    connections: tuple[Connection, ...]
    description: str = ""
    source: str = "<memory>"

    @property
    def module_ids(self) -> tuple[str, ...]:
        return tuple(m.id for m in self.modules)

    def module(self, module_id: str) -> ModuleSpec:
        for m in self.modules:
            if m.id == module_id:
                return m
        raise KeyError(module_id)

    def connectors_of(self, module_id: str) -> dict[str, str]:
        """Connector name -> id of the module plugged into it (the connector handshake)."""
        plugged: dict[str, str] = {}
        for c in self.connections:
            for (mod, conn), (other, _) in ((c.first, c.second), (c.second, c.first)):
                if mod == module_id:
                    plugged[conn] = other
        return dict(sorted(plugged.items()))

    def neighbours(self) -> dict[str, list[str]]:
        """Module -> sorted ids of physically connected modules."""
        graph: dict[str, set[str]] = {m: set() for m in self.module_ids}
        for c in self.connections:
            graph[c.first[0]].add(c.second[0])
            graph[c.second[0]].add(c.first[0])
        return {m: sorted(n) for m, n in graph.items()}

    def to_dict(self) -> dict:
        """The morphology as the JSON document ``parse_morphology`` reads."""
        return {
            "name": self.name, "description": self.description, "root": self.root,
            "modules": [{"id": m.id, "pose": list(m.pose)} for m in self.modules],
            "connections": [{"connectors": [".".join(c.first), ".".join(c.second)], "rotation": c.rotation}
                            for c in self.connections],
        }

    def with_attached(self, module_id: str, parent: str, connector: str = "a.end", rotation: int = 0) -> Morphology:
        """This robot with a new module plugged by its ``connector`` into ``parent``
        ("module.a.end"); MorphologyError (naming the attachment) if it cannot be."""
        data = self.to_dict()
        data["modules"].append({"id": module_id, "pose": [0, 0, 0]})
        data["connections"].append({"connectors": [parent, f"{module_id}.{connector}"], "rotation": rotation})
        source = f"{self.source}, attaching {module_id} to {parent}"
        try:  # the robot it gives is named as it is, so that a later change's error reads as one
            return dataclasses.replace(parse_morphology(data, source),
                                       source=f"{self.source} with {module_id} attached to {parent}")
        except MorphologyError as err:
            # The new entries are the attachment itself, not lines of the robot's file: name no index.
            message = str(err)
            for entry in (f"modules[{len(data['modules']) - 1}]", f"connections[{len(data['connections']) - 1}]"):
                message = message.replace(f"{source}: {entry}: ", f"{source}: ")
            raise MorphologyError(message) from None

    def without(self, module_id: str) -> Morphology:
        """This robot with a module unplugged and taken away; only a module on the outside
        (one connection, not the root) can be, so that the robot stays in one piece."""
        where = f"{self.source}, detaching {module_id}"
        if module_id not in self.module_ids:
            raise MorphologyError(f"{where}: no such module")
        if module_id == self.root:
            raise MorphologyError(f"{where}: the root module carries the robot and cannot be detached")
        if len(self.connectors_of(module_id)) != 1:
            raise MorphologyError(f"{where}: only a module with one connection can be detached, "
                                  f"it has {len(self.connectors_of(module_id))}")
        data = self.to_dict()
        data["modules"] = [m for m in data["modules"] if m["id"] != module_id]
        data["connections"] = [c for c in data["connections"]
                               if module_id not in (c["connectors"][0].split(".")[0], c["connectors"][1].split(".")[0])]
        return dataclasses.replace(parse_morphology(data, where), source=f"{self.source} without {module_id}")

    def tree(self) -> list[tuple[str, Connection | None]]:
        """Modules in breadth-first order from the root, each with the connection to its parent."""
        order: list[tuple[str, Connection | None]] = [(self.root, None)]
        seen = {self.root}
        queue = deque([self.root])
        while queue:
            current = queue.popleft()
            for c in self.connections:
                for mine, theirs in ((c.first, c.second), (c.second, c.first)):
                    if mine[0] == current and theirs[0] not in seen:
                        seen.add(theirs[0])
                        order.append((theirs[0], c))
                        queue.append(theirs[0])
        return order


def _fail(source: str, where: str, problem: str) -> MorphologyError:
    return MorphologyError(f"{source}: {where}: {problem}")


def _parse_ref(source: str, where: str, ref: object, ids: set[str]) -> tuple[str, str]:
    if not isinstance(ref, str) or ref.count(".") != 2:
        raise _fail(source, where, f"connector reference must look like 'module.a.end', got {ref!r}")
    module_id, connector = ref.split(".", 1)
    if module_id not in ids:
        raise _fail(source, where, f"unknown module {module_id!r}")
    if connector not in CONNECTORS:
        raise _fail(source, where, f"unknown connector {ref!r}; connectors are {', '.join(CONNECTORS)}")
    return module_id, connector


def _refuse_unknown_fields(source: str, where: str, entry: dict, known: set[str]) -> None:
    """A misspelt field would silently take its default, and so build another robot."""
    unknown = set(entry) - known
    if unknown:
        raise _fail(source, where, f"unknown field(s) {sorted(unknown)} (known: {', '.join(sorted(known))})")


class _Fields(dict):
    """A JSON object of the file, with the first field it names twice (None: none)."""

    repeated: str | None = None


def _fields(pairs: list[tuple[str, object]]) -> _Fields:
    fields = _Fields()
    for key, value in pairs:
        if key in fields and fields.repeated is None:
            fields.repeated = key
        fields[key] = value
    return fields


def _first_repeated_field(data: object) -> tuple[str, str] | None:
    """(where, field) of the first object, in the file's order, that names a field twice."""
    unvisited = [("top level", data)]
    while unvisited:
        where, value = unvisited.pop()
        if isinstance(value, _Fields) and value.repeated is not None:
            return where, value.repeated
        path = "" if where == "top level" else where
        if isinstance(value, dict):
            inner = [(f"{path}.{key}" if path else key, item) for key, item in value.items()]
        else:
            inner = [(f"{path}[{i}]", item) for i, item in enumerate(value)] if isinstance(value, list) else []
        unvisited += reversed(inner)
    return None


def parse_morphology(data: object, source: str = "<memory>") -> Morphology:
    """Validate a decoded morphology document (see the module docstring)."""
    if not isinstance(data, dict):
        raise _fail(source, "top level", "must be a JSON object")
    _refuse_unknown_fields(source, "top level", data, {"name", "description", "root", "modules", "connections"})
    for text_field in ("name", "description"):
        text = data.get(text_field, "")
        if not isinstance(text, str):
            raise _fail(source, text_field, f"must be a string, got {text!r}")
        try:  # a lone surrogate ("\ud800" in the JSON) is valid JSON but no text msgpack or MuJoCo takes
            text.encode("utf-8")
        except UnicodeEncodeError:
            raise _fail(source, text_field, f"must be Unicode text, got {text!r}") from None
    if not data.get("name", "x").isprintable():  # the model's name in MJCF: no control characters
        raise _fail(source, "name", f"must be printable, without control characters, got {data['name']!r}")
    name = data.get("name", Path(source).stem)
    modules_raw = data.get("modules")
    if not isinstance(modules_raw, list) or not modules_raw:
        raise _fail(source, "modules", "must be a non-empty list")
    modules: list[ModuleSpec] = []
    for i, entry in enumerate(modules_raw):
        where = f"modules[{i}]"
        if not isinstance(entry, dict) or "id" not in entry:
            raise _fail(source, where, "must be an object with an 'id'")
        module_id = entry["id"]
        if not isinstance(module_id, str) or not ID_PATTERN.fullmatch(module_id):  # the bus's ids: no "front\n"
            raise _fail(source, where, f"id must match {ID_PATTERN.pattern}, got {module_id!r}")
        _refuse_unknown_fields(source, f"{where} ({module_id})", entry, {"id", "pose"})
        if module_id in {m.id for m in modules}:
            raise _fail(source, where, f"duplicate module id {module_id!r}")
        pose = entry.get("pose", [0, 0, 0])
        if not (isinstance(pose, list) and len(pose) == 3 and all(isinstance(p, int) and not isinstance(p, bool) and -3 <= p <= 3 for p in pose)):
            raise _fail(source, f"{where} ({module_id})", f"pose must be three integers in [-3, 3], got {pose!r}")
        modules.append(ModuleSpec(module_id, tuple(pose)))
    ids = {m.id for m in modules}

    root = data.get("root", modules[0].id)
    if not isinstance(root, str) or root not in ids:
        raise _fail(source, "root", f"unknown module {root!r}")

    connections: list[Connection] = []
    used: dict[tuple[str, str], str] = {}
    pairs: set[frozenset[str]] = set()
    component = {module_id: module_id for module_id in ids}  # union-find over attached modules

    def find(module_id: str) -> str:
        while component[module_id] != module_id:
            module_id = component[module_id]
        return module_id

    connections_raw = data.get("connections", [])
    if not isinstance(connections_raw, list):
        raise _fail(source, "connections", f"must be a list, got {connections_raw!r}")
    for i, entry in enumerate(connections_raw):
        where = f"connections[{i}]"
        if not isinstance(entry, dict) or not isinstance(entry.get("connectors"), list) or len(entry["connectors"]) != 2:
            raise _fail(source, where, "must be an object with 'connectors': [two connector references]")
        _refuse_unknown_fields(source, where, entry, {"connectors", "rotation"})
        first = _parse_ref(source, where, entry["connectors"][0], ids)
        second = _parse_ref(source, where, entry["connectors"][1], ids)
        rotation = entry.get("rotation", 0)
        if not isinstance(rotation, int) or isinstance(rotation, bool) or not 0 <= rotation <= 3:
            raise _fail(source, where, f"rotation must be an integer 0-3, got {rotation!r}")
        if first[0] == second[0]:
            raise _fail(source, where, f"module {first[0]!r} is attached to itself")
        for ref, other in ((first, second), (second, first)):
            if ref in used:
                raise _fail(source, where, f"connector {'.'.join(ref)} is already used by {used[ref]}")
            used[ref] = f"{where} (module {other[0]!r})"
        pair = frozenset((first[0], second[0]))
        if pair in pairs:
            raise _fail(source, where, f"modules {first[0]!r} and {second[0]!r} are attached twice (loops are not supported)")
        pairs.add(pair)
        if find(first[0]) == find(second[0]):
            raise _fail(source, where, f"attaching {first[0]!r} to {second[0]!r} closes a loop (loops are not supported)")
        component[find(first[0])] = find(second[0])
        connections.append(Connection(first, second, rotation))

    morphology = Morphology(
        name=name, root=root, modules=tuple(modules), connections=tuple(connections),
        description=data.get("description", ""), source=source,
    )
    reached = {m for m, _ in morphology.tree()}
    if reached != ids:
        raise _fail(source, "connections", f"modules {sorted(ids - reached)} are not connected to root {root!r}")
    return morphology


def load_morphology(spec: str) -> Morphology:
    """A shipped morphology by name ("type1", "type2"), a generated one ("chain:N",
    "legged:S", see world_sim.generators) or a file path. A name or generator always means
    that robot, even where a file of that name exists: write ``./NAME`` to read the file."""
    from world_sim.generators import GENERATORS, generate

    if spec.split(":")[0] in GENERATORS:
        try:
            return generate(spec)
        except MorphologyError as err:
            if Path(spec).exists():
                raise MorphologyError(f"{err}; to read the file {spec}, write ./{spec}") from None
            raise
    if spec in SHIPPED:
        text = resources.files("world_sim.morphologies").joinpath(f"{spec}.json").read_text()
        source = spec  # as the user named it; the file is the package's
    else:
        path = Path(spec)
        if spec and path.is_dir():  # not "": Path("") is the working directory
            raise MorphologyError(f"{spec}: is a directory, not a morphology file")
        if not path.is_file():
            raise MorphologyError(f"{spec}: no such morphology file (shipped: {', '.join(SHIPPED)}; "
                                  "generated: chain:N, legged:S)")
        source = str(path)
        try:
            text = path.read_text()
        except UnicodeDecodeError as err:
            raise MorphologyError(f"{source}: not a UTF-8 text file ({err.reason} at byte {err.start})") from None
        except OSError as err:
            raise MorphologyError(f"{source}: cannot be read: {err.strerror or err}") from None
    try:
        data = json.loads(text, object_pairs_hook=_fields)
    except json.JSONDecodeError as err:
        raise MorphologyError(f"{source}: not valid JSON: {err}") from None
    except RecursionError:
        raise MorphologyError(f"{source}: not a morphology: its JSON nests too deep to read") from None
    if repeated := _first_repeated_field(data):  # the last one would win silently, and build another robot
        where, field = repeated
        raise _fail(source, where, f"the field {field!r} appears twice in one object")
    return parse_morphology(data, source)


def morphology_from(value: object, source: str) -> Morphology:
    """A robot as world.json records it: its JSON document (read as from ``source``), or, as
    older world.json files do, ``load_morphology``'s name, generator or path."""
    return load_morphology(value) if isinstance(value, str) else parse_morphology(value, source)
