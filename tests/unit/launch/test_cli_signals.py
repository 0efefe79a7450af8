"""`roombots run` stops at the first Ctrl-C or SIGTERM and ignores later ones until it is done."""

from __future__ import annotations

import os
import signal

import pytest

from launch.cli import stopped_by_the_first_signal


@pytest.mark.parametrize("first, second", [(signal.SIGINT, signal.SIGINT), (signal.SIGTERM, signal.SIGINT),
                                           (signal.SIGINT, signal.SIGTERM)])
def test_the_first_stop_signal_interrupts_and_later_ones_cannot_cut_the_clean_up_short(first, second):
    before = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    cleaned_up = False
    with stopped_by_the_first_signal():
        try:
            os.kill(os.getpid(), first)
            raise AssertionError("the first signal must interrupt")
        except KeyboardInterrupt:
            os.kill(os.getpid(), second)
            cleaned_up = True
    assert cleaned_up
    assert (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)) == before
