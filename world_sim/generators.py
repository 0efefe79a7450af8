"""Morphologies made by rule rather than read from a file: ``chain:N`` and ``legged:S``.

- ``chain:N``: a snake of N modules lying flat in a staircase: module i's b half carries
  module i + 1 by its a end, on its left face for even i and its right face for odd i, so the
  snake turns left and right by turns. A straight line of modules end to end is a row of
  spheres that rolls about its long axis: at a fixed gait its window rewards ranged from
  0.2 to 18 cm/s and SPSA got worse over 400 s on three seeds out of three; the staircase
  cannot roll and learns.
- ``legged:S``: a spine of S modules end to end with a pair of legs at each of the spine's
  S + 1 ends and joints, all lying flat. At the hind end the legs sit on the first spine
  module's a end and a right face, at the front end on the last one's b end and b left face,
  and at each joint on the left face of the b half before it and the right face of the a half
  after it. S = 1 is Type 1's layout; S = 2 is a hexapod.
"""

from __future__ import annotations

import re

from world_sim.morphology import Morphology, MorphologyError, parse_morphology

GENERATORS = ("chain", "legged")
MAX_MODULES = 64


def _connection(a: str, b: str) -> dict:
    return {"connectors": [a, b], "rotation": 0}


def chain(n: int) -> dict:
    modules = [f"m{i}" for i in range(n)]
    return {
        "name": f"chain:{n}",
        "description": f"a chain of {n} modules lying flat, turning left and right by turns",
        "root": modules[0],
        "modules": [{"id": m} for m in modules],
        "connections": [_connection(f"{a}.b.{'left' if i % 2 == 0 else 'right'}", f"{b}.a.end")
                        for i, (a, b) in enumerate(zip(modules, modules[1:]))],
    }


def legged(spine_modules: int) -> dict:
    spine = [f"s{i}" for i in range(spine_modules)]
    connections = [_connection(f"{a}.b.end", f"{b}.a.end") for a, b in zip(spine, spine[1:])]
    mounts = [(f"{spine[0]}.a.end", f"{spine[0]}.a.right")]
    mounts += [(f"{a}.b.left", f"{b}.a.right") for a, b in zip(spine, spine[1:])]
    mounts += [(f"{spine[-1]}.b.end", f"{spine[-1]}.b.left")]
    legs = []
    for position, pair in enumerate(mounts):
        for side, mount in zip("ab", pair):
            leg = f"leg{position}{side}"
            legs.append(leg)
            connections.append(_connection(mount, f"{leg}.a.end"))
    return {
        "name": f"legged:{spine_modules}",
        "description": f"a spine of {spine_modules} modules with {len(legs)} legs, lying flat",
        "root": spine[0],
        "modules": [{"id": m} for m in spine + legs],
        "connections": connections,
    }


def generate(spec: str) -> Morphology:
    """The morphology named by ``chain:N`` or ``legged:S``; MorphologyError for anything else."""
    match = re.fullmatch(r"(chain|legged):([1-9][0-9]*|0)", spec)  # ASCII digits, written once: chain:5, not chain:05
    if not match:
        raise MorphologyError(f"{spec}: a generated robot is chain:N or legged:S with whole numbers N, S >= 1")
    kind, size = match.group(1), int(match.group(2))
    n_modules = size if kind == "chain" else 3 * size + 2
    if size < 1:
        raise MorphologyError(f"{spec}: {'N' if kind == 'chain' else 'S'} must be >= 1")
    if n_modules > MAX_MODULES:
        raise MorphologyError(f"{spec}: at most {MAX_MODULES} modules, this would have {n_modules}")
    return parse_morphology(chain(size) if kind == "chain" else legged(size), source=spec)
