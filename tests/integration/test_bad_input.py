"""Bad files and options stop `roombots run` before any process starts: exit code 2 and
one message naming the file, field and value. The console script itself is run for a bad file;
the many cases of options go through its entry point in this process."""

from __future__ import annotations

import json
import signal
import socket
import subprocess
import sys

import pytest

from bus.session import free_tcp_port
from tests.in_process_cli import roombots_here
from tests.integration.conftest import Roombots

SPINE_AND_LEG = {"root": "spine", "modules": [{"id": "spine"}, {"id": "leg", "pose": [-1, 0, 0]}],
                 "connections": [{"connectors": ["spine.b.end", "leg.a.end"]}]}


def variant(**changes):
    return {**json.loads(json.dumps(SPINE_AND_LEG)), **changes}


BAD_FILES = {
    "unknown connector": (variant(connections=[{"connectors": ["spine.b.top", "leg.a.end"]}]),
                          "unknown connector 'spine.b.top'"),
    "module attached twice": (variant(connections=[{"connectors": ["spine.b.end", "leg.a.end"]},
                                                   {"connectors": ["spine.a.end", "leg.b.end"]}]), "attached twice"),
    "connector used twice": (variant(modules=[{"id": "spine"}, {"id": "leg"}, {"id": "leg2"}],
                                     connections=[{"connectors": ["spine.b.end", "leg.a.end"]},
                                                  {"connectors": ["spine.b.end", "leg2.a.end"]}]), "already used"),
    "disconnected graph": (variant(modules=[{"id": "spine"}, {"id": "leg"}, {"id": "lonely"}]), "not connected"),
    "overlapping modules": (variant(modules=[{"id": "spine"}, {"id": "l1"}, {"id": "l2"}],
                                    connections=[{"connectors": ["spine.a.end", "l1.a.right"]},
                                                 {"connectors": ["spine.a.left", "l2.a.left"]}]), "overlap"),
    "bad pose value": (variant(modules=[{"id": "spine"}, {"id": "leg", "pose": [9, 0, 0]}]), "pose"),
}


def roombots(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "launch", *args], capture_output=True, text=True, timeout=60)


@pytest.mark.parametrize("case", BAD_FILES)
def test_a_bad_morphology_file_stops_the_run_with_exit_code_2(case, tmp_path, capsys):
    data, problem = BAD_FILES[case]
    path = tmp_path / "robot.json"
    path.write_text(json.dumps(data))
    out = tmp_path / "out"
    code, err = roombots_here(capsys, "run", "--robot", str(path), "--duration", "4", "--out", str(out))
    assert code == 2
    assert str(path) in err and problem in err
    assert not out.exists(), "no run may start"


def test_invalid_json_is_named(tmp_path):
    path = tmp_path / "broken.json"
    path.write_text("{ not json")
    done = roombots("run", "--robot", str(path), "--out", str(tmp_path / "out"))
    assert done.returncode == 2 and "broken.json" in done.stderr and "not valid JSON" in done.stderr


@pytest.mark.parametrize("options, message", [
    (["--duration", "-5"], "--duration: must be a number > 0, got '-5'"),
    (["--window", "0.03"], "--window must be a multiple of the control period"),
    (["--window", "2", "--settle", "2"], "--settle must be in [0, --window = 2), got 2"),
    (["--settle", "2.4999999999"],  # shorter than the window, as long in ticks: no reward would ever come
     "--settle (2.4999999999) leaves no tick of the 2.5 s window measured at a control period of 0.02 s"),
    (["--duration", "1"], "--duration must hold at least one 2.5 s window, got 1.0"),
    (["--control-period", "0.003"], "--control-period (0.003 s) must be a whole number of physics steps, "
                                    "--physics-step (0.002 s)"),
    (["--physics-step", "0.003"], "--control-period (0.02 s) must be a whole number of physics steps, "
                                  "--physics-step (0.003 s)"),
    (["--control-period", "0.0200000001"], "--control-period (0.0200000001 s) must be a whole number of physics "
                                           "steps, --physics-step (0.002 s)"),  # not rounded to look whole
    (["--duration", "20", "--fail", "ghost@1"], "--fail names module 'ghost', which type1 does not have"),
    (["--duration", "20", "--fail", "spine@5", "--fail", "spine@10"], "--fail names module 'spine' more than once"),
    (["--freeze-on-fail"], "--freeze-on-fail: only with --fail (without a failure nothing is frozen)"),
    (["--physics", "module_mass_kg=1e-12"],  # MuJoCo's compiler refuses it: here, not once the files are written
     "MuJoCo cannot build the robot with these settings: Error: error 'inertia must have positive eigenvalues'"),
    (["--fail", "spine"], "--fail must look like MODULE@SECONDS, got 'spine'"),
    (["--fail", "spine@1.2.3"], "--fail time must be a number of seconds, got '1.2.3'"),
    (["--detach", "left@1e"], "--detach time must be a number of seconds, got '1e'"),
    (["--fail", "spine@1e400"], "--fail time must be a finite number of seconds, got 1e400"),
    (["--spsa-c", "0.6"], "--spsa-c must be < 0.5, got 0.6"),
    (["--duration", "5", "--fail", "spine@100"], "--fail spine@100: not before the run ends at 5 s"),
    (["--terrain", "-0.1"], "--terrain: must be a number >= 0, got '-0.1'"),
    (["--terrain", "flat"], "--terrain: must be a number >= 0, got 'flat'"),
    (["--terrain", "5"], "--terrain 5 makes slopes of up to 12.5"),
    (["--terrain", "0.5", "--physics", "friction=0.5"], "at most 0.2 m with this friction"),
    (["--duration", "inf"], "--duration: must be a number > 0, got 'inf'"),
    (["--window", "1e-10"], "--window must be at least one control period (0.02 s), got 1e-10"),
    (["--duration", "1e12"], "--duration must be at most 2e+06 s (1e+08 control ticks), got 1e+12"),
    (["--physics-step", "0.03"], "--physics contact_timeconst_s (0.01 s) must be at least 2 * --physics-step (0.03 s)"),
    (["--physics-step", "1e-300"], "--physics-step 1e-300 s makes 2e+298 physics steps per control period"),
    (["--seed", "1.5"], "--seed: must be an integer >= 0, got '1.5'"),
    (["--servo-velocity-gain", "0"], "--servo-velocity-gain: must be a number > 0, got '0'"),
    (["--servo-position-gain", "-1"], "--servo-position-gain: must be a number > 0, got '-1'"),
    (["--physics", "bounce=0.5"], "no physics field 'bounce'"),
    (["--physics", "timestep_s=0.001"], "timestep_s has its own option, --physics-step"),
    (["--physics", "friction"], "expected FIELD=VALUE"),
    (["--cpg", "omega=1"], "no oscillator field 'omega'"),
    (["--cpg", "substeps=1.5"], "substeps must be an integer, got '1.5'"),
    (["--cpg", "substeps=" + "9" * 400], "substeps must be an integer in [1, 1000], got 999"),
    (["--cpg", "gamma=-1"], "gamma must be > 0, got -1.0"),
    (["--cpg", "clock_radius=1e200"], "--cpg clock_radius must be small enough that μ = radius² is finite"),
    (["--duration", "20", "--attach", "plumless:spine.a.left@4", "--attach", "buckeroo:spine.b.right@8"],
     "modules 'buckeroo' and 'plumless' would draw the same random perturbations"),
    (["--physics", "restitution=1.5"], "restitution must be in [0, 1), got 1.5"),
    (["--physics", "friction=nan"], "friction must be a finite number, got 'nan'"),
    (["--physics", "friction=0"], "friction must be > 0, got 0.0"),
    (["--no-such-option"], "unrecognized arguments"),
    (["--robot", "type3"], "no such morphology file"),
    (["--robot", "legged:0"], "legged:0: S must be >= 1"),
    (["--learner", "genetic"], "invalid choice"),
    (["--attach", "extra@10"], "--attach must look like MODULE:PARENT.HALF.FACE@SECONDS"),
    (["--duration", "20", "--attach", "extra:spine.b.left@1"], "connector spine.b.left is already used"),
    (["--duration", "20", "--attach", "front:spine.a.left@1"], "duplicate module id 'front'"),
    (["--attach", "extra:spine.a.left@0"], "--attach time must be > 0"),
    (["--duration", "5", "--attach", "extra:spine.a.left@9"],
     "--attach extra takes effect at 10 s, not before the run ends at 5 s"),
    (["--duration", "20", "--detach", "spine@1"], "the root module carries the robot"),
    (["--duration", "20", "--attach", "extra:spine.a.left@4", "--detach", "extra@5"],
     "--attach extra and --detach extra both take effect at 5 s, the same iteration start"),
    (["--duration", "20", "--detach", "ghost@1"], "detaching ghost: no such module"),
    (["--robot", "legged:2", "--duration", "60", "--attach", "extra:leg0b.a.left@40"], "overlap"),
    (["--settle", "0.01"], "--settle must be a multiple of the control period 0.02 s, got 0.01"),
    (["--duration", "20", "--fail", "extra@1", "--attach", "extra:spine.a.left@2"], "does not have at 1.0 s"),
    (["--engine", "inproc", "--external-world", "--trace"], "--trace, --external-world: only with --engine zenoh"),
    (["--engine", "inproc", "--sync", "realtime"], "--sync realtime: only with --engine zenoh"),
    (["--engine", "inproc", "--sync", "lockstep"], "--sync lockstep: only with --engine zenoh"),
    (["--zenoh-port", "99999"], "--zenoh-port: must be a TCP port, 1 to 65535, got '99999'"),
    (["--zenoh-port", "9" * 400], "--zenoh-port: must be a TCP port, 1 to 65535, got '999"),
    (["--router", "192.0.2.1:7447"], "--router: must be a Zenoh endpoint PROTOCOL/ADDRESS"),
    (["--engine", "zenoh", "--router", "tcp/192.0.2.1:7447", "--secure"],
     "--router: not with --secure, which starts a router of its own"),
    (["--engine", "zenoh", "--router", "tcp/192.0.2.1:7447", "--zenoh-port", "7447"], "--router: not with --zenoh-port"),
    (["--engine", "zenoh", "--secure-listen", "tcp/0.0.0.0:7448"], "--secure-listen: only with --secure"),
    (["--engine", "zenoh", "--secure", "--secure-listen", "tcp/192.0.2.1:7448"],  # an address of no host here
     "--secure-listen tcp/192.0.2.1:7448: the router cannot listen there (Cannot assign requested address)"),
    (["--engine", "zenoh", "--secure", "--duration", "20", "--attach", "extra:spine.a.left@4"],
     "--secure cannot be combined with --attach/--detach"),
    (["--engine", "inproc", "--name", "alpha"], "--name: only with --engine zenoh"),
    (["--engine", "inproc", "--step-deadline", "10"], "--step-deadline: only with --engine zenoh"),
    (["--engine", "zenoh", "--step-deadline", "0"], "--step-deadline: must be a number > 0, got '0'"),
    (["--engine", "zenoh", "--name", "a/b"], "--name: robot name must match"),
])
def test_bad_options_stop_the_run_with_exit_code_2(options, message, tmp_path, capsys):
    out = tmp_path / "out"
    code, err = roombots_here(capsys, "run", "--duration", "4", *options, "--out", str(out))  # a later --duration wins
    assert code == 2, err
    assert message in err.strip().splitlines()[-1], "the error, not the usage text, must say it"
    assert not out.exists()


@pytest.mark.parametrize("value, message", [
    ("no_such_package_of_learners:make", "the learner 'broken' (no_such_package_of_learners:make) cannot be loaded: "
                                         "ModuleNotFoundError: No module named 'no_such_package_of_learners'"),
    ("tests.unit.module_agent.test_learners:make_misnamed", "the learner 'broken' builds a learner named"),
    ("module_agent.learners:RandomSearchLearner", "the learner 'broken' cannot be built: TypeError: "
                                                  "RandomSearchLearner.__init__() takes 3 positional arguments"),
    ("builtins:slice", "the learner 'broken' builds a slice, no Learner"),  # a factory of something else
])
def test_a_learner_of_another_package_that_cannot_be_built_is_refused_before_the_run(value, message, tmp_path, capsys,
                                                                                      monkeypatch):
    """It was first built in the run: a traceback, beside a run folder of 0 windows."""
    from importlib.metadata import EntryPoint

    from module_agent import learners

    entry = EntryPoint("broken", value, learners.LEARNER_ENTRY_POINTS)
    monkeypatch.setitem(learners.LEARNERS, "broken", learners._loaded_when_used(entry))
    out = tmp_path / "out"
    code, err = roombots_here(capsys, "run", "--learner", "broken", "--duration", "4", "--out", str(out))
    assert code == 2 and err.strip().splitlines()[-1].startswith(f"roombots run: error: {message}"), err
    assert not out.exists()


@pytest.mark.parametrize("command", [["run", "--robot", "type3"], ["bench", "--robots", "type3"],
                                     ["render", "nowhere", "--out", "x.mp4"], ["plot", "nowhere"],
                                     ["experiment", "all", "--report-only", "--out", "nowhere"]])
def test_a_value_that_cannot_be_used_is_refused_in_one_line_without_the_usage(command, capsys):
    code, err = roombots_here(capsys, *command)
    assert code == 2 and len(err.strip().splitlines()) == 1, err
    assert err.startswith(f"roombots {command[0]}: error: ")


@pytest.mark.parametrize("command", [["run"], ["bench"], ["experiment", "all"], ["render", "nowhere"]])
def test_an_empty_out_is_refused_rather_than_taken_for_the_working_directory(command, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    code, err = roombots_here(capsys, *command, "--out", "")
    assert code == 2 and "argument --out: must name a path, got ''" in err
    assert list(tmp_path.iterdir()) == []


def test_a_zenoh_port_in_use_is_refused_before_anything_starts(tmp_path, capsys):
    with socket.socket() as holder:
        holder.bind(("127.0.0.1", 0))
        holder.listen()
        port = holder.getsockname()[1]
        code, err = roombots_here(capsys, "run", "--zenoh-port", str(port), "--out", str(tmp_path / "out"))
    assert code == 2 and err.strip().splitlines()[-1].endswith(f"--zenoh-port {port}: the port is in use on 127.0.0.1")
    assert not (tmp_path / "out").exists()


def test_a_process_whose_listen_port_is_taken_gets_no_hint_about_credentials():
    """Credentials cannot explain a port that cannot be bound: only a failure to connect."""
    with socket.socket() as holder:
        holder.bind(("127.0.0.1", 0))
        holder.listen()
        done = subprocess.run([sys.executable, "-m", "reward_broadcaster", "--no-scouting", "--listen",
                               f"tcp/127.0.0.1:{holder.getsockname()[1]}", "--startup-timeout", "1"],
                              capture_output=True, text=True, timeout=30)
    assert done.returncode == 1 and "cannot open the Zenoh session" in done.stderr, done.stderr
    assert "--zenoh-config" not in done.stderr


@pytest.mark.parametrize("with_credentials", [False, True])
def test_a_process_that_cannot_reach_its_endpoint_gives_up_after_its_startup_timeout(tmp_path, with_credentials):
    """With credentials the cause may be the file: a router refuses wrong ones as if it were down."""
    with socket.socket() as probe:  # a port nobody listens on
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    (tmp_path / "module-a.json5").write_text("{}")
    credentials = ["--zenoh-config", str(tmp_path / "module-a.json5")] if with_credentials else []
    done = subprocess.run([sys.executable, "-m", "reward_broadcaster", "--mode", "client", "--connect",
                           f"tcp/127.0.0.1:{port}", "--startup-timeout", "1", *credentials], capture_output=True,
                          text=True, timeout=30)
    assert done.returncode == 1
    assert "cannot open the Zenoh session: Unable to connect" in done.stderr and "Traceback" not in done.stderr
    assert ".rs:" not in done.stderr, "Zenoh's place in its Rust source means nothing to a user"
    assert ("is --zenoh-config this process's own file, of this run" in done.stderr) == with_credentials
    assert ("give this process its --zenoh-config (DIR/secure/<its name>.json5)" in done.stderr) != with_credentials


def test_a_router_that_cannot_listen_says_so_in_one_line():
    done = roombots("router", "--listen", "tcp/192.0.2.1:7447")  # an address of no interface here
    assert done.returncode == 1
    assert done.stderr.strip().splitlines() == [done.stderr.strip()] and "cannot start the router" in done.stderr


@pytest.fixture
def no_router_opens(monkeypatch):
    """A refused router fails at once here, where an opened one would listen."""
    import zenoh

    def opened(config):
        raise AssertionError("a router was opened")

    monkeypatch.setattr(zenoh, "open", opened)


def test_a_router_told_nowhere_to_listen_is_refused(capsys, no_router_opens):
    """Zenoh's default would listen on every interface's port 7447."""
    code, err = roombots_here(capsys, "router")
    assert code == 2
    assert "give --listen ENDPOINT or a --zenoh-config FILE that sets listen/endpoints" in err.strip().splitlines()[-1]


@pytest.mark.parametrize("listen, problem", [
    ("", "leaves listen/endpoints at Zenoh's default, every interface's port 7447"),
    ('listen: { endpoints: ["tcp/[::]:7447"] },', "leaves listen/endpoints at Zenoh's default, every interface's port 7447"),
    ("listen: { endpoints: [] },", "gives a router no listen/endpoints"),
    ('listen: { endpoints: { peer: ["tcp/127.0.0.1:0"] } },', "gives a router no listen/endpoints"),
])
def test_a_router_whose_config_file_sets_it_no_endpoints_is_refused(tmp_path, capsys, no_router_opens, listen,
                                                                       problem):
    """Zenoh's default listens on every interface's port 7447; no endpoint at all, nowhere. The
    refusal comes before the router takes the signals, which would stay taken in this process."""
    config = tmp_path / "router.json5"
    config.write_text(f"{{ {listen} scouting: {{ multicast: {{ enabled: false }} }} }}")
    handler = signal.getsignal(signal.SIGINT)
    code, err = roombots_here(capsys, "router", "--zenoh-config", str(config))
    assert code == 2
    assert f"{config} {problem}" in err.strip().splitlines()[-1]
    assert signal.getsignal(signal.SIGINT) is handler


@pytest.mark.parametrize("listen", ['["tcp/127.0.0.1:{port}"]', '{{ router: ["tcp/127.0.0.1:{port}"] }}'])
def test_a_router_says_the_endpoints_its_config_file_gives_it(tmp_path, listen):
    port = free_tcp_port()
    config = tmp_path / "router.json5"
    config.write_text(f"{{ listen: {{ endpoints: {listen.format(port=port)} }} }}")
    runner = Roombots()  # this file's roombots() runs a command to its end
    try:
        line = runner.start("router", "--zenoh-config", str(config)).stderr.readline()
    finally:
        runner.cleanup()
    assert line.endswith(f"up, listening on tcp/127.0.0.1:{port}; Ctrl-C stops it\n"), line


def test_a_router_given_a_broken_config_file_is_refused_without_zenohs_place_in_its_source(tmp_path):
    broken = tmp_path / "router.json5"
    broken.write_text("{ nonsense")
    done = roombots("router", "--zenoh-config", str(broken))
    assert done.returncode == 2, done.stderr
    assert f"roombots router: error: cannot load Zenoh config file '{broken}'" in done.stderr
    assert ".rs:" not in done.stderr and "Traceback" not in done.stderr


@pytest.mark.parametrize("options, message", [
    (["--robots", "type1", "nonsense"], "nonsense: no such morphology file"),
    (["--duration", "1"], "--duration must hold at least one 2.5 s window, got 1.0"),
    (["--trace-duration", "2"], "--trace-duration must hold at least one 2.5 s window, got 2.0"),
])
def test_bad_bench_options_stop_it_before_any_run(options, message, tmp_path, capsys):
    code, err = roombots_here(capsys, "bench", *options, "--out", str(tmp_path / "bench"))
    assert code == 2 and message in err.strip().splitlines()[-1]
    assert not (tmp_path / "bench").exists()


def test_a_robot_that_roombots_run_refuses_stops_bench_before_any_run(tmp_path, capsys):
    """A morphology file that loads but whose modules overlap in the zero posture."""
    from tests.unit.world_sim.test_morphology_errors import OVERLAPPING

    path = tmp_path / "overlap.json"
    path.write_text(json.dumps(OVERLAPPING))
    code, err = roombots_here(capsys, "bench", "--robots", str(path), "--out", str(tmp_path / "bench"))
    assert code == 2 and "overlap in the zero posture" in err.strip().splitlines()[-1]
    assert not (tmp_path / "bench").exists()


@pytest.mark.parametrize("content, message", [
    ({"run": {}, "morphology": "type1"}, "not a world.json (the run directory's DIR/world.json): no world, n_ticks, serve"),
    ([1], "no morphology, world, n_ticks, serve"),
    ("{ not json", "Expecting property name"),
    pytest.param("[" * 100_000 + "]" * 100_000, "nested too deeply", id="nested-too-deeply"),
])
def test_a_world_given_a_run_config_that_is_no_world_json_stops_at_once(content, message, tmp_path, capsys):
    from world_sim.__main__ import main as world_main

    path = tmp_path / "config.json"
    path.write_text(content if isinstance(content, str) else json.dumps(content))
    assert world_main(["--run-config", str(path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: {path}: ") and message in err


def a_world_json(**changes) -> dict:
    """The world.json of a 20 s Type 1 run with its left leg failing at 10 s, some fields changed."""
    from launch.config import Failure, RunConfig
    from launch.distributed import world_spec
    from world_sim.morphology import load_morphology

    config = RunConfig(duration_s=20.0, failures=(Failure("left", 10.0),))
    return json.loads(json.dumps(world_spec(config, load_morphology("type1")))) | changes


@pytest.mark.parametrize("changes, message", [
    ({"n_ticks": "1000"}, "n_ticks must be an integer >= 0, got '1000'"),
    ({"failures": [{"module": "ghost", "tick": 10}]}, "failures: ghost at tick 10: the robot has no such module then"),
    ({"failures": [{"module": "left", "tick": 5000}]}, "failures: left at tick 5000 is not in ticks 0 to 999"),
    ({"failures": [{"module": "left"}]}, "failures: each must be an object with a module and a tick, "
                                         "got {'module': 'left'}"),
    ({"failures": ["left@5"]}, "failures: each must be an object with a module and a tick, got 'left@5'"),
    ({"failures": [{"module": "left", "tick": "5"}, {"module": "right", "tick": 3}]},
     "failures: left at tick '5' is not in ticks 0 to 999"),
    ({"morphosis": [{"kind": "attach", "module": "extra", "tick": 0, "parent": "spine.a.left"}]},
     "morphosis: the attach of extra at tick 0 is not in ticks 1 to 999"),
    ({"morphosis": [{"kind": "detach", "module": "left", "tick": 250}], "failures": [{"module": "left", "tick": 500}]},
     "failures: left at tick 500: the robot has no such module then"),
    ({"morphosis": [{"kind": "detach", "module": "left", "tick": 500}, {"kind": "attach", "module": "left", "tick": 500,
                                                                        "parent": "spine.a.left"}]},
     "morphosis: the detach and the attach of left are both at tick 500; give them ticks of different iterations"),
    ({"n_ticks": 10 ** 30}, "n_ticks must be below 100000001, got 1000000000000000000000000000000"),
    # Built in the settings query's callback, it failed there on every query, with no answer.
    ({"serve": ["not", "an", "object"]}, "serve must be an object whose n_ticks is the run's 1000"),
    # The modules would stop at 1000 and the world lock them all as unresponsive.
    ({"n_ticks": 1500}, "serve must be an object whose n_ticks is the run's 1500"),
    ({"world": {**a_world_json()["world"], "terrain": {"amplitude_m": 0.075, "periods": 4}},
      "morphosis": [{"kind": "attach", "module": f"x{i}", "tick": 50, "parent": f"{'front' if i == 1 else f'x{i - 1}'}.b.end"}
                    for i in range(1, 11)]},
     "a height field of 4 terrain periods is too small for type1, which reaches 2.64 m from its root: it needs 6"),
])
def test_a_world_json_whose_schedule_cannot_run_stops_at_once(changes, message, tmp_path, capsys):
    """A world.json written by hand (for --external-world, say) is checked as the launcher checks
    its options: before the session, not by a KeyError in the middle of the run."""
    from world_sim.__main__ import main as world_main

    path = tmp_path / "world.json"
    path.write_text(json.dumps(a_world_json(**changes)))
    assert world_main(["--run-config", str(path)]) == 2
    assert capsys.readouterr().err.strip() == f"error: {path}: {message}"


def test_a_world_json_makes_its_morphosis_in_tick_order_whatever_the_order_of_its_entries():
    """The world makes the changes by tick, so it must build the robot after each in that order:
    listed later, an earlier attach was built onto a robot that had lost its left leg already,
    and the world stopped with a ValueError's traceback at the attach's tick."""
    from world_sim.__main__ import Schedule
    from world_sim.morphology import load_morphology

    spec = a_world_json(failures=[], morphosis=[
        {"kind": "detach", "module": "left", "tick": 500},
        {"kind": "attach", "module": "extra", "tick": 250, "parent": "spine.a.left"},
        {"kind": "attach", "module": "tail", "tick": 250, "parent": "extra.b.end"},
    ])
    schedule = Schedule.of(spec, load_morphology("type1"))
    assert [(tick, [(change.kind, change.module) for change, _ in made]) for tick, made in schedule.changes.items()] \
        == [(250, [("attach", "extra"), ("attach", "tail")]), (500, [("detach", "left")])]
    after = {tick: [sorted(shape.module_ids) for _, shape in made] for tick, made in schedule.changes.items()}
    assert after[250][-1] == sorted(["spine", "front", "hind", "left", "right", "extra", "tail"])
    assert after[500] == [sorted(["spine", "front", "hind", "right", "extra", "tail"])]


A_CHECKPOINT = {"module": "front", "seed": 0, "window": 0, "last_tick": 0, "kind": "plus", "theta_run": [0.5] * 9,
                "learner": {}, "cpg": {"x": [0.0] * 3, "y": [0.0] * 4}}
"""A module checkpoint's fields, with a cpg.x one number short."""


@pytest.mark.parametrize("sig", ["SIGINT", "SIGTERM"])
def test_a_world_stopped_while_it_builds_and_settles_its_robot_stops_cleanly(sig, tmp_path):
    """The build and settle (up to 600 s of physics) came before the process's signal handlers:
    a stop then ended in a KeyboardInterrupt's traceback, or killed it outright."""
    import signal

    from bus.session import free_tcp_port, loopback_endpoint
    from tests.integration.conftest import dies_with_pytest, wait_until_it_catches_sigterm

    path = tmp_path / "world.json"
    path.write_text(json.dumps(a_world_json(world={**a_world_json()["world"], "settle_s": 600.0})))
    world = subprocess.Popen([sys.executable, "-m", "world_sim", "--run-config", str(path), "--no-scouting",
                              "--listen", loopback_endpoint(free_tcp_port())],
                             stderr=subprocess.PIPE, text=True, preexec_fn=dies_with_pytest)
    try:
        wait_until_it_catches_sigterm(world.pid)
        world.send_signal(getattr(signal, sig))
        _, err = world.communicate(timeout=60)
    finally:  # not left to simulate its 600 s
        world.kill()
        world.wait()
    assert world.returncode == 130 and "Traceback" not in err, err  # stopped by a signal
    assert f"world world_sim: stopping on {sig}" in err, "stopped in the build, not once the session was open"


@pytest.mark.parametrize("checkpoint, options, message", [
    ("{bad", ["--resume"], "front.json cannot be read: Expecting property name"),
    pytest.param("[" * 100_000 + "]" * 100_000, ["--resume"], "front.json cannot be read: nested too deeply",
                 id="nested-too-deeply"),
    ("{}", ["--resume"],
     "front.json is not a module checkpoint (no module, seed, window, last_tick, kind, theta_run, learner, cpg)"),
    (json.dumps(A_CHECKPOINT), ["--resume"], "front.json is not a module checkpoint (cpg.x must be 4 finite numbers)"),
    (json.dumps(A_CHECKPOINT | {"module": "front/x"}), ["--resume"],
     "front.json is not a module checkpoint (module must match"),
    (json.dumps(A_CHECKPOINT | {"seed": -1}), ["--resume"], "front.json is not a module checkpoint (seed must be"),
    (None, ["--resume"], "--resume: no checkpoint at"),
    (None, ["--checkpoint-dir", "FILE"], "is a file, not a directory"),
])
def test_a_module_with_a_checkpoint_it_cannot_use_stops_before_its_session(checkpoint, options, message, tmp_path,
                                                                          capsys):
    from module_agent.__main__ import main as module_main

    (tmp_path / "a-file").write_text("")
    if checkpoint is not None:
        (tmp_path / "front.json").write_text(checkpoint)
    argv = ["--module", "front", "--checkpoint-dir", str(tmp_path), *options]
    with pytest.raises(SystemExit) as stop:
        module_main([str(tmp_path / "a-file") if a == "FILE" else a for a in argv])  # a later --checkpoint-dir wins
    assert stop.value.code == 2 and message in capsys.readouterr().err.strip().splitlines()[-1]


def test_resume_needs_a_checkpoint_dir(capsys):
    from module_agent.__main__ import main as module_main

    with pytest.raises(SystemExit) as stop:
        module_main(["--module", "front", "--resume"])
    assert stop.value.code == 2 and "--resume needs --checkpoint-dir" in capsys.readouterr().err


def test_resume_from_a_checkpoint_dir_that_does_not_exist_makes_no_directory(tmp_path, capsys):
    from module_agent.__main__ import main as module_main

    missing = tmp_path / "typo"
    with pytest.raises(SystemExit) as stop:
        module_main(["--module", "front", "--resume", "--checkpoint-dir", str(missing)])
    assert stop.value.code == 2 and f"--resume: no checkpoint at {missing / 'front.json'}" in capsys.readouterr().err
    assert not missing.exists()
