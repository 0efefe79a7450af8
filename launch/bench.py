"""`roombots bench`: the in-process engine against Zenoh lockstep, in one invocation."""

from __future__ import annotations

from pathlib import Path

from bus.trace import summarize
from launch.cli import execute_run
from launch.config import RunConfig
from launch.distributed import DistributedOptions
from world_sim.morphology import load_morphology


def _run(robot: str, engine: str, duration_s: float, out_dir: Path, trace: bool = False) -> dict:
    config = RunConfig(robot=robot, duration_s=duration_s, engine=engine)
    return execute_run(config, load_morphology(robot), out_dir, show_progress=False,
                       options=DistributedOptions(trace=trace))


def run_bench(robots: list[str], duration_s: float, trace_duration_s: float, out_root: Path) -> str:
    """Run every robot on both engines and return the table as text."""
    header = ("robot", "engine", "RTF", "zenoh/inproc", "msgs/tick", "bytes/tick", "tick p50 ms", "tick p99 ms")
    rows = []
    for robot in robots:
        inproc = _run(robot, "inproc", duration_s, out_root / f"{robot}-inproc")
        zenoh = _run(robot, "zenoh", duration_s, out_root / f"{robot}-zenoh")
        traced_dir = out_root / f"{robot}-zenoh-traced"
        traced = _run(robot, "zenoh", trace_duration_s, traced_dir, trace=True)
        stats = summarize(traced_dir / "trace.mcap")
        ticks = traced["duration_s"] / RunConfig().control_period_s
        messages = sum(s.count for s in stats) / ticks
        payload = sum(s.total_bytes for s in stats) / ticks
        ratio = zenoh["realtime_factor"] / inproc["realtime_factor"]
        rows.append((robot, "inproc", f"{inproc['realtime_factor']:.1f}", "", "0", "0",
                     f"{inproc['tick_p50_ms']:.3f}", f"{inproc['tick_p99_ms']:.3f}"))
        rows.append((robot, "zenoh lockstep", f"{zenoh['realtime_factor']:.1f}", f"{ratio:.2f}", f"{messages:.1f}",
                     f"{payload:.0f}", f"{zenoh['tick_p50_ms']:.3f}", f"{zenoh['tick_p99_ms']:.3f}"))
    widths = [max(len(str(r[i])) for r in [header, *rows]) for i in range(len(header))]
    lines = ["  ".join(str(c).rjust(w) for c, w in zip(row, widths)) for row in [header, *rows]]
    return "\n".join(lines)
