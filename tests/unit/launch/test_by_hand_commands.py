"""The commands printed for processes started by hand connect where those processes can reach
the run; those that reach it from this host only (the loopback port, a wildcard --secure-listen
address) are named so."""

from __future__ import annotations

import pytest

from launch.distributed import DistributedOptions, started_elsewhere, by_hand_warning

ARGV = ["module_agent", "--module", "spine", "--connect", "tcp/127.0.0.1:7448", "--mode", "client"]


def test_under_secure_listen_the_printed_command_connects_to_that_endpoint():
    assert started_elsewhere(ARGV, "tcp/192.0.2.1:7448")[4] == "tcp/192.0.2.1:7448"
    assert started_elsewhere(ARGV, None) == ARGV


@pytest.mark.parametrize("listen, host", [("tcp/0.0.0.0:7448", "0.0.0.0"), ("tcp/[::]:7448", "[::]"),
                                          ("tcp/0.0.0.0:7448#iface=eth0", "0.0.0.0")])
def test_a_wildcard_endpoint_in_the_printed_commands_is_warned_of(listen, host):
    options = DistributedOptions(secure=True, secure_listen=listen, external_modules=True)
    assert by_hand_warning(options) == (f"the commands below connect to {listen}, which reaches the router from this "
                                         f"host only: on another host, put this host's address in place of {host}")


@pytest.mark.parametrize("options", [
    DistributedOptions(secure=True, secure_listen="tcp/192.0.2.1:7448", external_modules=True),
    DistributedOptions(secure=True, secure_listen="tcp/[2001:db8::1]:7448", external_world=True),
    DistributedOptions(secure=True, secure_listen="tcp/0.0.0.0:7448"),  # nothing is started by hand
    DistributedOptions(router="tcp/192.0.2.1:7447", external_modules=True),
    DistributedOptions(external_world=True),  # the world's command listens on this host's port
])
def test_no_warning_where_the_commands_reach_the_run(options):
    assert by_hand_warning(options) is None


def test_module_commands_on_the_loopback_port_are_warned_of():
    assert by_hand_warning(DistributedOptions(external_modules=True)) == (
        "the module commands below connect to this host's loopback port: for modules on other hosts, run with "
        "--router, or --secure --secure-listen")


@pytest.mark.parametrize("router, host", [("tcp/127.0.0.1:7447", "127.0.0.1"), ("tcp/[::1]:7447", "[::1]"),
                                          ("tcp/localhost:7447", "localhost"), ("tcp/127.0.1.1:7447", "127.0.1.1"),
                                          ("tcp/0.0.0.0:7447", "0.0.0.0")])
def test_commands_that_connect_to_a_router_at_a_loopback_or_wildcard_address_are_warned_of(router, host):
    """README's several-hosts example runs the launcher with the router at 127.0.0.1: the
    commands it printed for the other hosts connected there, without a word."""
    for options in (DistributedOptions(router=router, external_modules=True),
                    DistributedOptions(router=router, external_world=True)):
        assert by_hand_warning(options) == (
            f"the commands below connect to the router at {router}, an address that reaches it from this host only: "
            f"on another host, put this host's address in place of {host}")
    assert by_hand_warning(DistributedOptions(router=router)) is None  # nothing is started by hand


def test_a_world_refused_for_its_settings_is_told_which_differ():
    """'the world serves other settings than this run's' named none: a world.json of an earlier
    run (its run id) and a wrong duration read the same."""
    from launch.distributed import differing_keys

    own = {"controller": {"seed": 0, "cpg": {"gamma": 1.0}}, "n_ticks": 500, "run": "a"}
    assert differing_keys(own, own) == []
    assert differing_keys({**own, "run": "b", "n_ticks": 10}, own) == ["n_ticks", "run"]
    assert differing_keys({**own, "controller": {"seed": 0, "cpg": {"gamma": 2.0}}, "extra": 1}, own) == [
        "controller.cpg.gamma", "extra"]
    assert differing_keys([], own) == ["settings"]
    assert differing_keys({**own, "extra": None}, own) == ["extra"], "a key with null is not a key left out"
