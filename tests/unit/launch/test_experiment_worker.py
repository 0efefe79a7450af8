"""A sweep's worker stops its running trial on SIGTERM and lets it close its files, however
many SIGTERMs follow (the process group's stop, then the sweep's own terminate), then ends."""

from __future__ import annotations

import subprocess
import sys
import time

WORKER = """
import os, signal, sys, time
from pathlib import Path
import launch.cli
from launch import experiments
from launch.config import RunConfig

run_dir = Path(sys.argv[1])

def trial_that_closes_slowly(config, morphology, out_dir, **kwargs):
    try:
        (run_dir / "running").write_text("")
        while True:
            time.sleep(0.01)
    finally:  # like execute_run's: the summary is written here
        os.kill(os.getpid(), signal.SIGTERM)  # the second signal comes while it closes
        time.sleep(0.2)
        (run_dir / "summary.json").write_text("{}")

launch.cli.execute_run = trial_that_closes_slowly
experiments._worker_init()
print(experiments.run_trial(RunConfig(robot="type1", duration_s=5.0), str(run_dir)), flush=True)
"""


def test_a_second_sigterm_does_not_cut_a_stopping_trials_clean_up_short(tmp_path):
    worker = subprocess.Popen([sys.executable, "-c", WORKER, str(tmp_path)], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True)
    try:
        while not (tmp_path / "running").exists():
            assert worker.poll() is None, worker.stderr.read()
            time.sleep(0.01)
        worker.terminate()
        out, err = worker.communicate(timeout=60)
    finally:
        worker.kill()
    assert (tmp_path / "summary.json").exists(), err
    assert out == "" and worker.returncode == 0, err  # ended once the trial closed: it returns to no pool


def test_a_worker_stopped_between_two_trials_runs_no_further_one(tmp_path):
    """A SIGTERM while it sends a trial's result back leaves it stopped but in the pool."""
    script = ("import sys; from launch import experiments; from launch.config import RunConfig; "
              "experiments._stopping = True; "
              "print(experiments.run_trial(RunConfig(robot='type1', duration_s=5.0), sys.argv[1]))")
    done = subprocess.run([sys.executable, "-c", script, str(tmp_path / "trial")], capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0 and done.stdout == "", done.stderr
    assert not (tmp_path / "trial").exists()


SWEEP_OF_ONE_WORKER = """
import multiprocessing, os
from launch import experiments

def trial_with_a_bar():
    experiments._worker_init()
    from launch.cli import ProgressBar
    ProgressBar(10.0, False)  # a trial's, off in a worker, as execute_run makes it
    os._exit(0)  # as run_trial ends a stopped worker

if __name__ == "__main__":
    worker = multiprocessing.get_context("spawn").Process(target=trial_with_a_bar)
    worker.start()
    worker.join()
"""


def test_a_stopped_worker_leaves_the_resource_tracker_nothing_to_warn_of(tmp_path):
    """Every Ctrl-C of a sweep ended in "resource_tracker: There appear to be 2 leaked semaphore
    objects": each worker's progress bar had made a multiprocessing lock that os._exit left."""
    script = tmp_path / "sweep.py"
    script.write_text(SWEEP_OF_ONE_WORKER)
    done = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert "leaked semaphore" not in done.stderr, done.stderr
