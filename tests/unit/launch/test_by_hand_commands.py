"""The commands printed for processes started by hand connect where those processes can reach
the run: a wildcard --secure-listen address is named as reaching it from this host only."""

from __future__ import annotations

import pytest

from launch.distributed import DistributedOptions, started_elsewhere, wildcard_warning

ARGV = ["module_agent", "--module", "spine", "--connect", "tcp/127.0.0.1:7448", "--mode", "client"]


def test_under_secure_listen_the_printed_command_connects_to_that_endpoint():
    assert started_elsewhere(ARGV, "tcp/192.0.2.1:7448")[4] == "tcp/192.0.2.1:7448"
    assert started_elsewhere(ARGV, None) == ARGV


@pytest.mark.parametrize("listen, host", [("tcp/0.0.0.0:7448", "0.0.0.0"), ("tcp/[::]:7448", "[::]"),
                                          ("tcp/0.0.0.0:7448#iface=eth0", "0.0.0.0")])
def test_a_wildcard_endpoint_in_the_printed_commands_is_warned_of(listen, host):
    options = DistributedOptions(secure=True, secure_listen=listen, external_modules=True)
    assert wildcard_warning(options) == (f"the commands below connect to {listen}, which reaches the router from this "
                                         f"host only: on another host, put this host's address in place of {host}")


@pytest.mark.parametrize("options", [
    DistributedOptions(secure=True, secure_listen="tcp/192.0.2.1:7448", external_modules=True),
    DistributedOptions(secure=True, secure_listen="tcp/[2001:db8::1]:7448", external_world=True),
    DistributedOptions(secure=True, secure_listen="tcp/0.0.0.0:7448"),  # nothing is started by hand
    DistributedOptions(external_modules=True),
])
def test_no_warning_where_the_commands_reach_the_run(options):
    assert wildcard_warning(options) is None
