"""The launcher's receipt queryable. A process shell that ends right after a burst of messages
loses none of them at a slow reader: closing a Zenoh session drops what the reader has not
read yet, so every shell asks the queryable first (bus.runtime.wait_until_read). And a new
peer that has had the queryable's answer reaches the launcher's subscribers
(bus.runtime.wait_for_launcher)."""

from __future__ import annotations

import subprocess
import sys
import time

import zenoh

from bus import keys
from bus.runtime import serve_receipts, wait_for_launcher
from bus.session import free_tcp_port, loopback_endpoint, zenoh_config
from tests.integration.conftest import dies_with_pytest

ROBOT = "receipt"
BURST = 5000
PAYLOAD_BYTES = 4000
"""A burst of 20 MB, far more than the sockets between the two processes buffer: a writer that
closed its session without waiting would lose what was still on its side (measured: with the
wait removed, messages were lost; with 64-byte payloads nothing was, wait or not)."""
READ_S = 0.0005
"""What the reader spends on each message (s): the burst takes it ≥ 2.5 s to read, the
writer well under that to send."""

WRITER = f"""
import argparse, sys, time
from bus import keys
from bus.runtime import add_process_arguments, run_process
from bus.session import Sender

def burst(session):
    key = keys.status_key("{ROBOT}", "writer")
    probe = session.declare_publisher(key)
    while not probe.matching_status.matching:  # until the reader's subscription has reached this session
        time.sleep(0.01)
    sender = Sender(session, key)
    for i in range({BURST}):
        sender.put(i.to_bytes(4, "big") + bytes({PAYLOAD_BYTES - 4}))

parser = argparse.ArgumentParser()
add_process_arguments(parser, "nothing")
sys.exit(run_process(parser.parse_args(), burst))
"""


def test_a_process_that_ends_after_a_burst_loses_none_of_it_at_a_slow_launcher():
    endpoint = loopback_endpoint(free_tcp_port())
    session = zenoh.open(zenoh_config(listen=[endpoint]))
    received: list[int] = []

    def read_slowly(sample: zenoh.Sample) -> None:
        received.append(int.from_bytes(sample.payload.to_bytes()[:4], "big"))
        time.sleep(READ_S)

    writer = None
    try:
        session.declare_subscriber(keys.all_status(ROBOT), read_slowly)
        serve_receipts(session, ROBOT)
        writer = subprocess.Popen([sys.executable, "-c", WRITER, "--robot", ROBOT, "--connect", endpoint],
                                  stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                  preexec_fn=dies_with_pytest)
        out, _ = writer.communicate(timeout=120)
        assert writer.returncode == 0, out
        # The reader takes ≥ 2.5 s, and far longer on a loaded machine (1273 of the 5000 in 10 s
        # beside a sweep and the suite): the deadline is only for messages that never come.
        deadline = time.monotonic() + 120.0
        while len(received) < BURST and time.monotonic() < deadline:
            time.sleep(0.1)
        assert received == list(range(BURST))
    finally:
        if writer is not None and writer.poll() is None:
            writer.kill()
            writer.wait()
        session.close()


def test_once_the_launcher_has_answered_a_new_peer_reaches_its_subscribers():
    """In peer mode a session that has just opened reaches the launcher only once gossip has
    linked the two; bus.runtime.wait_for_launcher waits for that, so the very first message
    published after it (a restarted broadcaster's first reward) reaches the launcher."""
    endpoint = loopback_endpoint(free_tcp_port())
    received: list[bytes] = []
    sessions = []  # closed whatever fails
    try:
        hub = zenoh.open(zenoh_config(listen=[endpoint]))
        sessions.append(hub)
        launcher = zenoh.open(zenoh_config(connect=[endpoint]))
        sessions.append(launcher)
        launcher.declare_subscriber(keys.reward_key(ROBOT), lambda sample: received.append(sample.payload.to_bytes()))
        serve_receipts(launcher, ROBOT)
        for attempt in range(5):
            newcomer = zenoh.open(zenoh_config(connect=[endpoint]))
            sessions.append(newcomer)
            assert wait_for_launcher(newcomer, ROBOT, timeout_s=10.0)
            newcomer.put(keys.reward_key(ROBOT), bytes([attempt]))
            deadline = time.monotonic() + 5.0
            while len(received) <= attempt and time.monotonic() < deadline:
                time.sleep(0.01)
        assert received == [bytes([attempt]) for attempt in range(5)]
    finally:
        for session in reversed(sessions):
            session.close()


def test_without_a_launcher_the_wait_gives_up():
    session = zenoh.open(zenoh_config(listen=[loopback_endpoint(free_tcp_port())]))
    try:
        started = time.monotonic()
        assert not wait_for_launcher(session, ROBOT, timeout_s=1.5)
        assert time.monotonic() - started >= 1.5
    finally:
        session.close()
