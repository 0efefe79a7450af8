"""A saved state (state.pkl) is only read by code of the same STATE_VERSION, so every change
to the attributes of the objects it pickles must bump the version: an old pickle of the same
version would otherwise unpickle into objects that lack the new attributes and fail, or
compute otherwise, on the first step. This test keeps, per version, the attributes of every
class of ours in a saved state; after a deliberate change, bump STATE_VERSION and run
``python -m tests.unit.launch.test_state_layout`` to record the new layout."""

from __future__ import annotations

import json
import pickle
import sys
import tempfile
from pathlib import Path

from launch.config import WINDOWS_PER_ITERATION, Failure, RunConfig
from launch.inproc import STATE_FILE, STATE_VERSION, run_inproc
from launch.recorder import RunRecorder
from world_sim.morphology import load_morphology

LAYOUT_FILE = Path(__file__).with_name("state_layout.json")
OUR_PACKAGES = ("module_agent", "world_sim", "reward_broadcaster", "launch", "bus")


def collect(obj, seen: set[int], layout: dict[str, set[str]]) -> None:
    """Add the attribute names of every object of our classes reachable from ``obj``."""
    if id(obj) in seen:
        return
    seen.add(id(obj))
    if isinstance(obj, dict):
        for value in obj.values():
            collect(value, seen, layout)
    elif isinstance(obj, (list, tuple, set, frozenset)):
        for value in obj:
            collect(value, seen, layout)
    elif type(obj).__module__.split(".")[0] in OUR_PACKAGES and hasattr(obj, "__dict__"):
        layout.setdefault(f"{type(obj).__module__}.{type(obj).__qualname__}", set()).update(vars(obj))
        for value in vars(obj).values():
            collect(value, seen, layout)


def saved_state_layout() -> dict[str, list[str]]:
    """The layout of the states that short runs of every learner save (failure included)."""
    layout: dict[str, set[str]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for learner in ("spsa", "random", "frozen"):
            config = RunConfig(robot="type1", duration_s=5.0, learner=learner, failures=(Failure("left", 2.0),))
            out = Path(tmp) / learner
            out.mkdir()
            recorder = RunRecorder(out, config.to_dict(), WINDOWS_PER_ITERATION, config.reward.measured_s)
            run_inproc(config, load_morphology("type1"), recorder, save_state_to=out / STATE_FILE)
            recorder.close()
            with open(out / STATE_FILE, "rb") as f:
                collect(pickle.load(f)["state"], set(), layout)
    return {name: sorted(attributes) for name, attributes in sorted(layout.items())}


def test_the_saved_state_has_the_layout_recorded_for_its_version():
    recorded = json.loads(LAYOUT_FILE.read_text())
    assert recorded["state_version"] == STATE_VERSION, (
        f"STATE_VERSION is {STATE_VERSION} but {LAYOUT_FILE.name} records version {recorded['state_version']}: "
        "run python -m tests.unit.launch.test_state_layout")
    assert saved_state_layout() == recorded["layout"], (
        "the attributes of a pickled object changed: bump STATE_VERSION in launch/inproc.py, "
        "then run python -m tests.unit.launch.test_state_layout")


if __name__ == "__main__":
    recorded = json.loads(LAYOUT_FILE.read_text())
    layout = saved_state_layout()
    if recorded["state_version"] == STATE_VERSION and recorded["layout"] != layout:  # the old states would load
        sys.exit(f"the layout changed but STATE_VERSION is still {STATE_VERSION}: bump it in launch/inproc.py first")
    LAYOUT_FILE.write_text(json.dumps({"state_version": STATE_VERSION, "layout": layout}, indent=1) + "\n")
    print(f"wrote {LAYOUT_FILE}", file=sys.stderr)
