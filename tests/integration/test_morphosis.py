"""Hot-plugged modules over Zenoh: a module attached to a running Type 1 robot gets its own
process and couples with its neighbour only; one detached ends; the run equals the
in-process run bit for bit and the trace keeps to the (changing) neighbour graph. Two
modules are attached at one iteration start, the second into the first, and two detached
at another, so that the engines make several changes at one tick."""

from __future__ import annotations

import json
import math

import pytest
from mcap.reader import make_reader

from bus import keys
from bus.trace import check
from tests.shared import assert_same_run

ATTACH_S, DETACH_S, DURATION_S = 5.0, 15.0, 25.0
CONTROL_PERIOD_S = 0.02
ARGS = ("run", "--robot", "type1", "--duration", str(DURATION_S), "--seed", "5", "--no-progress",
        "--attach", f"extra:spine.a.left@{ATTACH_S}", "--attach", f"tail:extra.b.end@{ATTACH_S}",
        "--detach", f"left@{DETACH_S}", "--detach", f"right@{DETACH_S}")


def phase_gap(a: tuple[float, float], b: tuple[float, float]) -> float:
    """|phase(a) − phase(b)| of two clock states (x, y), wrapped to [0, π]."""
    gap = math.atan2(a[1], a[0]) - math.atan2(b[1], b[0])
    return abs(math.atan2(math.sin(gap), math.cos(gap)))


@pytest.fixture(scope="module")
def runs(tmp_path_factory, request):
    from tests.integration.conftest import PATIENT, Roombots

    roombots = Roombots()
    request.addfinalizer(roombots.cleanup)
    out = tmp_path_factory.mktemp("morphosis")
    for engine, extra in (("inproc", ()), ("zenoh", ("--trace", *PATIENT))):
        done = roombots.run(*ARGS, "--engine", engine, "--out", str(out / engine), *extra)
        assert done.returncode == 0, done.stderr
    return out


def trace_messages(path):
    with open(path, "rb") as stream:
        for _, channel, message in make_reader(stream).iter_messages():
            yield channel.topic, json.loads(message.data)


@pytest.mark.slow
def test_a_run_with_attach_and_detach_equals_the_inproc_run(runs):
    assert_same_run(runs / "inproc", runs / "zenoh")
    events = [json.loads(line) for line in (runs / "zenoh" / "events.jsonl").read_text().splitlines()]
    assert [(e["event"], e["module"], e["t_s"]) for e in events] == [
        ("module_attached", "extra", ATTACH_S), ("module_attached", "tail", ATTACH_S),
        ("module_detached", "left", DETACH_S), ("module_detached", "right", DETACH_S)]
    for module in ("extra", "tail"):  # the launcher started both
        assert module in (runs / "zenoh" / "logs" / f"module-{module}.log").read_text()
    summary = json.loads((runs / "zenoh" / "summary.json").read_text())
    assert set(summary["module_dropped_messages"].values()) == {0}, "no clock of a rewired link counts as malformed"


@pytest.mark.slow
def test_the_trace_follows_the_changing_neighbour_graph(runs):
    path = runs / "zenoh" / "trace.mcap"
    assert check(path) == []
    links = {(p.sender, p.receiver) for p in map(keys.parse_key, (t for t, _ in trace_messages(path))) if p.kind == "clock"}
    expected = {("extra", "spine"), ("spine", "extra"), ("extra", "tail"), ("tail", "extra")}
    assert expected <= links
    assert not {link for link in links if "extra" in link or "tail" in link} - expected


@pytest.mark.slow
def test_only_the_modules_whose_links_change_are_told(runs):
    told = {}
    for log in (runs / "zenoh" / "logs").glob("module-*.log"):
        told[log.stem.removeprefix("module-")] = log.read_text().count("-> neighbours") - 1  # minus the handshake
    assert told == {"spine": 3, "front": 0, "hind": 0, "left": 0, "right": 0, "extra": 1, "tail": 0}
    for module in ("left", "right"):
        assert "detached from the robot" in (runs / "zenoh" / "logs" / f"module-{module}.log").read_text()


@pytest.mark.slow
def test_the_new_modules_clock_converges_to_its_neighbours_phase(runs):
    clocks: dict[tuple[str, int], tuple[float, float]] = {}
    for topic, data in trace_messages(runs / "zenoh" / "trace.mcap"):
        if keys.parse_key(topic).kind == "clock" and data["sender"] in ("extra", "spine", "front"):
            clocks[data["sender"], data["tick"]] = (data["x"], data["y"])
    first = round(ATTACH_S / CONTROL_PERIOD_S)
    ticks = sorted(t for m, t in clocks if m == "extra")
    assert ticks[0] == first and ticks[-1] == round(DURATION_S / CONTROL_PERIOD_S) - 1
    gaps = [phase_gap(clocks["extra", t], clocks["spine", t]) for t in ticks]
    assert gaps[0] > 0.5  # it starts at its own initial phase
    # and within 5 s is as close to the spine's as a leg that was there from the start (the
    # motors pull each clock a little, so no two clocks agree exactly)
    leg_gaps = [phase_gap(clocks["front", t], clocks["spine", t]) for t in ticks[-250:]]
    assert max(gaps[-250:]) < max(leg_gaps) + 0.1 < 0.3
    assert sum(gaps[-250:]) / 250 < 0.1
