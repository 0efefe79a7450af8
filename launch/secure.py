"""Secure mode: every process authenticates to a Zenoh router, whose access control lets
each module publish only its own set-points, status, halt and outgoing clock links, and
subscribe only to what a module needs. World, broadcaster and launcher are trusted.

`write_secure_configs` writes, into a private folder of the run directory, the router's
configuration (user/password dictionary and ACL) and one client configuration with its
credentials per process, as Zenoh JSON5 files that the processes load with --zenoh-config.
"""

from __future__ import annotations

import json
import os
import secrets
from dataclasses import dataclass
from pathlib import Path

from bus import keys

TRUSTED = ("world", "reward", "launcher")


@dataclass(frozen=True)
class SecureConfigs:
    router: Path
    clients: dict[str, Path]
    """Process name ("world", "reward", "launcher", "module-<id>") -> its client config."""


def _rule(rule_id: str, flow: str, messages: list[str], key_exprs: list[str]) -> dict:
    return {"id": rule_id, "permission": "allow", "flows": [flow], "messages": messages, "key_exprs": key_exprs}


def module_rules(robot: str, module: str, neighbours: list[str]) -> list[dict]:
    """What module ``module`` may send to and receive from the router."""
    r = f"m-{module}"
    return [
        _rule(f"{r}-publish", "ingress", ["put"], [keys.setpoints_key(robot, module), keys.status_key(robot, module),
                                                   keys.halt_key(robot, module),
                                                   *(keys.clock_link_key(robot, module, n) for n in neighbours)]),
        _rule(f"{r}-subscribe", "ingress", ["declare_subscriber"],
              [keys.tick_key(robot), keys.reward_key(robot), keys.control_key(robot),
               keys.clock_links_into(robot, module)]),
        _rule(f"{r}-receive", "egress", ["put"], [keys.tick_key(robot), keys.reward_key(robot), keys.control_key(robot),
                                                  *(keys.clock_link_key(robot, n, module) for n in neighbours)]),
        _rule(f"{r}-ask", "ingress", ["query"], [keys.settings_key(robot), keys.neighbours_key(robot, module),
                                                 keys.receipt_key(robot)]),
        _rule(f"{r}-answers", "egress", ["reply"], [keys.settings_key(robot), keys.neighbours_key(robot, module),
                                                    keys.receipt_key(robot)]),
        _rule(f"{r}-token", "ingress", ["liveliness_token"], [keys.liveliness_key(robot, "module", module)]),
        _rule(f"{r}-watch", "ingress", ["declare_liveliness_subscriber"],
              [keys.liveliness_prefix(robot, "module"), keys.liveliness_prefix(robot, "reward"),
               keys.liveliness_key(robot, "world", "world")]),
        _rule(f"{r}-tokens", "egress", ["liveliness_token"],
              [keys.liveliness_prefix(robot, "module"), keys.liveliness_prefix(robot, "reward"),
               keys.liveliness_key(robot, "world", "world")]),
    ]


def _write_private(path: Path, text: str) -> None:
    """Write a file only its owner may read, also one that was there before (open's mode
    applies only to a file it creates)."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    os.fchmod(fd, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(text)


def write_secure_configs(folder: Path, robot: str, neighbours: dict[str, list[str]], listen: list[str]) -> SecureConfigs:
    """Credentials and ACL for one run; ``listen``: the endpoints the router listens on."""
    folder.mkdir(mode=0o700, parents=True, exist_ok=True)
    folder.chmod(0o700)  # a folder that was there before keeps its mode otherwise
    names = [*TRUSTED, *(f"module-{m}" for m in neighbours)]
    passwords = {name: secrets.token_hex(16) for name in ["router", *names]}
    _write_private(folder / "users.txt", "".join(f"{n}:{p}\n" for n, p in passwords.items()))
    everything = [keys.robot_wildcard(robot)]
    all_messages = ["put", "delete", "declare_subscriber", "query", "declare_queryable", "reply",
                    "liveliness_token", "declare_liveliness_subscriber", "liveliness_query"]
    rules = [_rule("trusted-in", "ingress", all_messages, everything),
             _rule("trusted-out", "egress", all_messages, everything)]
    subjects = [{"id": "trusted", "usernames": list(TRUSTED)}]
    policies = [{"rules": ["trusted-in", "trusted-out"], "subjects": ["trusted"]}]
    for module, plugged in neighbours.items():
        own = module_rules(robot, module, plugged)
        rules += own
        subjects.append({"id": f"module-{module}", "usernames": [f"module-{module}"]})
        policies.append({"rules": [r["id"] for r in own], "subjects": [f"module-{module}"]})
    router = {
        "mode": "router",
        "listen": {"endpoints": listen},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"auth": {"usrpwd": {"user": "router", "password": passwords["router"],
                                          "dictionary_file": str(folder / "users.txt")}}},
        "access_control": {"enabled": True, "default_permission": "deny", "rules": rules,
                           "subjects": subjects, "policies": policies},
    }
    _write_private(folder / "router.json5", json.dumps(router, indent=1))
    clients = {}
    for name in names:
        client = {"transport": {"auth": {"usrpwd": {"user": name, "password": passwords[name]}}}}
        clients[name] = folder / f"{name}.json5"
        _write_private(clients[name], json.dumps(client, indent=1))
    return SecureConfigs(folder / "router.json5", clients)
