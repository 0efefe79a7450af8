"""`roombots run --out DIR` into a directory that holds an earlier run keeps that run whole,
under another name, and starts the new one in an empty DIR."""

from __future__ import annotations

from launch.cli import main
from reward_broadcaster.core import RewardConfig

RUN = ["run", "--engine", "inproc", "--no-progress", "--duration", str(2 * RewardConfig.window_s)]


def test_an_earlier_run_in_the_out_dir_is_set_aside_not_overwritten(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main([*RUN, "--seed", "1", "--out", str(out)]) == 0
    (out / "trace.mcap").write_bytes(b"an earlier run's trace")
    first_rewards = (out / "rewards.csv").read_bytes()
    capsys.readouterr()
    assert main([*RUN, "--seed", "2", "--out", str(out)]) == 0
    [earlier] = [path for path in tmp_path.iterdir() if path != out]
    assert earlier.name.startswith("demo-")
    assert f"{out} held an earlier run; it is now in {earlier}" in capsys.readouterr().err
    assert (earlier / "rewards.csv").read_bytes() == first_rewards
    assert (earlier / "trace.mcap").exists() and not (out / "trace.mcap").exists()
    assert (out / "rewards.csv").read_bytes() != first_rewards
