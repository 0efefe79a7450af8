"""Zenoh session configuration shared by every process: CLI flags, config, loopback helpers."""

from __future__ import annotations

import argparse
import itertools
import json
import logging
import random
import re
import socket
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import zenoh

logger = logging.getLogger(__name__)

MODES = ("peer", "client")
CONNECT_FAILURE = "Unable to connect"
"""How the message of Zenoh's error for endpoints that do not answer (yet) begins."""


def zenoh_error_text(err: Exception) -> str:
    """Zenoh's error message without the places in Zenoh's Rust source it names, at its end
    (``Unable to connect to any of [Single(tcp/127.0.0.1:7657)]!  at /root/.cargo/…/orchestrator.rs:447.``)
    or inside a cause it quotes (``[127.0.0.1:7447: Address already in use (os error 98) at …/tcp.rs:61.]``)."""
    return re.sub(r"\s+at \S+\.rs:\d+\.?", "", str(err).strip())


def existing_file(text: str) -> Path:
    """argparse type of a file that must exist."""
    if not Path(text).is_file():
        raise argparse.ArgumentTypeError(f"no such file: {text!r}")
    return Path(text)


INET_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws")
"""Zenoh link protocols whose address is HOST:PORT."""


_ENDPOINT = re.compile(r"([a-z][a-z0-9-]*)/(\S+)")
_HOST_PORT = re.compile(r"(\[[0-9A-Fa-f:.]+\]|[^\s:\[\]/?#]+):(\d{1,5})(?:[?#]\S*)?")


def host_and_port(text: str) -> tuple[str, str, int] | None:
    """(protocol, host, port) of a Zenoh endpoint whose protocol's address is HOST:PORT (an
    IPv6 host without its brackets), or None for any other text."""
    whole = _ENDPOINT.fullmatch(text)
    address = _HOST_PORT.fullmatch(whole.group(2)) if whole and whole.group(1) in INET_PROTOCOLS else None
    if address is None:
        return None
    return whole.group(1), address.group(1).removeprefix("[").removesuffix("]"), int(address.group(2))


def endpoint(text: str) -> str:
    """argparse type of a Zenoh endpoint, PROTOCOL/ADDRESS (e.g. tcp/192.0.2.1:7447); the
    address of tcp, udp, tls, quic and ws is HOST:PORT, optionally followed by ?… or #…."""
    whole = _ENDPOINT.fullmatch(text)
    valid = whole is not None
    if valid and whole.group(1) in INET_PROTOCOLS:
        address = host_and_port(text)
        valid = address is not None and address[2] <= 65535
    if not valid:
        raise argparse.ArgumentTypeError(f"must be a Zenoh endpoint PROTOCOL/ADDRESS such as tcp/192.0.2.1:7447, "
                                         f"got {text!r}")
    return text


def add_zenoh_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the Zenoh flags (--connect, --listen, --zenoh-config, --mode, --[no-]scouting)."""
    group = parser.add_argument_group(
        "zenoh",
        "--mode and --[no-]scouting always override --zenoh-config; "
        "--connect and --listen replace its endpoints when given.",
    )
    group.add_argument(
        "--connect",
        metavar="ENDPOINT",
        action="append",
        default=[],
        type=endpoint,
        help="endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)",
    )
    group.add_argument(
        "--listen",
        metavar="ENDPOINT",
        action="append",
        default=[],
        type=endpoint,
        help="endpoint to listen on, e.g. tcp/127.0.0.1:7447 (repeatable)",
    )
    group.add_argument(
        "--zenoh-config",
        metavar="FILE",
        type=existing_file,
        default=None,
        help="Zenoh JSON5 configuration file to start from",
    )
    group.add_argument(
        "--mode", choices=MODES, default="peer", help="Zenoh session mode (default: peer)"
    )
    group.add_argument(
        "--scouting",
        action=argparse.BooleanOptionalAction,
        default=False,
        help="discover peers by UDP multicast on the local network. Off by default so a "
        "process talks only to the endpoints given and separate runs cannot discover each other",
    )


def zenoh_config(
    connect: Sequence[str] = (),
    listen: Sequence[str] = (),
    config_file: Path | str | None = None,
    mode: str = "peer",
    multicast_scouting: bool = False,
) -> zenoh.Config:
    """Config from ``config_file`` (or Zenoh's defaults) with the given overrides applied.

    Empty ``connect``/``listen`` keep the file's (or default) endpoints. Gossip scouting keeps
    its default, so peers connected to a common peer still find each other.
    """
    if mode not in (*MODES, "router"):
        raise ValueError(f"mode must be one of {MODES} or 'router', got {mode!r}")
    try:
        config = zenoh.Config.from_file(str(config_file)) if config_file else zenoh.Config()
    except zenoh.ZError as bad:
        raise ValueError(f"cannot load Zenoh config file {str(config_file)!r}: {zenoh_error_text(bad)}") from None
    overrides = {"mode": mode, "scouting/multicast/enabled": bool(multicast_scouting)}
    if connect:
        overrides["connect/endpoints"] = list(connect)
    if listen:
        overrides["listen/endpoints"] = list(listen)
    for key, value in overrides.items():
        config.insert_json5(key, json.dumps(value))
    return config


def open_retrying(make_config: Callable[[], zenoh.Config], retry_s: float = 30.0,
                  check_stop: Callable[[], None] = lambda: None) -> zenoh.Session:
    """Open a session; an endpoint to connect to that is not up yet (a router or world
    started a moment later) is retried for retry_s. ``check_stop`` is called before each
    attempt and may raise to give up (a signal's exception raised inside zenoh.open is lost)."""
    deadline = time.monotonic() + retry_s
    for attempt in itertools.count():
        check_stop()
        config = make_config()  # a malformed configuration fails here, and is not retried
        try:
            session = zenoh.open(config)
        except zenoh.ZError as err:
            # Only an endpoint that does not answer yet is worth retrying; Zenoh says which
            # errors those are only in its message. Any other (an unknown protocol, an address
            # to listen on that is taken or not of this host) stays what it is.
            if time.monotonic() > deadline or not str(err).startswith(CONNECT_FAILURE):
                raise
            # The first at WARNING: the wait is otherwise silent for retry_s (a frozen progress bar).
            logger.log(logging.INFO if attempt else logging.WARNING,
                       "cannot open the Zenoh session yet (%s); retrying for up to %g s", zenoh_error_text(err),
                       retry_s)
            time.sleep(0.5)
            continue
        try:
            check_stop()  # a stop that zenoh.open swallowed
        except BaseException:
            session.close()
            raise
        return session


def open_session(args: argparse.Namespace, retry_s: float = 30.0,
                 check_stop: Callable[[], None] = lambda: None) -> zenoh.Session:
    """Open a session from flags added by ``add_zenoh_arguments`` (see ``open_retrying``)."""
    session = open_retrying(
        lambda: zenoh_config(args.connect, args.listen, args.zenoh_config, args.mode, args.scouting), retry_s,
        check_stop)
    logger.info(
        "zenoh session %s open: mode=%s connect=%s listen=%s scouting=%s",
        session.zid(),
        args.mode,
        args.connect,
        args.listen,
        args.scouting,
    )
    return session


EPHEMERAL_PORTS_FILE = Path("/proc/sys/net/ipv4/ip_local_port_range")
"""Where Linux says which local ports it gives outgoing connections."""
LOWEST_CHOSEN_PORT = 10000
"""free_tcp_port chooses no lower: below are the ports services are known to listen on."""
PORT_TRIES = 20


def ephemeral_ports() -> range | None:
    """The local ports the kernel gives outgoing connections, or None where it does not say."""
    try:
        low, high = (int(word) for word in EPHEMERAL_PORTS_FILE.read_text().split())
    except (OSError, ValueError):
        return None
    return range(low, high + 1)


def free_tcp_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago, chosen at random below the
    kernel's ephemeral range where there is room: a port of that range (what binding port 0
    gives) may be taken by some outgoing connection's own end before the process it is meant
    for listens on it, all the likelier with two test workers opening connections."""
    ephemeral = ephemeral_ports()
    if ephemeral is not None and ephemeral.start - LOWEST_CHOSEN_PORT >= 1000:
        chooser = random.SystemRandom()  # not the random module's: a seeded run must not move it
        for _ in range(PORT_TRIES):
            port = chooser.randrange(LOWEST_CHOSEN_PORT, ephemeral.start)
            if not tcp_port_in_use(port):
                return port
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def tcp_port_in_use(port: int) -> bool:
    """Whether something listens on ``port`` on 127.0.0.1 (it cannot be bound)."""
    return tcp_listen_problem(loopback_endpoint(port)) is not None


def tcp_listen_problem(endpoint: str) -> str | None:
    """Why a listener cannot bind the Zenoh endpoint ``tcp/HOST:PORT`` on this host (an
    address not of this host, a port in use), or None; other protocols are not checked.
    Connections of an earlier run still in TIME-WAIT do not count: a listener, Zenoh's too,
    binds over them."""
    address = host_and_port(endpoint)
    if address is None or address[0] != "tcp":
        return None
    _, host, port = address
    with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind((host, port))
        except (OSError, OverflowError) as err:
            return getattr(err, "strerror", None) or str(err)
    return None


def loopback_endpoint(port: int) -> str:
    """Zenoh TCP endpoint on 127.0.0.1 at ``port``."""
    return f"tcp/127.0.0.1:{port}"


class Sender:
    """Puts on one key for the control loop: never dropped under congestion, since lockstep
    waits for every message. Built on a declared key expression rather than a declared
    publisher: it is as fast, and a router's access control lets its puts through (with
    zenoh 1.10 it drops those of declared publishers)."""

    def __init__(self, session: zenoh.Session, key: str):
        self._session = session
        self._key = session.declare_keyexpr(key)

    def put(self, payload: bytes) -> None:
        self._session.put(self._key, payload, congestion_control=zenoh.CongestionControl.BLOCK)

    def close(self) -> None:
        """Undeclare the key (a link to a module unplugged: the session lives on without it)."""
        self._session.undeclare(self._key)


