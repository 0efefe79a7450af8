"""`roombots bench` measures real runs: its traffic columns come from the trace of a Zenoh
run, and its ratio from the two engines' real-time factors."""

from __future__ import annotations

import json

from launch.cli import main


def test_a_bench_counts_the_messages_of_a_traced_zenoh_run(tmp_path, capsys):
    code = main(["bench", "--robots", "chain:1", "--duration", "2.5", "--trace-duration", "2.5",
                 "--out", str(tmp_path)])
    out = capsys.readouterr().out
    assert code == 0, out
    header, inproc, zenoh = (line.split() for line in out.strip().splitlines()[-3:])
    assert header[:3] == ["robot", "engine", "RTF"] and inproc[:2] == ["chain:1", "inproc"]
    assert zenoh[:3] == ["chain:1", "zenoh", "lockstep"]
    rtf = {name: json.loads((tmp_path / f"chain_1-{name}" / "summary.json").read_text())["realtime_factor"]
           for name in ("inproc", "zenoh")}
    assert float(zenoh[4]) == round(rtf["zenoh"] / rtf["inproc"], 2)
    assert (tmp_path / "chain_1-zenoh-traced" / "trace.mcap").is_file()
    messages_per_tick, bytes_per_tick = float(zenoh[5]), float(zenoh[6])
    assert messages_per_tick >= 2, "each tick has at least the world's tick and the module's set-points"
    assert bytes_per_tick > 10 * messages_per_tick, "a message is a msgpack map of several fields"
