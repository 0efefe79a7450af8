"""docs/results can be reproduced bit for bit: one of its trials, run again, gives the very
numbers it records. This fails when a dependency's new release (MuJoCo's above all, see
pyproject.toml) or a change of the code changes the bits of the published runs; then either
the change is undone or docs/results is computed again."""

from __future__ import annotations

import csv
import platform
from pathlib import Path

import pytest

from launch.experiments import Scale, morphology_trial, run_trial
from launch.report import collect, write_results_csv

PUBLISHED = Path(__file__).resolve().parents[2] / "docs" / "results" / "results.csv"


def type1_spsa_seed0(results: Path) -> dict[str, str]:
    with results.open() as f:
        for row in csv.DictReader(f):
            if (row["experiment"], row["condition"], row["seed"]) == ("morphology", "type1-spsa", "0"):
                return row
    raise LookupError(f"{results} has no morphology/type1-spsa seed 0")


@pytest.mark.slow
@pytest.mark.skipif(platform.machine() != "x86_64",
                    reason="docs/results was computed on x86_64; other CPUs may round differently")
def test_a_published_type1_trial_gives_the_same_numbers_again(tmp_path):
    """Every column of the trial's row in results.csv: speeds, convergence time, gait phases."""
    scale = Scale()
    trial = morphology_trial("type1", "spsa", 0, scale, "inproc")
    run_trial(trial.config, str(tmp_path / trial.rel_dir))
    write_results_csv(tmp_path / "results.csv", collect(tmp_path, ("morphology",), scale))
    assert type1_spsa_seed0(tmp_path / "results.csv") == type1_spsa_seed0(PUBLISHED), (
        "the published Type 1 trial of seed 0 gives other numbers: a dependency or the code changed its bits")
