"""`symeterd demo`: the daemon, unchanged, against a simulated silo and fake devices.

The simulator (``Simulation``) produces what the sensors measure; the fake devices put it on
the wire in the real protocols (SCIP 2.0 over loopback TCP, Xsens MT and NMEA over ptys);
the daemon reads them through its real drivers. Two ways to run:

* **live** (default): the clock is the host monotonic clock and every measurement goes on
  the wire at its due time, as the hardware would send it; the dashboard is served.
* **headless**: a :class:`~symeterd.timebase.VirtualClock` that the runner advances from one
  due measurement to the next, as fast as the machine allows. The runner yields to the
  loop after each measurement so the drivers read it at (virtually) the instant it was sent,
  and it waits while the daemon's pipeline has a backlog, so nothing is dropped because the
  simulation outran the CPU. A JSON summary scored against the simulator's truth is returned.
"""

from __future__ import annotations

import asyncio
import heapq
import itertools
import logging
import tempfile
import time
from pathlib import Path
from typing import Callable

from ..config import Config
from ..drivers import mt, xsens
from ..timebase import Clock, MonotonicClock, VirtualClock
from .devices.fake_gnss import FakeGnss
from .devices.fake_hokuyo import FakeHokuyo
from .devices.fake_xsens import FakeXsens
from .measurements import SimGnssEpoch, SimImuSample, SimLidarScan
from .scenario import Simulation

log = logging.getLogger("symeterd.demo")

HEADLESS_DEFAULT_S = 60.0
MAX_BACKLOG = 32  # pipeline items the runner lets pile up before it waits (headless)
YIELDS_PER_MEASUREMENT = 3  # loop turns for the bytes to travel fake -> kernel -> driver -> queue


class FakeDevices:
    """The three fake devices, started on loopback and ptys."""

    def __init__(self, clock: Clock, link_dir: Path, seed: int):
        self.lidar = FakeHokuyo(clock, seed=seed)
        self.imu = FakeXsens(clock, link_dir=str(link_dir))
        self.gnss = FakeGnss(clock, link_dir=str(link_dir), seed=seed)
        self.endpoints: dict = {}

    async def start(self) -> dict:
        host, port = await self.lidar.start()
        imu_path = await self.imu.start()
        gnss_path = await self.gnss.start()
        self.endpoints = {"lidar": (host, port), "imu": imu_path, "gnss": gnss_path}
        return self.endpoints

    async def stop(self) -> None:
        for dev in (self.lidar, self.imu, self.gnss):
            await dev.stop()

    def push(self, m) -> None:
        if isinstance(m, SimLidarScan):
            self.lidar.push_scan(m)
        elif isinstance(m, SimImuSample):
            self.imu.push_sample(m)
        elif isinstance(m, SimGnssEpoch):
            self.gnss.push_epoch(m)

    def pending_bytes(self) -> int:
        return self.lidar.pending_bytes() + self.imu.pending_bytes() + self.gnss.pending_bytes()


class SimRunner:
    """Feeds the simulation's measurements to the fake devices when they are due on the wire.

    A measurement is due when the sensor would send it: a lidar scan when its sweep has
    ended, a GNSS epoch after the receiver's latency (both from the simulation), an IMU
    sample after its frame's transmission time at the configured bit rate (added here: the
    MTi-28A measures, then sends; a pty has no bit rate of its own).
    """

    def __init__(self, sim: Simulation, devices: FakeDevices, clock: Clock,
                 backlog: Callable[[], int] | None = None):
        self.sim = sim
        self.devices = devices
        self.clock = clock
        self.backlog = backlog or (lambda: 0)
        self.pushed = 0
        self.waits = 0
        self._queue: list[tuple[int, int, object]] = []
        self._order = itertools.count()
        self._imu_wire_ns = self._imu_frame_time_ns(sim.cfg)

    @staticmethod
    def _imu_frame_time_ns(cfg) -> int:
        layout = mt.mtdata_layout(*xsens.output_config(cfg.imu))
        return int(mt.wire_time_ns(mt.frame_len(layout.length), cfg.imu.baudrate))

    def _refill(self, until_ns: int) -> None:
        for due, m in self.sim.step_until_timed(until_ns):
            if isinstance(m, SimImuSample):
                due += self._imu_wire_ns
            heapq.heappush(self._queue, (due, next(self._order), m))

    def _next_due(self) -> int:
        # anything the simulation has not handed out yet is due no earlier than this
        horizon = self.sim.next_due_ns()
        if not self._queue or self._queue[0][0] > horizon:
            self._refill(horizon)
        return self._queue[0][0]

    async def run(self, duration_s: float | None) -> None:
        end_ns = None if duration_s is None else self.sim.t0_ns + int(duration_s * 1e9)
        virtual = isinstance(self.clock, VirtualClock)
        while True:
            due = self._next_due()
            if end_ns is not None and due > end_ns:
                break
            if virtual:
                self.clock.advance_to(due)
            else:
                delay_s = (due - self.clock.now_ns()) * 1e-9
                if delay_s > 0:
                    await asyncio.sleep(delay_s)
            while self._queue and self._queue[0][0] <= due:
                self.devices.push(heapq.heappop(self._queue)[2])
                self.pushed += 1
            if virtual:
                for _ in range(YIELDS_PER_MEASUREMENT):
                    await asyncio.sleep(0)
                while self.devices.pending_bytes() > 0 or self.backlog() > MAX_BACKLOG:
                    self.waits += 1
                    await asyncio.sleep(0.0005)
        if virtual and end_ns is not None:
            self.clock.advance_to(end_ns)


async def _wait_streaming(daemon, clock: Clock, timeout_s: float = 20.0) -> None:
    """Headless runs start the simulated time once the drivers have finished their handshakes."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if daemon.lidar.status()["state"] == "streaming" and daemon.imu.status()["state"] == "streaming":
            return
        if isinstance(clock, VirtualClock):
            clock.advance_to(clock.now_ns() + 1_000_000)  # let handshake timeouts run in virtual time
        await asyncio.sleep(0.001)
    raise RuntimeError("the drivers did not reach the streaming state against the fake devices")


async def run_demo(cfg: Config, *, headless: bool, duration_s: float | None = None,
                   data_dir: str | None = None) -> dict:
    from ..daemon import Daemon

    if headless and duration_s is None:
        duration_s = HEADLESS_DEFAULT_S
    clock: Clock = VirtualClock() if headless else MonotonicClock()
    work = Path(tempfile.mkdtemp(prefix="symeter-demo-"))
    data = Path(data_dir) if data_dir else work / "data"
    devices = FakeDevices(clock, work, seed=cfg.sim.seed)
    ep = await devices.start()
    host, port = ep["lidar"]
    dcfg = cfg.replace(
        lidar={"host": host, "port": port},
        imu={"port": ep["imu"]},
        gnss={"port": ep["gnss"], "rtcm_source": "none"},
        ntrip={"enabled": False},
        daemon={"data_dir": str(data)},
    )
    daemon = Daemon(dcfg, clock, serve_ui=not headless, install_signals=not headless)
    wall0 = time.monotonic()
    await daemon.start()
    if not headless:
        print(f"Symeter demo: dashboard http://localhost:{dcfg.web.port}/  "
              f"3D view http://localhost:{daemon.view3d.port if daemon.view3d else dcfg.web.view3d_port}/  "
              f"data {data}", flush=True)
    try:
        if headless:
            await _wait_streaming(daemon, clock)
            await daemon.start_session()
        sim = Simulation(dcfg, seed=dcfg.sim.seed, t0_ns=clock.now_ns())
        runner = SimRunner(sim, devices, clock, backlog=daemon.pipeline_backlog if headless else None)
        if headless:
            await runner.run(duration_s)
            await asyncio.sleep(0.05)  # the last bytes reach the drivers
            await daemon.drain()
            return await _summary(daemon, sim, runner, duration_s, time.monotonic() - wall0)
        run_task = asyncio.create_task(runner.run(duration_s))
        stop_task = asyncio.create_task(daemon._stop.wait())
        await asyncio.wait({run_task, stop_task}, return_when=asyncio.FIRST_COMPLETED)
        for t in (run_task, stop_task):
            t.cancel()
        return {}
    finally:
        await daemon.shutdown()
        await devices.stop()


async def _summary(daemon, sim: Simulation, runner: SimRunner, duration_s: float, wall_s: float) -> dict:
    snap = daemon.map_snapshot()
    session_id = daemon.session_id
    await daemon.stop_session()
    truth_volume = float(sim.truth.volume_m3())
    volume = snap.volume if snap is not None else None
    cells = int((snap.count > 0).sum()) if snap is not None else 0
    vol = float(volume.volume_m3) if volume is not None else 0.0
    return {
        "session_id": session_id,
        "scenario": sim.scenario,
        "seed": sim.seed,
        "sim_seconds": duration_s,
        "wall_seconds": round(wall_s, 3),
        "realtime_factor": round(duration_s / wall_s, 2) if wall_s > 0 else None,
        "scans": daemon.counts["scans"],
        "imu_samples": daemon.counts["imu_samples"],
        "gnss_fixes": daemon.counts["gnss_fixes"],
        "gnss_rate_hz": daemon.cfg.gnss.rate_hz,
        "scans_fused": snap.scans if snap is not None else 0,
        "cells_observed": cells,
        "coverage": round(volume.coverage, 4) if volume is not None else 0.0,
        "volume_m3": round(vol, 3),
        "volume_std_m3": round(float(volume.std_m3), 3) if volume is not None else None,
        "unobserved_area_m2": round(float(volume.unobserved_area_m2), 2) if volume is not None else None,
        "truth_volume_m3": round(truth_volume, 3),
        "volume_error_pct": round(100.0 * (vol - truth_volume) / truth_volume, 2) if truth_volume > 0 else None,
        "queue_drops": daemon.loc_queue.dropped + daemon.map_queue.dropped,
        "events": len(daemon.events),
        "db": str(daemon.db_path),
    }
