"""`roombots bench`: the in-process engine against Zenoh lockstep, in one invocation, and how
the Zenoh engine scales with the number of modules."""

from __future__ import annotations

from pathlib import Path

from bus.trace import TraceError, summarize
from launch.cli import execute_run, prepare_out_dir, run_dir_name
from launch.config import RunConfig
from launch.distributed import DistributedOptions
from launch.experiments import make_config
from world_sim.morphology import load_morphology

SCALING_CHAINS = (2, 5, 10, 20, 30)


class BenchError(RuntimeError):
    """A bench run cannot be written where the bench writes it."""


def _run(robot: str, engine: str, duration_s: float, out_dir: Path, trace: bool = False) -> dict:
    """One run into out_dir; an earlier run there is set aside, as `roombots run` does."""
    try:
        prepare_out_dir(out_dir)
    except ValueError as err:
        raise BenchError(str(err)) from None
    config = make_config(engine, robot=robot, duration=duration_s)  # `roombots run`'s defaults: Type 2's c, say
    return execute_run(config, load_morphology(robot), out_dir, show_progress=False,
                       options=DistributedOptions(trace=trace))


def _traffic(robot: str, duration_s: float, out_dir: Path) -> tuple[float, float]:
    """Messages and bytes per tick on all the robot's keys, from a traced run."""
    traced = _run(robot, "zenoh", duration_s, out_dir, trace=True)
    try:
        stats = summarize(out_dir / "trace.mcap")
    except TraceError as err:
        raise BenchError(str(err)) from None
    ticks = traced["duration_s"] / RunConfig().control_period_s
    return sum(s.count for s in stats) / ticks, sum(s.total_bytes for s in stats) / ticks


BENCH_HEADER = ("robot", "engine", "RTF", "zenoh/inproc", "msgs/tick", "bytes/tick", "tick p50 ms", "tick p99 ms")
SCALING_HEADER = ("modules", "RTF", "msgs/tick", "msgs/tick/module", "bytes/tick", "bytes/tick/module",
                  "tick p50 ms", "tick p99 ms")


def tick_ms(summary: dict, key: str) -> str:
    """A run's tick time figure (tick_p50_ms, tick_p99_ms) as the tables show it: "n/a" for a
    run whose engine did not report its ticks' timing (its world's timing event lost)."""
    value = summary.get(key)
    return "n/a" if value is None else f"{value:.3f}"


def table(header: tuple[str, ...], rows: list[tuple]) -> str:
    """The rows under their header as text, in right-aligned columns."""
    widths = [max(len(str(r[i])) for r in [header, *rows]) for i in range(len(header))]
    return "\n".join("  ".join(str(c).rjust(w) for c, w in zip(row, widths)) for row in [header, *rows])


def run_bench(robots: list[str], duration_s: float, trace_duration_s: float, out_root: Path, rows: list) -> None:
    """Run every robot on both engines, appending BENCH_HEADER's rows to rows as each robot's
    are measured (a bench stopped mid-way still has the robots before)."""
    for robot in robots:
        name = run_dir_name(robot)
        inproc = _run(robot, "inproc", duration_s, out_root / f"{name}-inproc")
        zenoh = _run(robot, "zenoh", duration_s, out_root / f"{name}-zenoh")
        messages, payload = _traffic(robot, trace_duration_s, out_root / f"{name}-zenoh-traced")
        ratio = zenoh["realtime_factor"] / inproc["realtime_factor"]
        rows.append((robot, "inproc", f"{inproc['realtime_factor']:.1f}", "", "0", "0",
                     tick_ms(inproc, "tick_p50_ms"), tick_ms(inproc, "tick_p99_ms")))
        rows.append((robot, "zenoh lockstep", f"{zenoh['realtime_factor']:.1f}", f"{ratio:.2f}", f"{messages:.1f}",
                     f"{payload:.0f}", tick_ms(zenoh, "tick_p50_ms"), tick_ms(zenoh, "tick_p99_ms")))


def run_scaling(duration_s: float, trace_duration_s: float, out_root: Path, rows: list, sizes=SCALING_CHAINS) -> None:
    """Chains of growing length in Zenoh lockstep: speed and traffic, in total and per module,
    appended to rows as SCALING_HEADER's, one chain at a time."""
    for n in sizes:
        robot = f"chain:{n}"
        timed = _run(robot, "zenoh", duration_s, out_root / f"chain{n}")
        messages, payload = _traffic(robot, trace_duration_s, out_root / f"chain{n}-traced")
        rows.append((n, f"{timed['realtime_factor']:.2f}", f"{messages:.1f}", f"{messages / n:.2f}", f"{payload:.0f}",
                     f"{payload / n:.0f}", tick_ms(timed, "tick_p50_ms"), tick_ms(timed, "tick_p99_ms")))
