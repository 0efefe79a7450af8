"""Several hosts on one machine: network namespaces joined by veth pairs. The world, the
broadcaster and a Zenoh router run on host A, the modules on hosts B and C; the lockstep
result equals the in-process one."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys

import pytest

from tests.integration.conftest import REFERENCE_RUN, dies_with_pytest
from tests.shared import assert_same_run

pytestmark = pytest.mark.skipif(os.geteuid() != 0 or shutil.which("ip") is None,
                                reason="needs root and iproute2 to make network namespaces")

# TEST-NET-1 addresses, only inside the namespaces this test makes.
LINKS = {"b": ("192.0.2.1", "192.0.2.2"), "c": ("192.0.2.5", "192.0.2.6")}
MODULES = {"b": ["spine", "front", "hind"], "c": ["left", "right"]}


def ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True)


@pytest.fixture
def hosts():
    tag = str(os.getpid())[-5:]
    names = {h: f"rb{h}{tag}" for h in "abc"}
    try:
        for name in names.values():
            try:
                ip("netns", "add", name)
            except subprocess.CalledProcessError as err:  # root without CAP_SYS_ADMIN (a container)
                pytest.skip(f"cannot make a network namespace: {err.stderr.decode().strip()}")
            ip("-n", name, "link", "set", "lo", "up")
        for host, (a_addr, h_addr) in LINKS.items():
            a_end, h_end = f"v{host}a{tag}", f"v{host}h{tag}"
            ip("link", "add", a_end, "type", "veth", "peer", "name", h_end)
            ip("link", "set", a_end, "netns", names["a"])
            ip("link", "set", h_end, "netns", names[host])
            ip("-n", names["a"], "addr", "add", f"{a_addr}/30", "dev", a_end)
            ip("-n", names[host], "addr", "add", f"{h_addr}/30", "dev", h_end)
            ip("-n", names["a"], "link", "set", a_end, "up")
            ip("-n", names[host], "link", "set", h_end, "up")
        yield names
    finally:
        for name in names.values():
            pids = subprocess.run(["ip", "netns", "pids", name], capture_output=True, text=True).stdout.split()
            for pid in pids:
                subprocess.run(["kill", "-9", pid], capture_output=True)
            subprocess.run(["ip", "netns", "del", name], capture_output=True)


def in_host(name: str, log, *argv: str) -> subprocess.Popen:
    return subprocess.Popen(["ip", "netns", "exec", name, sys.executable, *argv],
                            stdout=log, stderr=subprocess.STDOUT, text=True, preexec_fn=dies_with_pytest)


@pytest.mark.slow
def test_modules_on_two_other_hosts_reproduce_the_in_process_run(hosts, reference_run, tmp_path):
    log = open(tmp_path / "hosts.log", "w")
    procs = [in_host(hosts["a"], log, "-m", "launch", "router", "--listen", "tcp/0.0.0.0:7447")]
    try:
        out = tmp_path / "multihost"
        launcher = in_host(hosts["a"], subprocess.PIPE, "-m", "launch", "run", "--engine", "zenoh", "--router", "tcp/127.0.0.1:7447",
                           "--external-modules", *REFERENCE_RUN, "--out", str(out), "--no-progress")
        procs.append(launcher)
        for host, modules in MODULES.items():
            for module in modules:
                procs.append(in_host(hosts[host], log, "-m", "module_agent", "--robot", "robot", "--module", module,
                                     "--connect", f"tcp/{LINKS[host][0]}:7447", "--mode", "client"))
        output, _ = launcher.communicate(timeout=240)
        assert launcher.returncode == 0, output + (tmp_path / "hosts.log").read_text()
        assert_same_run(out, reference_run)
    finally:
        for proc in procs:
            if proc.poll() is None:
                proc.kill()
            proc.wait()
        log.close()
