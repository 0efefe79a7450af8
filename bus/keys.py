"""Key expressions for every topic, all under ``roombots/<robot>``.

Call sites build keys only through these functions; ``parse_key`` reverses them.
"""

from __future__ import annotations

import argparse
import re
from dataclasses import dataclass

ID_PATTERN = re.compile(r"[A-Za-z0-9_-]{1,64}")
"""Robot names, module ids and process idents (matched with ``fullmatch``)."""

ROLES = ("world", "module", "reward")
"""Process roles that declare a liveliness token."""

_ROOT = "roombots"


def check_id(what: str, value: object) -> str:
    """Return ``value`` if it is a valid id, else raise ValueError naming ``what``."""
    if not isinstance(value, str) or not ID_PATTERN.fullmatch(value):
        raise ValueError(f"{what} must match {ID_PATTERN.pattern}, got {value!r}")
    return value


def id_argument(what: str):
    """argparse type of an option that takes an id (a robot name, a module id)."""

    def parse(text: str) -> str:
        try:
            return check_id(what, text)
        except ValueError as err:
            raise argparse.ArgumentTypeError(str(err)) from None

    return parse


def _key(robot: str, *parts: str) -> str:
    return "/".join((_ROOT, check_id("robot", robot), *parts))


def _role(role: str) -> str:
    if role not in ROLES:
        raise ValueError(f"role must be one of {ROLES}, got {role!r}")
    return role


def tick_key(robot: str) -> str:
    """World -> everyone: start of each control tick."""
    return _key(robot, "world", "tick")


def pose_key(robot: str) -> str:
    """World -> reward broadcaster: the robot's centre of mass each tick."""
    return _key(robot, "world", "pose")


def setpoints_key(robot: str, module: str) -> str:
    """Module -> world: the module's joint set-points."""
    return _key(robot, "module", check_id("module", module), "setpoints")


def all_setpoints(robot: str) -> str:
    """Wildcard matching every module's set-points."""
    return _key(robot, "module", "*", "setpoints")


def all_neighbours(robot: str) -> str:
    """Wildcard matching every module's neighbour key (the world's one queryable for all)."""
    return _key(robot, "world", "neighbours", "*")


def all_status(robot: str) -> str:
    """Wildcard matching every module's status reports."""
    return _key(robot, "module", "*", "status")


def event_key(robot: str) -> str:
    """World -> launcher: events such as module failures."""
    return _key(robot, "world", "event")


def rewire_key(robot: str, module: str) -> str:
    """Queryable of a module: the world tells it its new neighbours (Neighbours as the query's
    payload) when a module is plugged into or unplugged from it; the reply acknowledges."""
    return _key(robot, "module", check_id("module", module), "rewire")


def status_key(robot: str, module: str) -> str:
    """Module -> launcher: what the module runs in each reward window and its estimate θ."""
    return _key(robot, "module", check_id("module", module), "status")


def halt_key(robot: str, module: str) -> str:
    """Module -> launcher and world: the run cannot go on (a Halt), before the module leaves."""
    return _key(robot, "module", check_id("module", module), "halt")


def all_halts(robot: str) -> str:
    """Wildcard matching every module's halt key."""
    return _key(robot, "module", "*", "halt")


def settings_key(robot: str) -> str:
    """Queryable of the world answering with the run's controller settings."""
    return _key(robot, "world", "settings")


def clock_link_key(robot: str, sender: str, receiver: str) -> str:
    """Module -> one physical neighbour: clock oscillator state."""
    return _key(robot, "link", check_id("sender", sender), check_id("receiver", receiver), "clock")


def clock_links_into(robot: str, receiver: str) -> str:
    """Wildcard matching every clock link into ``receiver``."""
    return _key(robot, "link", "*", check_id("receiver", receiver), "clock")


def reward_key(robot: str) -> str:
    """Reward broadcaster -> modules: the shared reward of each window."""
    return _key(robot, "reward")


def control_key(robot: str) -> str:
    """Launcher -> all: control commands such as stop."""
    return _key(robot, "control")


def receipt_key(robot: str) -> str:
    """Queryable of the launcher, answered at once. Closing a Zenoh session drops what a slow
    reader has not read yet, so a process asks it before closing: the answer comes once the
    launcher has read everything the process sent before the question (its callbacks may
    still be handling the last of it, but it is in the launcher's process). A broadcaster
    or module the launcher started also asks it before its first reward or status report
    (``bus.runtime.wait_for_launcher``)."""
    return _key(robot, "launcher", "receipt")


def neighbours_key(robot: str, module: str) -> str:
    """Queryable of the world answering which module sits on each connector of ``module``."""
    return _key(robot, "world", "neighbours", check_id("module", module))


def liveliness_key(robot: str, role: str, ident: str) -> str:
    """Liveliness token of one process."""
    return _key(robot, "alive", _role(role), check_id("ident", ident))


def liveliness_prefix(robot: str, role: str) -> str:
    """Wildcard matching the liveliness tokens of every process of ``role``."""
    return _key(robot, "alive", _role(role), "*")


def robot_wildcard(robot: str) -> str:
    """Wildcard matching every key of ``robot``."""
    return _key(robot, "**")


@dataclass(frozen=True)
class ParsedKey:
    """The parts of a concrete key; fields that the kind does not have are None."""

    robot: str
    kind: str
    sender: str | None = None
    receiver: str | None = None
    module: str | None = None
    role: str | None = None
    ident: str | None = None


def parse_key(key: str) -> ParsedKey:
    """Split a concrete (wildcard-free) key built by this module; ValueError otherwise."""
    parts = key.split("/") if isinstance(key, str) else []
    if len(parts) < 3 or parts[0] != _ROOT or not all(ID_PATTERN.fullmatch(p) for p in parts[1:]):
        raise ValueError(f"not a roombots key: {key!r}")
    robot, rest = parts[1], parts[2:]
    match rest:
        case ["world", "tick"]:
            return ParsedKey(robot, "tick")
        case ["world", "pose"]:
            return ParsedKey(robot, "pose")
        case ["module", module, "setpoints"]:
            return ParsedKey(robot, "setpoints", module=module)
        case ["module", module, "status"]:
            return ParsedKey(robot, "status", module=module)
        case ["module", module, "halt"]:
            return ParsedKey(robot, "halt", module=module)
        case ["module", module, "rewire"]:
            return ParsedKey(robot, "rewire", module=module)
        case ["world", "settings"]:
            return ParsedKey(robot, "settings")
        case ["launcher", "receipt"]:
            return ParsedKey(robot, "receipt")
        case ["world", "event"]:
            return ParsedKey(robot, "event")
        case ["link", sender, receiver, "clock"]:
            return ParsedKey(robot, "clock", sender=sender, receiver=receiver)
        case ["reward"]:
            return ParsedKey(robot, "reward")
        case ["control"]:
            return ParsedKey(robot, "control")
        case ["world", "neighbours", module]:
            return ParsedKey(robot, "neighbours", module=module)
        case ["alive", role, ident] if role in ROLES:
            return ParsedKey(robot, "alive", role=role, ident=ident)
    raise ValueError(f"not a roombots key: {key!r}")
