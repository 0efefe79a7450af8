"""Traces record bus traffic, summarise it, and check the neighbour-only rule."""

import json
import shutil
import subprocess
import sys
import threading

import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from bus import keys
from bus.schema import SCHEMA_VERSION, ClockState, Event, SetPoints, Tick
from bus.trace import (
    MCAP_MAGIC,
    METADATA_NAME,
    TraceError,
    TraceWriter,
    check,
    check_main,
    format_summary,
    summarize,
    summary_main,
)

ROBOT = "r1"
CHAIN = {"a": ["b"], "b": ["c", "a"], "c": ["b"]}
LINKS = [("a", "b"), ("b", "a"), ("b", "c"), ("c", "b")]
S = 1_000_000_000


def record_clock(trace, sender, receiver, tick, key_sender=None):
    key = keys.clock_link_key(ROBOT, key_sender or sender, receiver)
    trace.record(key, tick * S, ClockState(sender, receiver, tick, 0.5, -0.5).encode())


def write(path, links=LINKS, ticks=2, graph=CHAIN):
    with TraceWriter(path, ROBOT, graph) as trace:
        for tick in range(ticks):
            trace.record(
                keys.tick_key(ROBOT), tick * S, Tick(tick, tick * 0.05).encode()
            )
            for sender, receiver in links:
                record_clock(trace, sender, receiver, tick)
        return trace


def test_trace_is_valid_mcap_with_graph_metadata_and_json_messages(tmp_path):
    path = tmp_path / "run.mcap"
    write(path, ticks=1)
    with open(path, "rb") as stream:
        reader = make_reader(stream)
        (metadata,) = list(reader.iter_metadata())
        messages = [(c.topic, json.loads(m.data)) for _, c, m in reader.iter_messages()]
    assert metadata.name == METADATA_NAME
    assert metadata.metadata["robot"] == ROBOT
    assert metadata.metadata["schema_version"] == str(SCHEMA_VERSION)
    assert json.loads(metadata.metadata["neighbours"]) == {"a": ["b"], "b": ["a", "c"], "c": ["b"]}
    payload = Tick(0, 0.0).encode()
    assert messages[0] == (
        keys.tick_key(ROBOT),
        {"tick": 0, "sim_time_s": 0.0, "wire_bytes": len(payload)},
    )
    assert [topic for topic, _ in messages[1:]] == [
        keys.clock_link_key(ROBOT, s, r) for s, r in LINKS
    ]


def test_valid_neighbour_exchange_passes(tmp_path, capsys):
    path = tmp_path / "run.mcap"
    write(path)
    assert check(path) == []
    assert check_main(path) == 0
    assert "ok" in capsys.readouterr().out


def test_clock_message_between_non_neighbours_is_reported(tmp_path, capsys):
    path = tmp_path / "run.mcap"
    write(path, links=[*LINKS, ("a", "c")], ticks=3)
    assert check(path) == ["clock message from a to c, which are not neighbours (3 messages)"]
    assert check_main(path) == 1
    assert "a to c" in capsys.readouterr().out


def test_missing_exchange_is_reported(tmp_path):
    path = tmp_path / "run.mcap"
    write(path, links=[("a", "b"), ("b", "a"), ("b", "c")])
    assert check(path) == ["no clock message from c to its neighbour b"]


def test_key_payload_mismatch_and_undecodable_payloads_are_reported(tmp_path):
    path = tmp_path / "run.mcap"
    with TraceWriter(path, ROBOT, CHAIN) as trace:
        for sender, receiver in LINKS:
            record_clock(trace, sender, receiver, 0)
        record_clock(trace, "c", "b", 1, key_sender="a")
        trace.record(keys.setpoints_key(ROBOT, "a"), 2 * S, b"\xc1")
        trace.record(f"roombots/{ROBOT}/debug/foo", 2 * S, b"\x90")  # a key no process of ours uses
    problems = check(path)
    assert len(problems) == 3
    assert problems[0] == f"1 undecodable messages on roombots/{ROBOT}/debug/foo (first: not a roombots key: " \
                          f"'roombots/{ROBOT}/debug/foo')"
    assert problems[1].startswith("1 undecodable messages on roombots/r1/module/a/setpoints")
    assert (
        problems[2]
        == "clock key roombots/r1/link/a/b/clock carries a payload from c to b (1 messages)"
    )


def test_summary_counts_rates_and_bytes(tmp_path, capsys):
    path = tmp_path / "run.mcap"
    write(path, ticks=3)  # log times 0, 1, 2 s: a 2 s span
    stats = {s.key: s for s in summarize(path)}
    tick = stats[keys.tick_key(ROBOT)]
    size = len(Tick(0, 0.0).encode())
    assert (tick.count, tick.rate_hz, tick.total_bytes, tick.mean_bytes) == (3, 1.5, 3 * size, size)
    assert len(stats) == 5
    table = format_summary(list(stats.values()))
    lines = table.splitlines()
    assert len({len(line) for line in lines}) == 1  # aligned
    assert lines[-1].split()[:3] == ["total", "15", "7.50"]
    assert summary_main(path) == 0
    assert capsys.readouterr().out.strip() == table


def test_undecodable_payload_is_recorded_with_its_size(tmp_path):
    path = tmp_path / "run.mcap"
    with TraceWriter(path, ROBOT, CHAIN) as trace:
        trace.record("not/a/roombots/key", 0, b"abc")
    with open(path, "rb") as stream:
        ((_, channel, message),) = list(make_reader(stream).iter_messages())
    data = json.loads(message.data)
    assert channel.topic == "not/a/roombots/key"
    assert (data["undecodable"], data["wire_bytes"]) == (True, 3)


def test_unclosed_and_truncated_traces_are_readable(tmp_path):
    path = tmp_path / "run.mcap"
    trace = TraceWriter(path, ROBOT, CHAIN)
    try:
        for tick in range(4):
            trace.record(
                keys.setpoints_key(ROBOT, "a"), tick * S, SetPoints("a", tick, (0.0,) * 3).encode()
            )
        trace.flush()
        assert summarize(path)[0].count == 4  # as a killed run leaves it
        cut = tmp_path / "cut.mcap"
        shutil.copy(path, cut)
        with open(cut, "r+b") as stream:
            stream.truncate(cut.stat().st_size - 3)
        assert summarize(cut)[0].count == 3
    finally:
        trace.close()
    assert summarize(path)[0].count == 4
    trace.record(keys.tick_key(ROBOT), 0, b"")  # after close: dropped, not an error


def test_a_truncated_trace_is_checked_with_one_warning(tmp_path, caplog):
    path = tmp_path / "run.mcap"
    write(path, ticks=3)
    with open(path, "r+b") as stream:  # cut inside the summary section a closed trace ends with
        stream.truncate(path.stat().st_size - 3)
    assert check(path) == []
    assert [r.message for r in caplog.records].count(f"trace {path} ends mid-record (run killed?); "
                                                     "read what precedes it") == 1


def test_record_is_thread_safe(tmp_path):
    path = tmp_path / "run.mcap"
    # Without a tiny switch interval the threads hardly interleave, and an unlocked writer passes too.
    interval = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)
    try:
        record_from_threads(path)
    finally:
        sys.setswitchinterval(interval)
    assert [s.count for s in summarize(path)] == [500, 500, 500]


def record_from_threads(path):
    with TraceWriter(path, ROBOT, CHAIN) as trace:

        def burst(module):
            for tick in range(500):
                trace.record(
                    keys.setpoints_key(ROBOT, module),
                    tick,
                    SetPoints(module, tick, (0.0,) * 3).encode(),
                )

        threads = [threading.Thread(target=burst, args=(m,)) for m in CHAIN]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join()


def test_record_returns_while_the_file_is_still_being_written(tmp_path, monkeypatch):
    """A Zenoh callback records: it must not wait for the decoding and the disk."""
    path = tmp_path / "run.mcap"
    writing = threading.Event()
    write = TraceWriter._write

    def held_write(self, *item):
        writing.wait()
        write(self, *item)

    monkeypatch.setattr(TraceWriter, "_write", held_write)
    with TraceWriter(path, ROBOT, CHAIN) as trace:
        caller = threading.Thread(target=lambda: [record_clock(trace, "a", "b", tick) for tick in range(100)])
        caller.start()
        caller.join(timeout=10.0)  # a guard against a hang, not a measure of speed
        returned = not caller.is_alive()
        writing.set()
    assert returned
    assert [s.count for s in summarize(path)] == [100]


def test_a_trace_that_cannot_be_written_ends_without_stopping_the_run(tmp_path, monkeypatch, caplog):
    path = tmp_path / "run.mcap"
    trace = TraceWriter(path, ROBOT, CHAIN)
    record_clock(trace, "a", "b", 0)
    trace.flush()

    def full_disk(*_):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(TraceWriter, "_write", full_disk)
    for tick in range(1, 4):
        record_clock(trace, "a", "b", tick)
    trace.flush()  # returns: the failed records are dropped, not left queued
    trace.close()
    assert [r.message for r in caplog.records] == ["cannot write the trace any more; it ends here"]
    assert [s.count for s in summarize(path)] == [1]


def test_trace_without_graph_metadata_fails_the_check(tmp_path):
    path = tmp_path / "foreign.mcap"
    with open(path, "wb") as stream:
        writer = Writer(stream)
        writer.start()
        writer.finish()
    assert check(path) == ["trace has no 'roombots' metadata with the neighbour graph"]


@pytest.mark.parametrize("message, graph", [(b"[1, 2]", None), (b'{"undecodable": true}', "[]")])
def test_a_valid_mcap_file_of_other_shapes_exits_2_with_a_message(tmp_path, capsys, message, graph):
    path = tmp_path / "foreign.mcap"
    with open(path, "wb") as stream:
        writer = Writer(stream)
        writer.start()
        if graph is not None:
            writer.add_metadata(METADATA_NAME, {"robot": ROBOT, "neighbours": graph})
        writer.add_message(writer.register_channel(keys.tick_key(ROBOT), "json", 0), 1, message, 1)
        writer.finish()
    assert summary_main(path) == 2 and check_main(path) == 2
    assert capsys.readouterr().err.count("cannot read trace") == 2


@pytest.mark.parametrize("content, why", [
    (None, "No such file or directory"), (b"", "it is empty"),
    (b"MCAP", "it is no MCAP file (it does not begin as one)"), (MCAP_MAGIC + b"\x01\x02\x03", "it ends inside its header"),
    (b"not an mcap file at all", "it is no MCAP file (it does not begin as one)")])
def test_unreadable_files_exit_2_with_a_message(tmp_path, capsys, content, why):
    """In words, not Python's exception names ('error: unpack requires a buffer of 8 bytes',
    'InvalidMagic: ...')."""
    path = tmp_path / "bad.mcap"
    if content is not None:
        path.write_bytes(content)
    with pytest.raises(TraceError, match="cannot read trace"):
        summarize(path)
    assert summary_main(path) == 2
    assert check_main(path) == 2
    assert capsys.readouterr().err.splitlines() == [f"cannot read trace {path}: {why}"] * 2


def test_a_trace_damaged_before_its_end_is_named_so(tmp_path):
    path = tmp_path / "run.mcap"
    write(path, ticks=3)
    data = bytearray(path.read_bytes())
    header_end = 8 + 9 + int.from_bytes(data[9:17], "little")  # magic, then the header's opcode, length, content
    data[header_end:header_end + 9] = b"\xff" * 9  # the next record: an unknown opcode, a length past the end
    path.write_bytes(bytes(data))
    with pytest.raises(TraceError) as raised:
        summarize(path)
    assert str(raised.value).startswith(f"cannot read trace {path}: a damaged MCAP file (unknown (opcode 255) record")
    write(path, ticks=3)
    path.write_bytes(path.read_bytes()[:-1] + b"?")
    with pytest.raises(TraceError, match="its closing magic is damaged"):
        summarize(path)


def test_a_message_on_a_channel_never_declared_is_named_a_damage(tmp_path):
    """It read 'no field 3', as if the file were of another program."""
    path = tmp_path / "run.mcap"
    with open(path, "wb") as stream:
        writer = Writer(stream)
        writer.start()
        writer.add_metadata(METADATA_NAME, {"robot": ROBOT, "neighbours": "{}"})
        writer.add_message(3, 1, b"{}", 1)
        writer.finish()
    with pytest.raises(TraceError, match=f"cannot read trace {path}: a message on channel 3, which no record before "
                                         r"it declares \(a damaged file\)"):
        summarize(path)


def test_writer_rejects_bad_graphs_and_robot_names(tmp_path):
    with pytest.raises(ValueError, match="not symmetric"):
        TraceWriter(tmp_path / "x.mcap", ROBOT, {"a": ["b"], "b": []})
    with pytest.raises(ValueError, match="'a' as its own neighbour"):
        TraceWriter(tmp_path / "x.mcap", ROBOT, {"a": ["a"]})
    with pytest.raises(ValueError, match="'bad/robot'"):
        TraceWriter(tmp_path / "x.mcap", "bad/robot", CHAIN)
    assert not (tmp_path / "x.mcap").exists()


def test_every_message_type_records_with_a_json_schema(tmp_path):
    """A trace must accept every message that travels on a robot key."""
    from tests.unit.bus.test_schema import KEYS, SAMPLES

    path = tmp_path / "all.mcap"
    with TraceWriter(path, ROBOT, CHAIN) as trace:
        for cls, sample in SAMPLES.items():
            trace.record(KEYS[cls], S, sample.encode())
    with open(path, "rb") as stream:
        decoded = [json.loads(m.data) for _, _, m in make_reader(stream).iter_messages()]
    assert len(decoded) == len(SAMPLES)
    assert not any(d.get("undecodable") for d in decoded)
    with open(path, "rb") as stream:
        summary = make_reader(stream).get_summary()
    schemas = {summary.schemas[channel.schema_id].name: summary.schemas[channel.schema_id].encoding
               for channel in summary.channels.values()}
    assert schemas == {cls.__name__: "jsonschema" for cls in SAMPLES}


def record_change(trace, event, module, tick, graph):
    fields = json.dumps({"module": module, "tick": tick, "neighbours": graph})
    trace.record(keys.event_key(ROBOT), tick * S, Event(tick * 0.05, event, fields).encode())


GROWN = {**CHAIN, "c": ["b", "d"], "d": ["c"]}
"""CHAIN with module d plugged into c."""


def record_links(trace, links, ticks):
    for tick in ticks:
        for sender, receiver in links:
            record_clock(trace, sender, receiver, tick)


def test_links_follow_the_attach_and_detach_events(tmp_path):
    path = tmp_path / "run.mcap"
    with TraceWriter(path, ROBOT, CHAIN) as trace:
        record_links(trace, LINKS, range(2))
        # d attached at tick 2; the event may be recorded after its first clocks
        record_links(trace, [*LINKS, ("c", "d"), ("d", "c")], range(2, 4))
        record_change(trace, "module_attached", "d", 2, GROWN)
        record_change(trace, "module_detached", "a", 4, {"b": ["c"], "c": ["b", "d"], "d": ["c"]})
        record_links(trace, [("b", "c"), ("c", "b"), ("c", "d"), ("d", "c")], range(4, 6))
        record_clock(trace, "a", "b", 3)  # a's last clock, late but before the detachment: fine
    assert check(path) == []


def test_a_link_used_outside_its_lifetime_is_reported(tmp_path):
    path = tmp_path / "run.mcap"
    with TraceWriter(path, ROBOT, CHAIN) as trace:
        record_links(trace, LINKS, range(4))
        record_clock(trace, "d", "c", 1)  # before d was attached
        record_change(trace, "module_attached", "d", 2, GROWN)
    assert check(path) == ["clock message from d to c, which are not neighbours (1 messages)",
                           "no clock message from c to its neighbour d after tick 2",
                           "no clock message from d to its neighbour c after tick 2"]


@pytest.mark.parametrize("fields", ["{}", '{"tick": "2", "neighbours": {}}', '{"tick": 2, "neighbours": ["d"]}', '{"tick": 2}'])
def test_an_attach_event_that_says_no_graph_is_a_problem_not_an_unreadable_trace(fields, tmp_path):
    path = tmp_path / "run.mcap"
    with TraceWriter(path, ROBOT, CHAIN) as trace:
        record_links(trace, LINKS, range(2))
        for _ in range(3):  # one problem for them all, as for undecodable messages on a key
            trace.record(keys.event_key(ROBOT), S, Event(0.05, "module_attached", fields).encode())
        trace.record(keys.event_key(ROBOT), S, Event(0.05, "module_attached", '{"tick": "3"}').encode())
    [problem] = check(path)
    assert problem.startswith(f"4 attach or detach events on {keys.event_key(ROBOT)} that change no graph "
                              "(first: module_attached: ")


class TearingFile:
    """A trace file whose next write, once torn, stops half-way with a full disk; later writes
    succeed (space freed meanwhile)."""

    def __init__(self, stream):
        self._stream = stream
        self.tear = False

    def write(self, data):
        if self.tear:
            self.tear = False
            self._stream.write(data[:len(data) // 2])
            self._stream.flush()
            raise OSError(28, "No space left on device")
        return self._stream.write(data)

    def __getattr__(self, name):
        return getattr(self._stream, name)

    def __enter__(self):
        return self

    def __exit__(self, *exc_info):
        self._stream.close()


def test_a_trace_torn_by_a_failed_write_stays_readable_up_to_the_tear(tmp_path, monkeypatch):
    import bus.trace

    opened = []
    monkeypatch.setattr(bus.trace, "open", lambda *args: opened.append(TearingFile(open(*args))) or opened[-1],
                        raising=False)
    path = tmp_path / "run.mcap"
    trace = TraceWriter(path, ROBOT, CHAIN)
    record_clock(trace, "a", "b", 0)
    trace.flush()
    opened[0].tear = True
    record_clock(trace, "a", "b", 1)
    trace.flush()
    record_clock(trace, "a", "b", 2)
    trace.close()  # a summary written after the torn record would make the whole file unreadable
    assert [s.count for s in summarize(path)] == [1]


def test_a_summary_piped_into_a_reader_that_stops_early_ends_quietly(tmp_path):
    """`roombots trace summary T | head -1`: the launcher's stdout is a pipe closed before it writes."""
    path = tmp_path / "run.mcap"
    write(path, ticks=3)
    proc = subprocess.Popen([sys.executable, "-m", "launch", "trace", "summary", str(path)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    proc.stdout.close()
    err = proc.stderr.read()
    assert proc.wait(timeout=120) == 141, err
    assert "Traceback" not in err and "BrokenPipeError" not in err, err
