"""Real GnssDriver / RtcmRelay / NtripClient against FakeGnss (pty) and FakeNtripCaster (loopback).

All on a VirtualClock in lock-step (tests/hil/lockstep.py): the sub-second stall, back-off and
degradation times are clock time whatever the machine's load, and every wait is bounded in
clock time."""

from __future__ import annotations

import asyncio
import os

import pytest

from symeterd.config import GnssConfig, NtripConfig
from symeterd.drivers.gnss import GnssDriver
from symeterd.drivers.ntrip import NtripClient
from symeterd.drivers.rtcm import RtcmRelay, SerialRtcmSource, scan_frames
from symeterd.messages import Event, FixType, GnssFix, RtcmChunk
from symeterd.sim.devices.fake_gnss import FakeGnss
from symeterd.sim.devices.fake_ntrip import FakeNtripCaster
from symeterd.sim.measurements import SimGnssEpoch
from symeterd.timebase import VirtualClock
from tests.conftest import SHARED_DATA
from tests.hil.lockstep import TICK_S, LockStep, gnss_lockstep, pty_unread, until

pytestmark = pytest.mark.hil

CAPTURE = SHARED_DATA / "gnss" / "gpsd" / "ublox-zed-f9t-rtcm3.log"


class Rig:
    """FakeGnss fed at 10 Hz of clock time + a GnssDriver reading it; collects everything emitted."""

    def __init__(self, rate_hz: float = 10.0, **fake_kw):
        self.clock = VirtualClock()
        self.fake = FakeGnss(self.clock, **fake_kw)
        self.rate_hz = rate_hz
        self.msgs: list = []
        self.emitted_ns: list[int] = []  # the clock's time at each message's emit
        self.quality = 4
        self.tasks: list[asyncio.Task] = []

    async def __aenter__(self):
        path = await self.fake.start()
        self.t_start_ns = self.clock.now_ns()
        self.cfg = GnssConfig(port=path, rate_hz=self.rate_hz, stall_timeout_s=max(0.5, 2.5 / self.rate_hz),
                              reconnect_max_s=0.3)
        self.driver = GnssDriver(self.cfg, self.clock, self._emit)
        self.lockstep = gnss_lockstep(self.clock, self.fake, self.driver)
        self.tasks += [asyncio.create_task(self._pump()), asyncio.create_task(self.driver.run()),
                       self.lockstep.start().task]
        return self

    def follow_caster(self, client: NtripClient, caster: FakeNtripCaster) -> None:
        """From now on the clock also waits for the caster, and stands still while the client connects."""
        self.lockstep.task.cancel()
        self.lockstep = gnss_lockstep(self.clock, self.fake, self.driver, client, caster)
        self.tasks.append(self.lockstep.start().task)

    async def __aexit__(self, *exc):
        for t in self.tasks:
            t.cancel()
        await asyncio.gather(*self.tasks, return_exceptions=True)
        await self.fake.stop()

    def _emit(self, msg) -> None:
        self.msgs.append(msg)
        self.emitted_ns.append(self.clock.now_ns())

    async def _pump(self):
        i = 0
        utc0 = 1_700_000_000_000_000_000
        while True:
            utc = utc0 + i * round(1e9 / self.rate_hz)
            self.fake.push_epoch(SimGnssEpoch(
                t_ns=self.clock.now_ns(), utc_ns=utc, lat_deg=52.0 + i * 1e-7, lon_deg=10.0, alt_msl_m=100.0,
                geoid_sep_m=45.0, gga_quality=self.quality, num_sats=18, hdop=0.7, age_s=1.0, station_id=5,
                std_lat_m=0.01, std_lon_m=0.012, std_alt_m=0.02, speed_mps=1.5, course_deg=90.0))
            i += 1
            await self.clock.sleep(1.0 / self.rate_hz)

    def fixes(self) -> list[GnssFix]:
        return [m for m in self.msgs if isinstance(m, GnssFix)]

    def events(self, kind=None) -> list[Event]:
        return [m for m in self.msgs if isinstance(m, Event) and (kind is None or m.kind == kind)]

    async def wait_until(self, pred, timeout=4.0):
        await wait_until(self.clock, pred, timeout)


async def wait_until(clock, pred, timeout=4.0):
    """Wait until ``pred()``, failing after ``timeout`` s of clock time."""
    await until(pred, clock, timeout, "condition")


async def test_fixes_and_fix_change_events():
    async with Rig() as rig:
        await rig.wait_until(lambda: len(rig.fixes()) >= 5)
        f = rig.fixes()[-1]
        assert f.fix == FixType.RTK_FIXED and f.std_north_m == pytest.approx(0.01) and f.num_sats == 18
        assert f.speed_mps == pytest.approx(1.5, abs=1e-3) and f.utc_ns > 0
        # host time of the fix (UTC mapped, latency removed): after the rig started, before now, in order
        times = [x.t_ns for x in rig.fixes()]
        assert rig.t_start_ns < times[-5] and times[-1] <= rig.clock.now_ns()
        assert all(a < b for a, b in zip(times, times[1:]))
        rig.quality = 5
        await rig.wait_until(lambda: any(e.data.get("to") == "RTK float" for e in rig.events("fix_change")))
        ev = [e for e in rig.events("fix_change") if e.data.get("to") == "RTK float"][0]
        assert ev.data["from"] == "RTK fixed" and ev.severity.value == "warning"
        st = rig.driver.status()
        assert st["state"] == "streaming" and st["fix"] == "RTK float" and st["ok"] and st["rate_hz"] > 0
        assert st["counters"]["bad_checksum"] == 0


@pytest.mark.parametrize("rate_hz", [1.0, 10.0])
async def test_a_fix_reaches_the_filter_young_enough_at_any_receiver_rate(rate_hz):
    """Many RTK receivers leave the factory at 1 Hz. An epoch is closed after a short quiet, not
    half a period: a 1 Hz receiver's fixes held 0.5 s reached the filter older than the
    localization's ``gnss_max_age_s`` and were all dropped (the map then starved)."""
    from symeterd.config import LocalizationConfig
    async with Rig(rate_hz=rate_hz) as rig:
        await rig.wait_until(lambda: len(rig.fixes()) >= 4, timeout=6.0 / rate_hz)
        ages = [(at - m.t_ns) * 1e-9 for m, at in zip(rig.msgs, rig.emitted_ns) if isinstance(m, GnssFix)]
        assert max(ages) < LocalizationConfig().gnss_max_age_s, ages
        assert rig.driver.hold_s <= 0.1


async def test_rate_is_the_fix_rate_in_clock_time():
    """The reported rate is fixes per second of the driver's clock: a VirtualClock that moves
    100 ms per epoch gives exactly 10 Hz, whatever the machine's load; it drops to 0 once
    fixes stop for longer than its window."""
    clock = VirtualClock()
    fake = FakeGnss(clock)
    msgs: list = []
    driver = GnssDriver(GnssConfig(port=await fake.start(), rate_hz=10.0, stall_timeout_s=30.0), clock, msgs.append)
    task = asyncio.create_task(driver.run())
    try:
        await wait_until(clock, lambda: driver.state == "streaming")
        utc0 = 1_700_000_000_000_000_000  # a whole second: one ZDA with the first epoch only
        for i in range(8):
            if i:
                clock.advance_to(clock.now_ns() + 100_000_000)  # closes epoch i-1 (quiet line)
                await wait_until(clock, lambda: driver.counters["fixes"] == i)
            fake.push_epoch(SimGnssEpoch(
                t_ns=clock.now_ns(), utc_ns=utc0 + i * 100_000_000, lat_deg=52.0, lon_deg=10.0, alt_msl_m=100.0,
                geoid_sep_m=45.0, gga_quality=4, num_sats=18, hdop=0.7, age_s=1.0, station_id=5,
                std_lat_m=0.01, std_lon_m=0.012, std_alt_m=0.02, speed_mps=0.0, course_deg=0.0))
            # RMC, VTG, GGA, GST (+ ZDA in the first): the whole epoch read before time moves on
            await wait_until(clock, lambda: driver.decoder.nmea.sentences == 5 + 4 * i)
            for _ in range(3):  # the hold timer that read armed is waiting on the clock before it moves
                await asyncio.sleep(0)
        clock.advance_to(clock.now_ns() + 100_000_000)
        await wait_until(clock, lambda: driver.counters["fixes"] == 8)
        st = driver.status()
        assert st["rate_hz"] == pytest.approx(10.0, rel=1e-9) and st["ok"]
        assert [f.fix for f in msgs if isinstance(f, GnssFix)] == [FixType.RTK_FIXED] * 8
        clock.advance_to(clock.now_ns() + 3_000_000_000)  # past the rate window, before the stall limit
        assert driver.status()["rate_hz"] == 0.0
    finally:
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
        await fake.stop()


async def test_unplug_and_reconnect():
    async with Rig() as rig:
        await rig.wait_until(lambda: len(rig.fixes()) >= 3)
        rig.fake.inject("unplug", seconds=0.6)
        await rig.wait_until(lambda: rig.events("disconnected"))
        n = len(rig.fixes())
        await rig.wait_until(lambda: rig.events("reconnected") and len(rig.fixes()) > n + 3, timeout=5)
        assert rig.driver.status()["counters"]["disconnects"] == 1


async def test_stall_detected_and_recovered():
    async with Rig() as rig:
        await rig.wait_until(lambda: len(rig.fixes()) >= 3)
        rig.fake.inject("stall", seconds=1.2)
        await rig.wait_until(lambda: rig.events("stall"), timeout=3)
        n = len(rig.fixes())
        await rig.wait_until(lambda: len(rig.fixes()) > n + 3, timeout=4)
        assert rig.driver.status()["counters"]["stalls"] >= 1


async def test_garbage_ubx_bad_checksum_truncate_survived():
    async with Rig() as rig:
        await rig.wait_until(lambda: len(rig.fixes()) >= 3)
        for kind in ("garbage", "ubx", "bad_checksum", "truncate"):
            rig.fake.inject(kind)
            n = len(rig.fixes())
            await rig.wait_until(lambda: len(rig.fixes()) > n + 2)
        c = rig.driver.status()["counters"]
        assert c["bad_checksum"] >= 1 and c["other_bytes"] > 100 and c["disconnects"] == 0
        assert all(f.fix == FixType.RTK_FIXED for f in rig.fixes())
        rig.fake.inject("jump", metres=10.0)
        n = len(rig.fixes())
        await rig.wait_until(lambda: len(rig.fixes()) > n + 3)
        lats = [f.lat_deg for f in rig.fixes()[n - 1:]]
        assert max(b - a for a, b in zip(lats, lats[1:])) > 5e-5  # ~10 m outlier went through


@pytest.mark.parametrize("version", [1, 2])
async def test_ntrip_relay_keeps_rtk_and_degrades_when_caster_stops(version):
    capture = CAPTURE.read_bytes()
    frames = [f.raw for f in scan_frames(capture)]
    async with Rig(degrade_without_rtcm=True, float_after_s=0.6, single_after_s=1.5) as rig:
        caster = FakeNtripCaster(mountpoints={"F9T": capture}, user="farm", password="silage",
                                 rate_bytes_per_s=20000, clock=rig.clock)
        host, port = await caster.start()
        ncfg = NtripConfig(enabled=True, host=host, port=port, mountpoint="F9T", user="farm", password="silage",
                           version=version, gga_interval_s=0.3, reconnect_max_s=0.5)
        client = NtripClient(ncfg, rig.clock, rig.driver.last_gga)
        relay = RtcmRelay(rig.driver, rig.clock, rig.msgs.append, sources=[client], stale_after_s=1.0)
        rig.follow_caster(client, caster)
        rig.tasks.append(asyncio.create_task(relay.run()))
        await rig.wait_until(lambda: len(rig.fake.rtcm_frames) >= 40)
        await rig.wait_until(lambda: rig.fixes()[-1].fix == FixType.RTK_FIXED)
        got = list(rig.fake.rtcm_frames)
        # byte-exact, in order, nothing lost: the caster replays the capture's frames in a loop
        assert got == [frames[i % len(frames)] for i in range(len(got))]
        assert bytes(rig.fake.rtcm_bytes).startswith(b"".join(got))
        chunks = [m for m in rig.msgs if isinstance(m, RtcmChunk)]
        assert chunks and chunks[0].raw == frames[0]
        await rig.wait_until(lambda: caster.gga_received)
        assert caster.gga_received[-1].startswith(b"$GNGGA,")
        assert caster.requests[0]["v2"] == (version == 2)
        [conn] = [e for e in rig.events("connected") if e.source == "ntrip"]
        assert conn.data["chunked"] == (version == 2)  # v2 really went through the de-chunker
        st = relay.status()
        assert st["ok"] and st["base"]["station_id"] == 0
        assert abs(st["base"]["ecef_m"][0] - -2386072.731) < 1e-3
        assert {r["msg_type"] for r in st["types"]} == {1005, 1077, 1087, 1097, 1127, 1230, 4072}
        assert client.status()["state"] == "streaming"
        assert rig.fixes()[-1].station_id == 0  # the fake reports the station it gets RTCM from
        await caster.stop()
        await rig.wait_until(lambda: rig.fixes()[-1].fix == FixType.RTK_FLOAT, timeout=3)
        await rig.wait_until(lambda: rig.fixes()[-1].fix == FixType.SINGLE, timeout=3)
        kinds = [(e.data.get("from"), e.data.get("to")) for e in rig.events("fix_change")]
        assert ("RTK fixed", "RTK float") in kinds and ("RTK float", "single") in kinds
        assert rig.events("corrections_lost") and any(e.source == "ntrip" for e in rig.events("disconnected"))
        assert rig.fixes()[-1].std_north_m > 1.0  # single: inflated GST


def client_lockstep(clock: VirtualClock, client: NtripClient, caster: FakeNtripCaster) -> LockStep:
    """A client alone against the caster: the clock stands still while it connects and asks."""
    return LockStep(clock, TICK_S, pending=caster.pending_bytes, progress=lambda: len(caster.requests),
                    busy=lambda: client.state in ("idle", "connecting")).start()


@pytest.mark.parametrize("version", [1, 2])
async def test_ntrip_wrong_password_is_a_clear_event(version):
    clock = VirtualClock()
    caster = FakeNtripCaster(mountpoints={"F9T": CAPTURE.read_bytes()}, user="farm", password="silage", clock=clock)
    host, port = await caster.start()
    msgs = []
    ncfg = NtripConfig(enabled=True, host=host, port=port, mountpoint="F9T", user="farm", password="wrong",
                       version=version, reconnect_max_s=0.2)
    client = NtripClient(ncfg, clock)
    lockstep = client_lockstep(clock, client, caster)
    task = asyncio.create_task(client.run(lambda b: msgs.append(b), msgs.append))
    try:
        await wait_until(clock, lambda: any(isinstance(m, Event) for m in msgs))
        await wait_until(clock, lambda: client.failures >= 3, timeout=20)  # retries happen ...
        events = [m for m in msgs if isinstance(m, Event)]  # ... but the event is not repeated
        assert len(events) == 1 and events[0].kind == "unauthorized" and events[0].severity.value == "error"
        assert "ntrip.password" in events[0].message and "farm" in events[0].message
        assert not any(isinstance(m, bytes) for m in msgs)
    finally:
        await lockstep.stop()
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
        await caster.stop()


async def test_ntrip_unknown_mountpoint_lists_sourcetable():
    clock = VirtualClock()
    caster = FakeNtripCaster(mountpoints={"F9T": CAPTURE.read_bytes(), "OTHER": CAPTURE.read_bytes()}, clock=clock)
    host, port = await caster.start()
    msgs = []
    client = NtripClient(NtripConfig(enabled=True, host=host, port=port, mountpoint="NOPE", version=2,
                                     reconnect_max_s=0.2), clock)
    lockstep = client_lockstep(clock, client, caster)
    task = asyncio.create_task(client.run(lambda b: None, lambda m: isinstance(m, Event) and msgs.append(m)))
    try:  # (the caster's raw bytes come through emit too, for the recorder)
        await wait_until(clock, lambda: msgs)
        assert msgs[0].kind == "no_mountpoint" and "F9T" in msgs[0].message and "OTHER" in msgs[0].message
    finally:
        await lockstep.stop()
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
        await caster.stop()


async def test_serial_base_radio_source_relays_valid_frames_only():
    import tty

    master, slave = os.openpty()
    tty.setraw(slave)
    data = (SHARED_DATA / "gnss" / "pyrtcm" / "pygpsdata-MIXED-RTCM3BADCRC.log").read_bytes()

    class Sink:
        frames: list[bytes] = []

        def write_rtcm(self, frame: bytes) -> bool:
            self.frames.append(frame)
            return True

    sink, msgs = Sink(), []
    clock = VirtualClock()
    src = SerialRtcmSource(GnssConfig(rtcm_port=os.ttyname(slave), rtcm_baudrate=57600), clock)
    relay = RtcmRelay(sink, clock, msgs.append, sources=[src])
    # the clock waits for the radio's bytes to be read, and for the source to open its port
    lockstep = LockStep(clock, TICK_S, pending=lambda: pty_unread(os.ttyname(slave)),
                        busy=lambda: src.state in ("idle", "opening")).start()
    task = asyncio.create_task(relay.run())
    try:
        await wait_until(clock, lambda: src.state == "streaming")
        os.write(master, data)
        want = [f.raw for f in scan_frames(data)]
        await wait_until(clock, lambda: len(sink.frames) >= len(want))
        assert sink.frames == want and 1005 not in {f[3] << 4 | f[4] >> 4 for f in sink.frames}
        assert relay.status()["counters"]["crc_errors"] >= 1
    finally:
        await lockstep.stop()
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
        os.close(master)
        os.close(slave)
