"""Taking everything a queue holds at once, as the inbox and the trace writer both do."""

from __future__ import annotations

import queue


def take_waiting(items: queue.Queue | queue.SimpleQueue) -> list:
    """Every item ``items`` holds now, oldest first, taken without waiting."""
    taken = []
    while True:
        try:
            taken.append(items.get_nowait())
        except queue.Empty:
            return taken
