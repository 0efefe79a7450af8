"""Whose set-points the world waits for, and when a failed module takes part again."""

from __future__ import annotations

import pytest

from bus.schema import SetPoints
from world_sim.attendance import Attendance

MODULES = ("front", "hind", "spine")


def set_points(module: str, tick: int, angle_rad: float = 0.1) -> SetPoints:
    return SetPoints(module, tick, (angle_rad, 0.0, 0.0))


def test_modules_without_set_points_for_the_tick_are_late():
    attendance = Attendance()
    attendance.receive(set_points("front", 4))
    attendance.receive(set_points("hind", 3))
    assert attendance.late(MODULES, 4) == ["hind", "spine"]
    assert attendance.late(MODULES, 3) == ["spine"]


def test_a_failed_module_is_not_waited_for_and_gets_no_targets():
    attendance = Attendance()
    for module in MODULES:
        attendance.receive(set_points(module, 4))
    assert attendance.fail("hind")
    assert not attendance.fail("hind"), "failing twice is reported once"
    assert attendance.late(MODULES, 5) == ["front", "spine"]
    assert sorted(attendance.targets()) == ["front", "spine"]


def test_set_points_sent_before_the_failure_do_not_bring_a_module_back():
    """A module killed after it had answered tick 7 must not rejoin at tick 7 on that answer."""
    attendance = Attendance()
    attendance.receive(set_points("hind", 7))
    attendance.fail("hind")
    assert attendance.rejoining(7) == []
    assert "hind" in attendance.failed


def test_a_failed_module_rejoins_on_current_set_points_only():
    attendance = Attendance()
    attendance.fail("front")
    attendance.receive(set_points("front", 5))  # a hung module catching up on old ticks
    assert attendance.rejoining(9) == []
    attendance.receive(set_points("front", 9, angle_rad=0.3))
    assert attendance.rejoining(9) == ["front"]
    assert attendance.failed == set()
    assert attendance.targets() == {"front": (0.3, 0.0, 0.0)}


def test_a_detached_module_is_forgotten():
    attendance = Attendance()
    attendance.receive(set_points("front", 2))
    attendance.fail("hind")
    attendance.forget("front")
    attendance.forget("hind")
    assert attendance.targets() == {} and attendance.failed == set()
    assert attendance.late(("front",), 2) == ["front"]


def test_all_failed_until_one_module_is_back():
    attendance = Attendance()
    attendance.fail("front")
    attendance.fail("hind")
    assert attendance.all_failed(["front", "hind"]) and not attendance.all_failed(["front", "hind", "spine"])
    attendance.receive(set_points("hind", 3))
    attendance.rejoining(3)
    assert not attendance.all_failed(["front", "hind"])


def test_set_points_of_an_older_or_the_same_tick_are_refused_and_the_first_are_kept():
    """A copy, or set-points held up on the way, arriving after newer ones would make a module
    that answered look late (a false fault), and a copy would replace what the world applies."""
    attendance = Attendance()
    attendance.receive(set_points("front", 10, angle_rad=0.1))
    for tick, angle_rad in ((9, 0.2), (10, 0.3)):
        with pytest.raises(ValueError, match=f"set-points of front for tick {tick} after those for tick 10"):
            attendance.receive(set_points("front", tick, angle_rad))
    assert attendance.late(MODULES, 10) == ["hind", "spine"]
    assert attendance.targets() == {"front": (0.1, 0.0, 0.0)}


RELEASED_AT_S = [10.0 + 0.02 * tick for tick in range(200)]
"""Release times of ticks 0-199, one control period (20 ms) apart."""


def test_a_module_is_overdue_once_a_tick_it_has_not_answered_was_released_the_deadline_ago():
    attendance = Attendance()
    for module, tick in (("front", 150), ("hind", 50), ("spine", 149)):
        attendance.receive(set_points(module, tick))
    now_s = RELEASED_AT_S[150] + 0.001
    # hind has not answered tick 51, released 2 s before now; spine runs one tick behind.
    assert attendance.overdue(MODULES, RELEASED_AT_S, 150, now_s, limit_s=1.9) == ["hind"]
    assert attendance.overdue(MODULES, RELEASED_AT_S, 150, now_s, limit_s=2.1) == []


def test_the_clock_starts_at_a_tick_s_release_not_at_the_module_s_last_message():
    """After the world itself stalled, modules that had answered every tick it released are
    not overdue, however long ago their last set-points came."""
    attendance = Attendance()
    for module in MODULES:
        attendance.receive(set_points(module, 20))
    assert attendance.overdue(MODULES, RELEASED_AT_S, 20, RELEASED_AT_S[20] + 30.0, limit_s=2.0) == []


def test_a_failed_module_is_never_overdue_and_an_attached_one_owes_from_its_attachment():
    attendance = Attendance()
    attendance.fail("front")
    attendance.expect("spine", 140)
    now_s = RELEASED_AT_S[150] + 0.001
    # hind, there from the start, never answered; spine owes set-points from tick 140 only.
    assert attendance.overdue(MODULES, RELEASED_AT_S, 150, now_s, limit_s=0.5) == ["hind"]
    assert attendance.overdue(MODULES, RELEASED_AT_S, 150, now_s, limit_s=0.1) == ["hind", "spine"]
    attendance.forget("spine")
    assert attendance.due_from == {}
