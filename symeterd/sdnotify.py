"""systemd notification protocol (sd_notify(3)) without a library.

With ``Type=notify`` systemd passes ``NOTIFY_SOCKET``; the daemon sends ``READY=1`` once
its devices and servers are up and ``WATCHDOG=1`` at least every ``WATCHDOG_USEC / 2``.
Outside systemd every call is a no-op.
"""

from __future__ import annotations

import os
import socket


class Notifier:
    def __init__(self, env: dict[str, str] | None = None):
        env = os.environ if env is None else env
        self._addr = env.get("NOTIFY_SOCKET") or None
        if self._addr and self._addr.startswith("@"):
            self._addr = "\0" + self._addr[1:]  # abstract namespace socket
        usec = env.get("WATCHDOG_USEC")
        pid = env.get("WATCHDOG_PID")
        ok_pid = pid is None or pid == str(os.getpid())
        self.watchdog_interval_s: float | None = (int(usec) / 1e6 / 2) if (usec and ok_pid) else None
        self.sent: list[str] = []
        self._stopping = False

    @property
    def enabled(self) -> bool:
        return self._addr is not None

    def notify(self, state: str) -> bool:
        if not self._addr:
            return False
        try:
            with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as sock:
                sock.setblocking(False)  # a full notify queue must never stall the daemon
                sock.sendto(state.encode(), self._addr)
        except OSError:  # includes BlockingIOError: systemd is not reading; try again next time
            return False
        self.sent.append(state)
        return True

    def ready(self, status: str = "") -> bool:
        return self.notify("READY=1" + (f"\nSTATUS={status}" if status else ""))

    def watchdog(self) -> bool:
        if self._stopping:  # no keep-alives once we said we are going
            return False
        return self.notify("WATCHDOG=1")

    def stopping(self) -> bool:
        self._stopping = True
        return self.notify("STOPPING=1")

    def status(self, text: str) -> bool:
        return self.notify(f"STATUS={text}")
