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


A_SWEEP_STOPPED_IN_A_TRIALS_CLEAN_UP = """
import multiprocessing, os, sys, time
from concurrent.futures import ProcessPoolExecutor
from launch import experiments
from launch.cli import stop_signals_ignored

def trial_in_its_clean_up(path):
    with stop_signals_ignored():  # as execute_run ends a trial: the sweep's SIGTERM lands here
        open(path, "w").close()
        time.sleep(1.5)
    return "completed"

if __name__ == "__main__":
    pool = ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn"), initializer=experiments._worker_init)
    future = pool.submit(trial_in_its_clean_up, sys.argv[1])
    while not os.path.exists(sys.argv[1]):
        time.sleep(0.01)
    workers = list(pool._processes.values())
    experiments.stop_workers(workers, stop_s=60.0)
    print([worker.exitcode for worker in workers], flush=True)
    pool.shutdown(wait=True, cancel_futures=True)
"""


def test_a_worker_that_missed_the_sweeps_stop_in_its_trials_clean_up_is_stopped_once_idle(tmp_path):
    """A Ctrl-C while a trial closed (SIGTERM ignored there) left its worker waiting in the pool,
    or running the next trial whole; the sweep then hung at its exit until it was killed."""
    script = tmp_path / "sweep.py"
    script.write_text(A_SWEEP_STOPPED_IN_A_TRIALS_CLEAN_UP)
    done = subprocess.run([sys.executable, str(script), str(tmp_path / "cleaning-up")], capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, done.stderr
    # Ended by a later SIGTERM once idle (sys.exit, or the default action of the next one while
    # it exits), not killed after stop_s.
    assert done.stdout.strip() in ("[0]", "[-15]"), done.stdout + done.stderr
