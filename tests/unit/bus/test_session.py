"""Session flags and config; two real sessions on loopback exchange messages and liveliness."""

import argparse
import json
import logging
import queue
import socket
import time

import pytest
import zenoh

from bus import keys
from bus import session as session_module
from bus.runtime import QueryRefused, Unusable, query
from bus.schema import Neighbours, Refusal, Tick
from bus.session import (
    add_zenoh_arguments,
    free_tcp_port,
    loopback_endpoint,
    open_retrying,
    open_session,
    zenoh_config,
)

TIMEOUT_S = 5.0


def eventually(attempt, what):
    """Retry ``attempt()`` until it returns non-None: declarations take a moment to propagate."""
    deadline = time.monotonic() + TIMEOUT_S
    while time.monotonic() < deadline:
        result = attempt()
        if result is not None:
            return result
        time.sleep(0.02)
    pytest.fail(f"{what} within {TIMEOUT_S} s")


def parse(*argv):
    parser = argparse.ArgumentParser()
    add_zenoh_arguments(parser)
    return parser.parse_args(argv)


def test_flag_defaults_are_peer_without_multicast():
    args = parse()
    assert (args.connect, args.listen, args.zenoh_config, args.mode, args.scouting) == (
        [],
        [],
        None,
        "peer",
        False,
    )


def test_flags_repeat_and_toggle():
    args = parse(
        "--connect",
        "tcp/127.0.0.1:1",
        "--connect",
        "tcp/127.0.0.1:2",
        "--mode",
        "client",
        "--scouting",
    )
    assert args.connect == ["tcp/127.0.0.1:1", "tcp/127.0.0.1:2"]
    assert (args.mode, args.scouting) == ("client", True)
    assert parse("--no-scouting").scouting is False


@pytest.mark.parametrize("flag", ["--connect", "--listen"])
@pytest.mark.parametrize("bad", ["garbage", "127.0.0.1:7447", "tcp/127.0.0.1:99999", "tcp/", "tcp/127.0.0.1",
                                 "tcp/host:abc", "tcp/127.0.0.1:"])
def test_an_endpoint_that_is_not_one_is_a_usage_error(flag, bad, capsys):
    with pytest.raises(SystemExit) as stop:
        parse(flag, bad)
    assert stop.value.code == 2 and "must be a Zenoh endpoint PROTOCOL/ADDRESS" in capsys.readouterr().err


def test_endpoints_zenoh_takes_pass(tmp_path):
    for good in ("tcp/127.0.0.1:7447", "tcp/[::1]:7447", "udp/192.0.2.1:7447", "tcp/host.example:0#iface=eth0",
                 "unixsock-stream//tmp/run:123456"):
        assert parse("--connect", good).connect == [good]
    with pytest.raises(SystemExit):
        parse("--zenoh-config", str(tmp_path / "missing.json5"))


def test_only_endpoints_that_do_not_answer_are_retried():
    """An endpoint not up yet may come up; an unknown protocol never works, so it fails at once."""
    made = []

    def config(connect: str, mode: str):
        def make():
            made.append(connect)
            return zenoh_config(connect=[connect], mode=mode)
        return make

    with pytest.raises(zenoh.ZError, match="not supported for foo protocol"):
        open_retrying(config("foo/bar", "peer"), retry_s=30.0)
    assert made == ["foo/bar"]
    closed = loopback_endpoint(free_tcp_port())
    with pytest.raises(zenoh.ZError, match="Unable to connect"):
        open_retrying(config(closed, "client"), retry_s=1.0)
    assert made.count(closed) > 1


def test_retrying_gives_up_when_told_to_stop():
    """A SIGTERM's exception raised inside zenoh.open is lost, so the retry loop asks check_stop."""
    attempts = []

    def check_stop():
        attempts.append(None)
        if len(attempts) == 3:
            raise InterruptedError("stop")

    closed = loopback_endpoint(free_tcp_port())
    with pytest.raises(InterruptedError):
        open_retrying(lambda: zenoh_config(connect=[closed], mode="client"), retry_s=30.0, check_stop=check_stop)
    assert len(attempts) == 3


def test_a_stop_that_came_while_the_session_opened_closes_it_and_is_raised():
    calls = []

    def check_stop():
        calls.append(None)
        if len(calls) == 2:  # after a successful zenoh.open
            raise InterruptedError("stop")

    with pytest.raises(InterruptedError):
        open_retrying(lambda: zenoh_config(listen=[loopback_endpoint(free_tcp_port())], mode="peer"),
                      check_stop=check_stop)
    assert len(calls) == 2


def get(config, key):
    return json.loads(config.get_json(key))


def test_zenoh_config_applies_overrides():
    config = zenoh_config(["tcp/127.0.0.1:1"], ["tcp/127.0.0.1:2"], None, "client", False)
    assert get(config, "mode") == "client"
    assert get(config, "connect/endpoints") == ["tcp/127.0.0.1:1"]
    assert get(config, "listen/endpoints") == ["tcp/127.0.0.1:2"]
    assert get(config, "scouting/multicast/enabled") is False


def test_flags_override_the_config_file_and_empty_lists_keep_it(tmp_path):
    path = tmp_path / "zenoh.json5"
    path.write_text("{ mode: 'client', connect: { endpoints: ['tcp/127.0.0.1:9'] } }")
    config = zenoh_config([], [], path, "peer", True)
    assert get(config, "mode") == "peer"
    assert get(config, "connect/endpoints") == ["tcp/127.0.0.1:9"]
    assert get(config, "scouting/multicast/enabled") is True


def test_bad_config_file_and_mode_raise_value_error(tmp_path):
    with pytest.raises(ValueError, match=r"missing\.json5"):
        zenoh_config(config_file=tmp_path / "missing.json5")
    with pytest.raises(ValueError, match="'router'"):
        zenoh_config(mode="server")


def test_free_tcp_port_and_loopback_endpoint():
    port = free_tcp_port()
    assert 0 < port < 65536
    assert loopback_endpoint(port) == f"tcp/127.0.0.1:{port}"


def test_a_free_port_is_chosen_below_the_ports_outgoing_connections_get(tmp_path, monkeypatch):
    ranges = tmp_path / "ip_local_port_range"
    ranges.write_text("32768\t60999\n")
    monkeypatch.setattr(session_module, "EPHEMERAL_PORTS_FILE", ranges)
    ports = {free_tcp_port() for _ in range(20)}
    assert all(session_module.LOWEST_CHOSEN_PORT <= port < 32768 for port in ports)
    assert len(ports) > 1  # at random: two runs starting together rarely choose one port
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", ports.pop()))


@pytest.mark.parametrize("ranges", [None, "1024 60999", "not a range"])
def test_without_room_below_the_ephemeral_range_the_kernel_chooses(ranges, tmp_path, monkeypatch):
    path = tmp_path / "ip_local_port_range"
    if ranges is not None:
        path.write_text(ranges)
    monkeypatch.setattr(session_module, "EPHEMERAL_PORTS_FILE", path)
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", free_tcp_port()))


@pytest.fixture
def peers():
    """Two peer sessions on loopback: the first listens on a free port, the second connects."""
    endpoint = loopback_endpoint(free_tcp_port())
    listener = open_session(parse("--listen", endpoint))
    try:
        connector = open_session(parse("--connect", endpoint))
        try:
            yield listener, connector
        finally:
            connector.close()
    finally:
        listener.close()


def test_published_tick_arrives_decoded(peers):
    listener, connector = peers
    received = queue.Queue()
    key = keys.tick_key("r1")
    subscriber = listener.declare_subscriber(
        key, lambda s: received.put((str(s.key_expr), s.payload.to_bytes()))
    )
    tick = Tick(3, 0.15)
    publisher = connector.declare_publisher(key)

    def attempt():
        publisher.put(tick.encode())
        return None if received.empty() else received.get()

    got_key, payload = eventually(attempt, "no tick arrived")
    subscriber.undeclare()
    assert got_key == key
    assert Tick.decode(payload) == tick


def test_liveliness_token_disappearance_is_observed(peers):
    listener, connector = peers
    events = queue.Queue()
    subscriber = listener.liveliness().declare_subscriber(
        keys.liveliness_prefix("r1", "module"), lambda s: events.put((str(s.key_expr), s.kind))
    )
    key = keys.liveliness_key("r1", "module", "leg_fl")
    token = connector.liveliness().declare_token(key)
    assert events.get(timeout=TIMEOUT_S) == (key, zenoh.SampleKind.PUT)
    token.undeclare()
    assert events.get(timeout=TIMEOUT_S) == (key, zenoh.SampleKind.DELETE)
    subscriber.undeclare()


def test_neighbour_query_gets_the_world_reply(peers):
    world, module = peers
    key = keys.neighbours_key("r1", "leg_fl")
    answer = Neighbours("leg_fl", {"a.end": "hip_l"})
    queryable = world.declare_queryable(key, lambda query: query.reply(key, answer.encode()))

    def attempt():
        replies = [reply.ok for reply in module.get(key, timeout=1.0) if reply.ok is not None]
        return replies[0] if replies else None

    sample = eventually(attempt, "no reply to the neighbour query")
    queryable.undeclare()
    assert Neighbours.decode(sample.payload.to_bytes()) == answer


def test_a_refused_query_ends_at_once_and_other_error_replies_are_asked_again(peers):
    world, module = peers
    refused, garbled = keys.neighbours_key("r1", "ghost"), keys.neighbours_key("r1", "shy")
    world.declare_queryable(refused, lambda query: query.reply_err(Refusal("the robot has no module ghost").encode()))
    world.declare_queryable(garbled, lambda query: query.reply_err(b"Timeout"))  # like Zenoh's own error replies
    with pytest.raises(QueryRefused, match="neighbours/ghost: the robot has no module ghost"):
        query(module, refused, Neighbours, timeout_s=30.0)
    with pytest.raises(TimeoutError, match="no answer on .*neighbours/shy within 1.5 s"):
        query(module, garbled, Neighbours, timeout_s=1.5)


def test_a_query_answered_only_with_malformed_replies_ends_unusable_after_one_warning(peers, caplog):
    """A world of another schema version answers every question alike: the process says so,
    once, and ends as for a bad input (exit code 2), not as if nothing had answered."""
    world, module = peers
    key = keys.neighbours_key("r1", "old")
    world.declare_queryable(key, lambda query: query.reply(key, b"\x93\x01\x02\x03"))
    with pytest.raises(Unusable, match="the only answers on .*neighbours/old within 1.5 s were malformed"):
        query(module, key, Neighbours, timeout_s=1.5)
    assert len([r for r in caplog.records if "bad reply" in r.getMessage()]) == 1


def test_a_port_is_in_use_while_something_listens_but_not_for_an_earlier_runs_closed_connections():
    import socket

    from bus.session import free_tcp_port, tcp_port_in_use

    port = free_tcp_port()
    listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    listener.bind(("127.0.0.1", port))
    listener.listen()
    client = socket.create_connection(("127.0.0.1", port))
    served, _ = listener.accept()
    assert tcp_port_in_use(port)
    served.close()  # the listening side closes first: its end of the connection stays in TIME-WAIT
    client.close()
    listener.close()
    assert not tcp_port_in_use(port)


def test_the_worlds_roll_call_passes_over_a_strangers_token_under_the_module_prefix(peers):
    """A token whose ident no process of ours could have must not end the world process."""
    from world_sim.__main__ import alive

    world, module = peers
    tokens = [module.liveliness().declare_token(keys.liveliness_key("r1", "module", "front")),
              module.liveliness().declare_token(f"{keys.liveliness_prefix('r1', 'module').rstrip('*/')}/not.an.id")]
    try:
        assert eventually(lambda: alive(world, "r1", "module") or None, "no module token") == {"front"}
    finally:
        for token in tokens:
            token.undeclare()


@pytest.mark.parametrize("message, text", [
    ("Unable to connect to any of [Single(tcp/127.0.0.1:7657)]!  at /root/.cargo/x/orchestrator.rs:447.",
     "Unable to connect to any of [Single(tcp/127.0.0.1:7657)]!"),
    ("Can not create a new TCP listener bound to tcp/127.0.0.1:7447: [127.0.0.1:7447: Address already in use "
     "(os error 98) at /root/.cargo/x/io/zenoh-link-commons/src/tcp.rs:61.]",
     "Can not create a new TCP listener bound to tcp/127.0.0.1:7447: [127.0.0.1:7447: Address already in use "
     "(os error 98)]"),
])
def test_zenohs_places_in_its_rust_source_are_left_out_of_its_errors(message, text):
    from bus.session import zenoh_error_text

    assert zenoh_error_text(zenoh.ZError(message)) == text


def test_a_wait_for_an_endpoint_is_announced_once_at_warning(caplog):
    """A launcher given a --router that nobody listens on showed a frozen progress bar for
    the whole retry, and only then its error."""
    closed = loopback_endpoint(free_tcp_port())
    with caplog.at_level(logging.INFO, logger="bus.session"), pytest.raises(zenoh.ZError):
        open_retrying(lambda: zenoh_config(connect=[closed], mode="client"), retry_s=1.5)
    levels = [record.levelno for record in caplog.records if "retrying for up to 1.5 s" in record.getMessage()]
    assert levels[0] == logging.WARNING and len(levels) > 1 and set(levels[1:]) == {logging.INFO}
