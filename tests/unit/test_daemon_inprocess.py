"""symeterd.daemon.Daemon in process: a real SQLite file in tmp_path, the real drivers against
the real fake devices (loopback TCP and ptys, as ``symeterd demo`` composes them), on a
VirtualClock the test moves.

Covered here: the driver supervisor (a crashing or returning driver is reported and
restarted after 1 s of clock time, the other drivers are left alone), the closing of a
session an earlier run left open (power cut), the delivery rate through the daemon, and the
public seams tests and benches use instead of privates (event and snapshot listeners).
"""

from __future__ import annotations

import asyncio
import time

import pytest

from symeterd.config import Config
from symeterd.daemon import Daemon
from symeterd.messages import Severity
from symeterd.sim.demo import FakeDevices
from symeterd.store.db import Store
from symeterd.timebase import VirtualClock

pytestmark = pytest.mark.timeout(60)


async def wait_until(pred, what: str, timeout_s: float = 20.0) -> None:
    deadline = time.monotonic() + timeout_s  # real time: a guard against a hang
    while not pred():
        assert time.monotonic() < deadline, what
        await asyncio.sleep(0.005)


class Appliance:
    """FakeDevices + a Daemon wired to them (no UI, no signal handlers)."""

    def __init__(self, tmp_path, **daemon_cfg):
        self.tmp_path = tmp_path
        self.daemon_cfg = {"data_dir": str(tmp_path / "data"), **daemon_cfg}  # [daemon] keys
        self.clock = VirtualClock()
        self.devices = FakeDevices(self.clock, tmp_path, seed=1)
        self.daemon: Daemon | None = None

    async def build(self) -> Daemon:
        ep = await self.devices.start()
        host, port = ep["lidar"]
        cfg = Config().replace(lidar={"host": host, "port": port}, imu={"port": ep["imu"]},
                               gnss={"port": ep["gnss"], "rtcm_source": "none"}, ntrip={"enabled": False},
                               daemon=self.daemon_cfg)
        self.daemon = Daemon(cfg, self.clock, serve_ui=False, install_signals=False)
        return self.daemon

    async def close(self) -> None:
        if self.daemon is not None and self.daemon.store is not None:
            await self.daemon.shutdown()
        await self.devices.stop()

    def events(self, source: str, kind: str | None = None):
        return [e for e in self.daemon.events if e.source == source and (kind is None or e.kind == kind)]


async def test_supervisor_reports_and_restarts_a_crashed_and_an_exited_driver(tmp_path):
    app = Appliance(tmp_path)
    daemon = await app.build()
    real_run = daemon.gnss.run
    starts: list[int] = []

    async def faulty_run():  # a driver bug, then a driver that returns, then the real driver
        starts.append(app.clock.now_ns())
        if len(starts) == 1:
            raise RuntimeError("index out of range in the GGA parser")
        if len(starts) == 2:
            return
        await real_run()

    daemon.gnss.run = faulty_run
    try:
        await daemon.start()
        await wait_until(lambda: app.events("gnss", "crashed"), "no crashed event")
        [crash] = app.events("gnss", "crashed")
        assert crash.severity == Severity.ERROR and "index out of range in the GGA parser" in crash.message
        assert "restarting" in crash.message and len(starts) == 1
        # the restart waits 1 s of clock time: not before ...
        app.clock.advance_to(starts[0] + 999_000_000)
        for _ in range(20):
            await asyncio.sleep(0)
        assert len(starts) == 1
        # ... and then it comes
        app.clock.advance_to(starts[0] + 1_000_000_000)
        await wait_until(lambda: app.events("gnss", "exited"), "no exited event")
        [exited] = app.events("gnss", "exited")
        assert exited.severity == Severity.WARNING and starts[1] == starts[0] + 1_000_000_000
        app.clock.advance_to(starts[1] + 1_000_000_000)
        await wait_until(lambda: len(starts) == 3 and daemon.gnss.state == "streaming", "the real driver did not run")
        # the other drivers' supervisors were never touched by the GNSS driver's trouble (the
        # lidar may report stalls: the clock moved with no scans pushed, which is its job)
        tasks = {t.get_name(): t for t in daemon.tasks}
        assert not tasks["lidar"].done() and not tasks["imu"].done() and not tasks["gnss"].done()
        for name in ("lidar", "imu"):
            assert not app.events(name, "crashed") and not app.events(name, "exited")
        assert [e.kind for e in app.events("gnss") if e.kind in ("crashed", "exited")] == ["crashed", "exited"]
    finally:
        await app.close()


async def test_session_left_open_by_an_earlier_run_is_closed_as_interrupted(tmp_path):
    app = Appliance(tmp_path)
    daemon = await app.build()
    # an earlier run: a silo, one finished session and one still 'running' when power went
    (tmp_path / "data").mkdir(exist_ok=True)  # (the daemon may have made it for its recordings)
    store = Store(daemon.db_path)
    silo = store.ensure_silo(daemon.cfg.silo)
    done = store.start_session(silo, "tractor", "maize", {}, 1)
    store.stop_session(done, 2)
    left_open = store.start_session(silo, "tractor", "maize", {}, 3)
    store.close()
    try:
        await daemon.start()
        [ev] = app.events("session", "interrupted")
        assert ev.severity == Severity.WARNING and f"Session {left_open}" in ev.message
        rows = {r["id"]: r for r in await daemon.store_thread.call(daemon.store.sessions)}
        assert rows[left_open]["state"] == "interrupted" and rows[left_open]["stopped_utc"]
        assert rows[done]["state"] == "stopped"  # a closed session is left as it was
        assert await daemon.store_thread.call(daemon.store.running_sessions) == []
        # a new session gets a new id; the interrupted one stays closed
        started = await daemon.start_session()
        new_id = daemon.session.id
        assert new_id not in (done, left_open), started
        rows = {r["id"]: r for r in await daemon.store_thread.call(daemon.store.sessions)}
        assert rows[new_id]["state"] == "running" and rows[left_open]["state"] == "interrupted"
    finally:
        await app.close()
    # the next start finds nothing left open: the session above was stopped on shutdown or
    # is closed now, and the interrupted one is not reported again
    (tmp_path / "second").mkdir()
    again = Appliance(tmp_path / "second")
    daemon2 = await again.build()
    daemon2.db_path = daemon.db_path
    try:
        await daemon2.start()
        reported = [e.message for e in again.events("session", "interrupted")]
        assert not any(f"Session {left_open} " in m for m in reported)
    finally:
        await again.close()


async def test_delivery_rate_adds_mass_over_the_session_and_is_stored(tmp_path):
    from symeterd.session import SessionError

    app = Appliance(tmp_path)
    daemon = await app.build()
    try:
        await daemon.start()
        with pytest.raises(SessionError, match="Start a session"):
            await daemon.set_inputs(delivery_t_h=36.0)  # no session: nothing to deliver into
        await daemon.start_session()
        sid = daemon.session.id
        t0 = app.clock.now_ns()
        await daemon.add_load(12_500.0)
        out = await daemon.set_inputs(delivery_t_h=36.0)  # 36 t/h = 10 kg/s
        assert out["delivery_t_h"] == 36.0
        app.clock.advance_to(t0 + 600_000_000_000)  # 10 min
        status = daemon.status()
        inputs = status["inputs"]
        # the session's time is the daemon's clock (a power cut's lost map work is measured in it)
        assert status["clock"]["now_s"] == pytest.approx((t0 + 600_000_000_000) * 1e-9)
        assert inputs["loads_t"] == pytest.approx(12.5) and inputs["rate_t"] == pytest.approx(6.0)
        assert inputs["delivered_t"] == pytest.approx(18.5) and inputs["delivery_t_h"] == 36.0
        await daemon.set_inputs(delivery_t_h=0.0)  # stopped: the 6 t stay
        app.clock.advance_to(t0 + 1_200_000_000_000)
        assert daemon.status()["inputs"]["delivered_t"] == pytest.approx(18.5)
        await daemon.set_inputs(delivery_t_h=72.0)
        app.clock.advance_to(t0 + 1_500_000_000_000)  # 5 min at 20 kg/s
        await daemon.stop_session()  # the rate ends with the session
        app.clock.advance_to(t0 + 2_000_000_000_000)
        assert daemon.status()["inputs"]["delivered_t"] == pytest.approx(24.5)
        rows = [r for r in daemon.store.db["session_inputs"].rows_where("session_id = ?", [sid], order_by="id")]
        assert [r["delivery_t_h"] for r in rows] == [0.0, 36.0, 0.0, 72.0]
        ev = [e.message for e in app.events("operator", "inputs")]
        assert any("delivery 36 t/h" in m for m in ev)
    finally:
        await app.close()


async def test_event_and_snapshot_listeners_see_what_the_daemon_records_and_publishes(tmp_path):
    app = Appliance(tmp_path)
    daemon = await app.build()  # not started: no drivers, no workers
    heard, published = [], []
    daemon.add_event_listener(heard.append)
    daemon.add_snapshot_listener(published.append)
    try:
        daemon.event("test", "hello", Severity.INFO, "Hello.", n=1)
        assert [e.kind for e in heard] == ["hello"] and heard[0].data == {"n": 1}
        assert daemon.events[-1] is heard[0] and daemon.event_log.unstored == (heard[0],)
        await asyncio.to_thread(daemon.publish)
        assert published == [daemon.map_snapshot()] and published[0] is not None
        assert daemon.workers == [] and daemon.tasks == [] and not daemon.session.running
        assert daemon.start_session == daemon.session.start  # the dashboard's actions are the session's
    finally:
        daemon.store_thread.close()
        await app.devices.stop()
