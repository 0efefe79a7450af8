"""MCAP traces of bus traffic: recording, a per-key summary and the neighbour-only check.

A trace holds one JSON message per received payload (topic = key) and, as metadata named
``roombots``, the robot name, schema version and physical neighbour graph. Records are
flushed as soon as they are written, so a run killed mid-way leaves a readable prefix.
"""

from __future__ import annotations

import bisect
import contextlib
import dataclasses
import json
import logging
import os
import queue
import struct
import sys
import threading
import typing
from collections import Counter
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from mcap.exceptions import EndOfFile, InvalidMagic, McapError
from mcap.records import Channel, Header, Message, Metadata
from mcap.stream_reader import StreamReader
from mcap.writer import Writer

from bus.keys import check_id, parse_key
from bus.queues import take_waiting
from bus.schema import MESSAGE_TYPES, SCHEMA_VERSION, MessageError, decode_any

logger = logging.getLogger(__name__)

METADATA_NAME = "roombots"

_JSON_TYPES = {bool: "boolean", int: "integer", float: "number", str: "string", tuple: "array", dict: "object"}


class TraceError(Exception):
    """A trace file that cannot be read."""


def _check_graph(neighbours: Mapping[str, Sequence[str]]) -> dict[str, list[str]]:
    graph = {
        check_id("module", module): sorted({check_id("neighbour", n) for n in linked})
        for module, linked in neighbours.items()
    }
    for module, linked in graph.items():
        if module in linked:
            raise ValueError(f"neighbour graph lists {module!r} as its own neighbour")
        for other in linked:
            if module not in graph.get(other, ()):
                raise ValueError(
                    f"neighbour graph not symmetric: {module!r} lists {other!r}, not vice versa"
                )
    return graph


def _json_schema(cls: type) -> bytes:
    hints = typing.get_type_hints(cls)
    properties = {
        f.name: {"type": _JSON_TYPES[typing.get_origin(hints[f.name]) or hints[f.name]]}
        for f in dataclasses.fields(cls)
    }
    properties["wire_bytes"] = {"type": "integer"}
    return json.dumps({"title": cls.__name__, "type": "object", "properties": properties}).encode()


class TraceWriter:
    """Write received bus payloads to an MCAP file.

    ``record`` may be called from any thread and only queues the payload; a thread of the
    writer's own decodes and writes the queue in arrival order, flushing the file after each
    batch it takes. So a Zenoh callback that records returns at once: recording inside the
    callback held up the other messages of the callback's link (a module's status reports
    among them) by up to 8 s on a loaded machine.
    """

    def __init__(self, path: str | Path, robot: str, neighbours: Mapping[str, Sequence[str]]):
        graph = _check_graph(neighbours)
        check_id("robot", robot)
        self._file = open(path, "wb")
        self._writer = Writer(self._file, use_chunking=False)
        self._writer.start(profile="roombots", library="roombots bus.trace")
        self._writer.add_metadata(
            METADATA_NAME,
            {
                "robot": robot,
                "schema_version": str(SCHEMA_VERSION),
                "neighbours": json.dumps(graph),
            },
        )
        self._file.flush()
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._queue: queue.Queue[tuple[str, int, bytes] | None] = queue.Queue()
        self._closed = False
        self._failed = False
        self._thread = threading.Thread(target=self._write_queued, name="trace-writer", daemon=True)
        self._thread.start()

    def __enter__(self) -> TraceWriter:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def _channel(self, key: str) -> int:
        """Channel of ``key``, with the JSON schema of the message type that travels on it."""
        if key not in self._channels:
            try:
                cls = MESSAGE_TYPES.get(parse_key(key).kind)
            except ValueError:
                cls = None
            if cls is not None and cls.TYPE not in self._schemas:
                self._schemas[cls.TYPE] = self._writer.register_schema(
                    cls.__name__, "jsonschema", _json_schema(cls)
                )
            schema_id = 0 if cls is None else self._schemas[cls.TYPE]
            self._channels[key] = self._writer.register_channel(key, "json", schema_id)
        return self._channels[key]

    def record(self, key: str, log_time_ns: int, payload: bytes) -> None:
        """Queue ``payload`` received on ``key`` at ``log_time_ns`` (ns since the Unix epoch)."""
        if self._closed:
            logger.debug("trace closed, dropped a message on %s", key)
            return
        self._queue.put((key, log_time_ns, payload))

    def flush(self) -> None:
        """Return once every payload recorded so far is written and flushed to the file."""
        if not self._closed:
            self._queue.join()

    def _write(self, key: str, log_time_ns: int, payload: bytes) -> None:
        try:
            data = {**dataclasses.asdict(decode_any(key, payload)), "wire_bytes": len(payload)}
        except MessageError as bad:
            data = {"undecodable": True, "wire_bytes": len(payload), "error": str(bad)}
        self._writer.add_message(self._channel(key), log_time_ns, json.dumps(data).encode(), log_time_ns)

    def _write_queued(self) -> None:
        while True:
            batch = [self._queue.get(), *take_waiting(self._queue)]
            try:
                if not self._failed:
                    for item in batch:
                        if item is not None:
                            self._write(*item)
                    self._file.flush()
            except Exception:  # a full disk, say: the run goes on, its trace ends here
                self._failed = True
                logger.exception("cannot write the trace any more; it ends here")
            for _ in batch:
                self._queue.task_done()
            if None in batch:
                return

    def close(self) -> None:
        """Write what is queued and the MCAP summary (none after a failed write: the file then
        reads up to its last whole record), and close the file; later records are dropped."""
        if self._closed:
            return
        self._closed = True
        self._queue.put(None)
        self._thread.join()
        if self._failed:  # it may end in a torn record: a summary after it would make the file unreadable
            with contextlib.suppress(OSError), self._file:
                pass
            return
        try:
            with self._file:
                self._writer.finish()
        except OSError as err:
            logger.error("cannot finish the trace %s (it is readable up to its last record): %s", self._file.name, err)


def scan(
    path: str | Path, on_message: Callable[[str, int, dict], None], warn_if_cut: bool = True
) -> dict[str, list[str]] | None:
    """Call ``on_message(key, log_time_ns, data)`` per message in file order; return the graph.

    The neighbour graph is None if the trace has no ``roombots`` metadata. A file that ends
    mid-record (a killed run) is read up to that record, with a warning if ``warn_if_cut``.
    """
    topics: dict[int, str] = {}
    metadata: dict[str, str] | None = None
    started = False
    try:
        with open(path, "rb") as stream:
            try:
                for record in StreamReader(stream).records:
                    started = started or isinstance(record, Header)
                    if isinstance(record, Channel):
                        topics[record.id] = record.topic
                    elif isinstance(record, Metadata) and record.name == METADATA_NAME:
                        metadata = record.metadata
                    elif isinstance(record, Message):
                        if record.channel_id not in topics:
                            raise TraceError(f"cannot read trace {path}: a message on channel {record.channel_id}, "
                                             "which no record before it declares (a damaged file)")
                        on_message(topics[record.channel_id], record.log_time, json.loads(record.data))
            except (EndOfFile, struct.error):  # struct.error: cut inside a record's fixed-size fields
                if not started or stream.tell() < os.fstat(stream.fileno()).st_size:
                    raise  # not a cut: nothing read yet, or a bad record before the end
                if warn_if_cut:
                    logger.warning("trace %s ends mid-record (run killed?); read what precedes it", path)
        return None if metadata is None else _check_graph(json.loads(metadata["neighbours"]))
    except (EndOfFile, struct.error, InvalidMagic) as bad:
        raise TraceError(f"cannot read trace {path}: {_unreadable_why(path, started, bad)}") from None
    except OSError as bad:  # not there, a directory, no permission: what the system says is enough
        raise TraceError(f"cannot read trace {path}: {bad.strerror or bad}") from None
    except McapError as bad:
        raise TraceError(f"cannot read trace {path}: a damaged MCAP file ({bad})") from None
    # TypeError, AttributeError: a valid MCAP file whose messages or graph are not of our shapes
    except (KeyError, ValueError, TypeError, AttributeError) as bad:
        detail = f"no field {bad}" if isinstance(bad, KeyError) else str(bad)
        raise TraceError(f"cannot read trace {path}: an MCAP file, but no roombots trace this version reads "
                         f"({detail})") from None


MCAP_MAGIC = b"\x89MCAP0\r\n"
"""The eight bytes an MCAP file begins and ends with."""


def _unreadable_why(path: str | Path, started: bool, bad: Exception) -> str:
    """Why the MCAP reader stopped in a file (EndOfFile, struct.error, InvalidMagic): how far it
    got, and how the file begins, tell a damaged trace from a file that is none."""
    if started:
        return "its closing magic is damaged" if isinstance(bad, InvalidMagic) else "a record before its end is damaged"
    try:
        with open(path, "rb") as stream:
            begins = stream.read(len(MCAP_MAGIC))
    except OSError as err:  # gone or changed since it was read
        return f"it cannot be read again ({err.strerror or err})"
    if begins == MCAP_MAGIC:
        return "it ends inside its header"
    return "it is empty" if not begins else "it is no MCAP file (it does not begin as one)"


@dataclass(frozen=True)
class KeyStats:
    """Traffic on one key: ``rate_hz`` over the whole trace's log-time span, wire bytes."""

    key: str
    count: int
    rate_hz: float
    total_bytes: int

    @property
    def mean_bytes(self) -> float:
        """Mean wire bytes per message."""
        return self.total_bytes / self.count if self.count else 0.0


def summarize(path: str | Path) -> list[KeyStats]:
    """Per-key statistics, sorted by key; rates are 0 when the trace spans no time."""
    counts: Counter[str] = Counter()
    sizes: Counter[str] = Counter()
    first_ns = last_ns = None

    def tally(key: str, log_time_ns: int, data: dict) -> None:
        nonlocal first_ns, last_ns
        counts[key] += 1
        sizes[key] += data["wire_bytes"]
        first_ns = log_time_ns if first_ns is None else min(first_ns, log_time_ns)
        last_ns = log_time_ns if last_ns is None else max(last_ns, log_time_ns)

    scan(path, tally)
    span_s = (last_ns - first_ns) / 1e9 if counts else 0.0
    return [
        KeyStats(key, counts[key], counts[key] / span_s if span_s else 0.0, sizes[key])
        for key in sorted(counts)
    ]


def format_summary(stats: Sequence[KeyStats]) -> str:
    """Aligned text table of ``stats`` with a total row."""
    total = KeyStats(
        "total",
        sum(s.count for s in stats),
        sum(s.rate_hz for s in stats),
        sum(s.total_bytes for s in stats),
    )
    header = ("key", "messages", "rate_hz", "total_B", "mean_B")
    rows = [
        (s.key, str(s.count), f"{s.rate_hz:.2f}", str(s.total_bytes), f"{s.mean_bytes:.1f}")
        for s in (*stats, total)
    ]
    width = [max(len(row[i]) for row in (header, *rows)) for i in range(len(header))]

    def line(row: Sequence[str]) -> str:
        return "  ".join(
            [row[0].ljust(width[0])] + [c.rjust(w) for c, w in zip(row[1:], width[1:], strict=True)]
        )

    rule = "-" * len(line(header))
    return "\n".join([line(header), rule, *map(line, rows[:-1]), rule, line(rows[-1])])


MORPHOSIS_EVENTS = ("module_attached", "module_detached")


@dataclass
class _Morphosis:
    """The trace's neighbour graph (see ``scan``), the changes of its world's attach and detach
    events, and the events that say no change (a stranger's, or a broken world's)."""

    graph: dict[str, list[str]] | None
    changes: list[tuple[int, dict[str, list[str]]]]
    """(tick, neighbour graph from that tick on, after the tick's last change), in tick order."""
    unreadable: Counter[str]
    """Per key, the attach and detach events whose tick or graph cannot be read."""
    first_unreadable: dict[str, str]
    """Per key, why the first of them cannot be read."""


def _morphosis(path: str | Path) -> _Morphosis:
    changes = []
    unreadable: Counter[str] = Counter()
    first_unreadable: dict[str, str] = {}

    def visit(key: str, log_time_ns: int, data: dict) -> None:
        if data.get("undecodable"):  # on a key that is no roombots key, say: check reports it
            return
        if parse_key(key).kind == "event" and data.get("event") in MORPHOSIS_EVENTS:
            try:
                fields = json.loads(data["fields_json"])
                tick = fields["tick"]
                if isinstance(tick, bool) or not isinstance(tick, int) or tick < 0:
                    raise ValueError(f"tick {tick!r} is no tick")
                changes.append((tick, _check_graph(fields["neighbours"])))
            except (ValueError, KeyError, TypeError, AttributeError) as err:
                unreadable[key] += 1
                first_unreadable.setdefault(key, f"{data['event']}: {type(err).__name__}: {err}")

    graph = scan(path, visit)
    last_of_tick = dict(sorted(changes, key=lambda change: change[0]))  # several changes can share a tick
    return _Morphosis(graph, list(last_of_tick.items()), unreadable, first_unreadable)


def check(path: str | Path) -> list[str]:
    """Problems with the neighbour-only rule in the trace (empty list: the trace passes).

    Every clock message must travel between modules that are physical neighbours at the
    message's tick (the graph of the metadata, changed by the world's attach and detach
    events from their tick on), with a key that names the payload's sender and receiver,
    and every link must carry at least one message while it exists. Undecodable payloads on
    any key are problems too.
    """
    morphosis = _morphosis(path)
    graph, changes = morphosis.graph, morphosis.changes
    if graph is None:
        return [f"trace has no {METADATA_NAME!r} metadata with the neighbour graph"]
    starts = [tick for tick, _ in changes]
    links: Counter[tuple[str, str, int]] = Counter()  # (sender, receiver, epoch)
    strays: Counter[tuple[str, str]] = Counter()
    mismatched: Counter[tuple[str, str, str]] = Counter()
    undecodable: Counter[str] = Counter()
    first_error: dict[str, str] = {}
    epochs: list[dict[str, list[str]]] = []

    def visit(key: str, log_time_ns: int, data: dict) -> None:
        if data.get("undecodable"):
            undecodable[key] += 1
            first_error.setdefault(key, data.get("error", "?"))
            return
        parsed = parse_key(key)
        if parsed.kind == "clock":
            epoch = bisect.bisect_right(starts, data["tick"])
            if parsed.receiver in epochs[epoch].get(parsed.sender, ()):
                links[parsed.sender, parsed.receiver, epoch] += 1
            else:
                strays[parsed.sender, parsed.receiver] += 1
            if (data["sender"], data["receiver"]) != (parsed.sender, parsed.receiver):
                mismatched[key, data["sender"], data["receiver"]] += 1

    epochs += [graph, *(g for _, g in changes)]
    scan(path, visit, warn_if_cut=False)  # the first pass warned
    problems = [
        f"{count} undecodable messages on {key} (first: {first_error[key]})"
        for key, count in sorted(undecodable.items())
    ]
    problems += [
        f"{count} attach or detach events on {key} that change no graph (first: {morphosis.first_unreadable[key]})"
        for key, count in sorted(morphosis.unreadable.items())
    ]
    problems += [
        f"clock message from {sender} to {receiver}, which are not neighbours ({count} messages)"
        for (sender, receiver), count in sorted(strays.items())
    ]
    problems += [
        f"clock key {key} carries a payload from {sender} to {receiver} ({count} messages)"
        for (key, sender, receiver), count in sorted(mismatched.items())
    ]
    problems += [
        f"no clock message from {module} to its neighbour {other}" + (f" after tick {starts[epoch - 1]}" if epoch else "")
        for epoch, graph_then in enumerate(epochs)
        for module, linked in sorted(graph_then.items())
        for other in linked
        if (module, other, epoch) not in links
    ]
    return problems


def summary_main(path: str | Path) -> int:
    """Print the summary table of a trace; exit code 0, or 2 if the file is unreadable."""
    try:
        stats = summarize(path)
    except TraceError as bad:
        print(bad, file=sys.stderr)
        return 2
    print(format_summary(stats))
    return 0


def check_main(path: str | Path) -> int:
    """Print the check result of a trace; exit code 0 (pass), 1 (problems) or 2 (unreadable)."""
    try:
        problems = check(path)
    except TraceError as bad:
        print(bad, file=sys.stderr)
        return 2
    for problem in problems:
        print(problem)
    print(f"{path}: {len(problems)} problem(s)" if problems else f"{path}: ok")
    return 1 if problems else 0
