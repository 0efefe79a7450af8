"""--cpg sets Table 1's fixed oscillator values, and they reach every module's oscillators."""

import math

import pytest

from launch.cli import build_parser, config_from_args
from module_agent.cpg import CpgConfig
from module_agent.settings import ControllerSettings, build_controller


def test_the_cpg_option_reaches_the_modules_oscillators():
    config, _ = config_from_args(build_parser().parse_args(
        ["run", "--cpg", "frequency_hz=1.25", "--cpg", "substeps=2", "--cpg", "w_motor_clock=0"]))
    assert config.cpg == CpgConfig(frequency_hz=1.25, substeps=2, w_motor_clock=0.0)
    settings = ControllerSettings.from_dict(config.controller_settings().to_dict())  # as a module process gets them
    controller = build_controller("spine", [], settings)
    assert controller.cpg.omega == 2 * math.pi * 1.25 and controller.cpg.config.substeps == 2


@pytest.mark.parametrize("argv, message", [
    (["--cpg", "substeps=0"], "--cpg substeps must be an integer in [1, 1000], got 0"),
    (["--physics", "restitution=2"], "--physics restitution must be in [0, 1), got 2.0"),
    (["--physics", "contact_timeconst_s=-1"], "--physics contact_timeconst_s must be > 0, got -1.0"),
    # The word elsewhere in a message is no field ('./--cpg gamma.json: no such morphology file').
    (["--cpg", "gamma=2", "--robot", "./gamma.json"],
     "./gamma.json: no such morphology file (shipped: type1, type2, type2star; generated: chain:N, legged:S)"),
])
def test_a_bad_value_of_a_one_word_field_is_named_by_its_option(argv, message):
    """Fields with an underscore were named by their option, one-word ones (substeps,
    restitution) by the field alone."""
    with pytest.raises(ValueError) as raised:
        config_from_args(build_parser().parse_args(["run", *argv]))
    assert str(raised.value) == message
