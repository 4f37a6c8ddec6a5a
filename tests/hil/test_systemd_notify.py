"""The daemon speaks sd_notify to systemd: READY once up, WATCHDOG pings while healthy,
STOPPING on the way out (systemd/symeterd.service is Type=notify with WatchdogSec)."""

from __future__ import annotations

import os
import socket
import subprocess
import sys

import pytest

from tests.conftest import ROOT

pytestmark = pytest.mark.hil


def test_ready_watchdog_and_stopping_reach_the_notify_socket(tmp_path):
    path = str(tmp_path / "notify.sock")
    received: list[str] = []
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as sock:
        sock.bind(path)
        sock.settimeout(0.2)
        env = dict(os.environ, NOTIFY_SOCKET=path, WATCHDOG_USEC="200000")
        env.pop("WATCHDOG_PID", None)
        proc = subprocess.Popen(
            [sys.executable, "-m", "symeterd", "demo", "--headless", "--duration", "8", "--data-dir", str(tmp_path)],
            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
        )
        # read like systemd does, while the daemon runs
        while True:
            try:
                received.append(sock.recv(4096).decode())
            except TimeoutError:
                if proc.poll() is not None:
                    break
        assert proc.wait(timeout=60) == 0, proc.stderr.read()[-2000:]
    assert received[0].startswith("READY=1")
    assert "WATCHDOG=1" in received
    assert received[-1] == "STOPPING=1"


def test_a_notify_socket_nobody_reads_never_blocks_the_daemon(tmp_path):
    from symeterd.sdnotify import Notifier

    path = str(tmp_path / "full.sock")
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as sock:
        sock.bind(path)
        n = Notifier({"NOTIFY_SOCKET": path})
        results = [n.watchdog() for _ in range(2000)]  # far beyond the socket's queue
    assert results[0] is True and results[-1] is False  # later pings are dropped, not blocking


def test_unit_file_is_type_notify_with_watchdog_and_restart():
    unit = (ROOT / "systemd" / "symeterd.service").read_text()
    lines = {line.split("=", 1)[0]: line.split("=", 1)[1] for line in unit.splitlines() if "=" in line and not line.startswith("#")}
    assert lines["Type"] == "notify"
    assert lines["Restart"] == "on-failure"
    assert int(lines["WatchdogSec"]) > 0
    assert "symeterd run" in lines["ExecStart"]
    assert "check-config" in lines["ExecStartPre"]
    assert lines["RestartPreventExitStatus"] == "2"  # an invalid config is not fixed by restarting
