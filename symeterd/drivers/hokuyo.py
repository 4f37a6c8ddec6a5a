"""Hokuyo UTM-30LX-EW driver: SCIP 2.0 over TCP -> :class:`~symeterd.messages.LidarScan`.

One connection ("session") runs, in order (``../shared/PROTOCOLS.md`` §1):

1. ``QT`` — stop whatever the sensor was doing (a ``0E`` answer means it was left in
   time-adjust mode, §1.5: leave it with ``TM2`` and retry);
2. ``VV``, ``PP``, ``II`` — identity, scan geometry (§1.7; never hard-coded), state;
3. ``TM0``/``TM1``×3/``TM2`` — sensor clock offset from the ``TM1`` with the shortest
   round trip (host midpoint of request/reply minus sensor ms);
4. ``MD`` (or ``ME``) continuous (count 00) with the configured steps, cluster, interval;
5. per ``99`` block one ``LidarScan``; other statuses (``0M`` unstable, ...) are skipped.

Any fault — connection refused or dropped, a command timeout or error status, no scan
for ``stall_timeout_s`` of clock time — ends the session with an :class:`Event`; the
driver then backs off (:mod:`symeterd.drivers._policy`: 0.2 s doubling, capped at
``reconnect_max_s``) and starts over.
All times come from the injected :class:`~symeterd.timebase.Clock` (DESIGN §4).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
from collections import deque
from collections.abc import Awaitable, Callable
from typing import Any, TypeVar

import numpy as np

from symeterd.config import LidarConfig
from symeterd.drivers import scip
from symeterd.drivers import memlink  # (a replay's in-process peer; asyncio's otherwise)
from symeterd.drivers._policy import START_S, Backoff, DriverEvents, DriverStatus, Outages, tap
from symeterd.drivers._report import DataErrorReporter, deadline_sleep_s
from symeterd.messages import LidarScan, Message, Severity
from symeterd.timebase import Clock, OffsetEstimator

log = logging.getLogger(__name__)

T = TypeVar("T")

_RATE_WINDOW_NS = 2_000_000_000  # rate_hz is measured over the last ~2 s of clock time
_TM_SAMPLES = 3  # TM1 round trips; the shortest one gives the offset
_READ_CHUNK = 65536


class _Fault(Exception):
    """Ends a session. ``kind`` becomes the Event kind."""

    def __init__(self, kind: str, message: str, severity: Severity = Severity.WARNING, **data: Any):
        super().__init__(message)
        self.kind, self.message, self.severity, self.data = kind, message, severity, data


class SensorTimeMapper:
    """Sensor 24-bit millisecond stamps -> host ``t_ns`` of step 0 (DESIGN §4, PROTOCOLS §1.6).

    * Seeded from the ``TM1`` handshake: host midpoint of the round trip minus sensor ms.
    * Then a running :class:`OffsetEstimator` over (stamp, arrival) pairs. A scan cannot
      arrive before its sweep is over, so ``fixed_delay_ns`` (the sweep time after step 0)
      is subtracted from the minimum (arrival - stamp).
    * Unwrapping across 2^24 ms: the wrap count is the one that puts the stamp nearest to
      where the host clock says the sensor clock must be.
    * A sensor clock jump (forward: a scan "arrives before it was measured"; backward: a
      constant extra delay over several scans) resets the estimator to follow it at once.
    """

    NEGATIVE_TOLERANCE_NS = 50_000_000  # arrival this much "before the sweep ended" = jump
    POSITIVE_JUMP_NS = 200_000_000  # a steady extra delay this large over ...
    POSITIVE_SCANS = 5  # ... this many scans in a row = the sensor clock jumped back
    POSITIVE_SPREAD_NS = 20_000_000  # (a burst after a host hiccup has decreasing delays)

    def __init__(self, fixed_delay_ns: int, window: int = 200):
        self.fixed_delay_ns = int(fixed_delay_ns)
        self.estimator = OffsetEstimator(window=window, fixed_delay_ns=self.fixed_delay_ns)
        self._late: list[int] = []

    def seed(self, sensor_ms: int, host_mid_ns: int) -> None:
        """Start from a TM1 reading taken at host time ``host_mid_ns``."""
        self.estimator.reset()
        # A synthetic arrival exactly one fixed delay after the stamp: offset = mid - sensor.
        self.estimator.update(int(sensor_ms) * 1_000_000, int(host_mid_ns) + self.fixed_delay_ns)
        self._late = []

    @property
    def seeded(self) -> bool:
        return self.estimator.offset_ns is not None

    def unwrap(self, stamp_ms: int, arrival_ns: int) -> int:
        """Unwrapped sensor ms of a stamp received at ``arrival_ns`` (needs a seed)."""
        predicted_ms = (arrival_ns - self.fixed_delay_ns - self.estimator.offset_ns) / 1e6
        wraps = round((predicted_ms - stamp_ms) / scip.STAMP_WRAP_MS)
        return int(stamp_ms) + wraps * scip.STAMP_WRAP_MS

    def map(self, stamp_ms: int, arrival_ns: int) -> tuple[int | None, float | None]:
        """Host time of step 0 of a scan stamped ``stamp_ms``, and the clock jump in ms (or None).

        The time is ``None`` while the scan is suspect: it arrived far later than the
        mapping predicts, which is either a hiccup on the host (the old mapping is right)
        or the start of a backward clock jump (it is not). Such scans are not worth a
        wrong timestamp in the map; after ``POSITIVE_SCANS`` steady ones the jump is taken.
        """
        if not self.seeded:
            self.seed(stamp_ms, arrival_ns - self.fixed_delay_ns)
        sensor_ns = self.unwrap(stamp_ms, arrival_ns) * 1_000_000
        excess = arrival_ns - (sensor_ns + self.estimator.offset_ns + self.fixed_delay_ns)
        jump_ms = None
        if excess < -self.NEGATIVE_TOLERANCE_NS:
            jump_ms = -excess / 1e6  # sensor clock ahead of where it should be
            self._restart(sensor_ns, arrival_ns)
        elif excess > self.POSITIVE_JUMP_NS:
            self._late.append(excess)
            if len(self._late) < self.POSITIVE_SCANS:
                return None, None
            if max(self._late) - min(self._late) >= self.POSITIVE_SPREAD_NS:
                self._late.pop(0)
                return None, None
            jump_ms = -float(np.median(self._late)) / 1e6
            self._restart(sensor_ns, arrival_ns)
        else:
            self._late = []
        return self.estimator.update(sensor_ns, arrival_ns), jump_ms

    def _restart(self, sensor_ns: int, arrival_ns: int) -> None:
        self.estimator.reset()
        self._late = []
        self.estimator.update(sensor_ns, arrival_ns)


class _Link:
    """One TCP connection: bytes in -> verified reply blocks, commands out."""

    def __init__(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter, decoder: scip.ScipReader,
                 raw: Callable[[str, bytes], None] = lambda direction, data: None):
        self.reader, self.writer, self.decoder, self.raw = reader, writer, decoder, raw
        self.pending: deque[scip.ScipReply] = deque()

    def send(self, line: bytes) -> None:
        self.raw("tx", line)
        self.writer.write(line)

    async def next_reply(self) -> scip.ScipReply:
        while not self.pending:
            data = await self.reader.read(_READ_CHUNK)
            self.raw("rx" if data else "close", data)
            if not data:
                raise _Fault("disconnected", "the sensor closed the connection")
            self.pending.extend(self.decoder.feed(data))
        return self.pending.popleft()

    def close(self, graceful: bool) -> None:
        with contextlib.suppress(Exception):
            if graceful:
                self.raw("tx", scip.qt())
                self.writer.write(scip.qt())  # laser off, stream stopped (§1.5)
                self.writer.close()
            else:
                self.writer.transport.abort()


class HokuyoDriver:
    """Streams scans from a Hokuyo UTM-30LX-EW (SCIP 2.0 over TCP); see the module docstring."""

    def __init__(self, cfg: LidarConfig, clock: Clock, emit: Callable[[Message], None], name: str = "lidar"):
        self.cfg = cfg
        self.clock = clock
        self.emit = emit
        self.name = name
        self.mode = cfg.mode  # "MD" or "ME"
        self.version: dict[str, str] = {}
        self.info: dict[str, str] = {}
        self.params: scip.SensorParams | None = None
        self.mapper: SensorTimeMapper | None = None
        self._decoder = scip.ScipReader()
        self._state = "starting"
        self._detail = "Driver not started yet."
        self._counters = {
            "scans": 0,
            "skipped_blocks": 0,
            "reconnects": 0,
            "decode_errors": 0,
            "stalls": 0,
            "connect_failures": 0,
            "clock_jumps": 0,
            "time_suspect": 0,
        }
        self._seq = 0
        self._arrivals: deque[int] = deque()
        self._last_scan_ns: int | None = None
        self._stream_start_ns = 0
        self._session_scans = 0
        self._event = DriverEvents(clock, emit, name)
        self.outages = Outages()  # begins at a fault, ends with the first scan after it
        self._geometry: dict[str, Any] = {}
        self._tm_rtt_ns = 0
        self._damage = DataErrorReporter(self._event, "lidar", info_only=frozenset({"skipped_blocks"}))
        self._clamp_reported = False

    # ---------------------------------------------------------------- public

    async def run(self) -> None:
        """Connect, configure, stream; on any fault report, back off and retry. Forever."""
        backoff = Backoff(START_S["tcp_sensor"], self.cfg.reconnect_max_s)
        while True:
            self._session_scans = 0
            try:
                await self._session()
            except asyncio.CancelledError:
                self._state = "stopped"
                self._detail = "Driver stopped."
                raise
            except _Fault as fault:
                self._on_fault(fault)
            except (OSError, EOFError) as exc:
                self._on_fault(_Fault("disconnected", f"connection error: {exc!r}"))
            except scip.ScipError as exc:
                self._on_fault(_Fault("protocol_error", f"unexpected reply: {exc}", Severity.ERROR))
            except Exception as exc:  # a bug must not kill the lidar: report, retry
                log.exception("%s: unexpected error", self.name)
                self._on_fault(_Fault("error", f"internal error {exc!r}", Severity.ERROR))
            backoff.session_ended(delivered=self._session_scans > 0)
            self._state = "backoff"
            await self.clock.sleep(backoff.wait_s())

    def status(self) -> dict:
        return self.driver_status().as_dict()

    def driver_status(self) -> DriverStatus:
        now = self.clock.now_ns()
        self._prune_arrivals(now)
        fresh = self._last_scan_ns is not None and now - self._last_scan_ns <= self.cfg.stall_timeout_s * 1e9
        ok = self._state == "streaming" and fresh
        counters = dict(self._counters)
        counters["bad_checksum"] = self._decoder.bad_checksum
        counters["malformed_blocks"] = self._decoder.malformed + self._decoder.oversize
        if ok:
            p = self.params
            detail = (f"Streaming {self.mode} scans at {self.rate_hz():.1f} Hz from "
                      f"{p.model if p else 'lidar'} at {self.cfg.host}:{self.cfg.port}, "
                      f"{self._geometry.get('n_beams', 0)} beams.")
        else:
            detail = self._detail
        # scans came and stopped (longer than the stall timeout): not "streaming", whatever the socket says
        stalled = self._state == "streaming" and self._last_scan_ns is not None and not fresh
        state = "stalled" if stalled else self._state
        return DriverStatus.build(self.outages, state=state, ok=ok, rate_hz=round(self.rate_hz(), 2),
                                  detail=detail, counters=counters,
                                  connected=self._state in ("handshake", "streaming"), extra={"device": self.identity()})

    def identity(self) -> dict:
        """What the lidar said it is at the last handshake (VV, PP): {} before one (the
        commissioning page's identity check)."""
        if self.params is None:
            return {}
        v, p = self.version, self.params
        return {"model": p.model, "serial": v.get("SERI", ""), "firmware": v.get("FIRM", ""),
                "vendor": v.get("VEND", ""), "product": v.get("PROD", ""), "scan_rpm": p.scan_rpm,
                "expected_hz": round(p.scan_rpm / 60.0 / (self.cfg.scan_interval + 1), 2)}

    def rate_hz(self) -> float:
        """Scans per second over the last ~2 s of clock time (0 when none)."""
        self._prune_arrivals(self.clock.now_ns())
        if len(self._arrivals) < 2:
            return 0.0
        span = self._arrivals[-1] - self._arrivals[0]
        return (len(self._arrivals) - 1) * 1e9 / span if span > 0 else 0.0

    # ---------------------------------------------------------------- session

    async def _session(self) -> None:
        cfg = self.cfg
        self._state = "connecting"
        self._detail = f"Connecting to the lidar at {cfg.host}:{cfg.port}."
        try:
            reader, writer = await self._within(memlink.open_connection(cfg.host, cfg.port), cfg.connect_timeout_s,
                                                "connect")
        except (OSError, _Fault) as exc:
            self._counters["connect_failures"] += 1
            why = exc.message if isinstance(exc, _Fault) else (os.strerror(exc.errno) if exc.errno else str(exc))
            raise _Fault("connect_failed",
                         f"cannot connect to {cfg.host}:{cfg.port} ({why}); check power, cable and IP address",
                         error=why) from None
        self._decoder.reset()
        link = _Link(reader, writer, self._decoder, lambda d, data: tap(self.emit, self.clock, self.name, d, data))
        link.raw("open", b"")
        graceful = False
        try:
            self._state = "handshake"
            self._detail = f"Configuring the lidar at {cfg.host}:{cfg.port}."
            await self._handshake(link)
            self._state = "streaming"
            await self._stream(link)
        except asyncio.CancelledError:
            graceful = True
            raise
        finally:
            link.close(graceful)

    async def _within(self, aw: Awaitable[T], seconds: float, what: str) -> T:
        """Await ``aw``, giving up after ``seconds`` of *clock* time."""
        task = asyncio.ensure_future(aw)
        timer = asyncio.ensure_future(self.clock.sleep(seconds))
        try:
            await asyncio.wait({task, timer}, return_when=asyncio.FIRST_COMPLETED)
        finally:
            timer.cancel()
            if not task.done():
                task.cancel()
                await asyncio.gather(task, return_exceptions=True)
        if task.cancelled():
            raise _Fault("timeout", f"no answer to {what} within {seconds:g} s", timeout_s=seconds, step=what)
        return task.result()

    async def _request(self, link: _Link, line: bytes, ok: tuple[str, ...] = (scip.STATUS_OK,)) -> scip.ScipReply:
        """Send one command, wait for the reply that echoes it; check its status."""
        want = line.rstrip(b"\n")
        link.send(line)

        async def matching() -> scip.ScipReply:
            while True:
                reply = await link.next_reply()
                if reply.echo.endswith(want):  # stale stream blocks before QT takes effect: skip
                    return reply

        reply = await self._within(matching(), self.cfg.connect_timeout_s, want.decode())
        if ok and reply.status not in ok:
            raise _Fault("handshake_failed",
                         f"lidar refused {want.decode()}: status {reply.status} ({scip.describe_status(reply.status)})",
                         Severity.ERROR, command=want.decode(), status=reply.status)
        return reply

    async def _handshake(self, link: _Link) -> None:
        reply = await self._request(link, scip.qt(), ok=())
        if reply.status == "0E":  # left in time-adjust mode by an earlier client ([urglib], §1.5)
            await self._request(link, scip.tm(2), ok=())
            reply = await self._request(link, scip.qt(), ok=())
        if reply.status != scip.STATUS_OK:
            raise _Fault("handshake_failed", f"lidar refused QT: status {reply.status} "
                         f"({scip.describe_status(reply.status)})", Severity.ERROR, status=reply.status)
        self.version = scip.parse_kv(await self._request(link, scip.vv()))
        self.params = p = scip.SensorParams.from_pp(scip.parse_kv(await self._request(link, scip.pp())))
        self.info = scip.parse_kv(await self._request(link, scip.ii()))
        self._configure_geometry(p)
        await self._sync_clock(link, p)
        cfg, g = self.cfg, self._geometry
        cmd = scip.md(g["start"], g["end"], g["cluster"], cfg.scan_interval, 0, name=self.mode)
        # With count 00 the data blocks echo the request verbatim: if the ack was lost, the
        # first matching block is already a scan; keep it for the stream.
        reply = await self._request(link, cmd, ok=(scip.STATUS_OK, scip.STATUS_DATA))
        if reply.status == scip.STATUS_DATA:
            link.pending.appendleft(reply)

    def _configure_geometry(self, p: scip.SensorParams) -> None:
        """Steps, angles and beam times of the requested scan, from PP (§1.7)."""
        cfg = self.cfg
        start = min(max(cfg.start_step, p.amin), p.amax)
        end = min(max(cfg.end_step, p.amin), p.amax)
        if end < start:
            raise _Fault("config_error", f"lidar start_step {cfg.start_step} > end_step {cfg.end_step} "
                         f"(sensor range {p.amin}..{p.amax}); fix [lidar] in config.toml", Severity.ERROR)
        if (start, end) != (cfg.start_step, cfg.end_step) and not self._clamp_reported:
            self._clamp_reported = True  # once per driver: the sensor's range does not change
            self._event("steps_clamped", Severity.WARNING,
                        f"lidar start_step/end_step {cfg.start_step}..{cfg.end_step} lie outside this sensor's "
                        f"{p.amin}..{p.amax}; scanning {start}..{end}. Fix [lidar] in config.toml.",
                        configured=[cfg.start_step, cfg.end_step], used=[start, end])
        cluster = max(1, cfg.cluster)
        self._geometry = {
            "start": start,
            "end": end,
            "cluster": cluster,
            "n_beams": scip.expected_values(start, end, cluster),
            "angle0_rad": p.angle_rad(start),
            "angle_step_rad": cluster * p.step_rad,
            "beam_dt_ns": cluster * p.step_ns,
            "first_step_offset_ns": round(start * p.step_ns),  # the stamp is taken at step 0
        }
        # Data can only leave the sensor once the sweep over its whole field (AMIN..AMAX)
        # is measured (UNVERIFIED for partial ranges; the fake follows the same rule).
        self.mapper = SensorTimeMapper(fixed_delay_ns=round((p.amax + 1) * p.step_ns))

    async def _sync_clock(self, link: _Link, p: scip.SensorParams) -> None:
        """TM0, TM1 x N, TM2: seed the sensor->host mapping from the shortest round trip."""
        await self._request(link, scip.tm(0), ok=("00", "02"))  # 02 = already in adjust mode
        best: tuple[int, int, int] | None = None  # (rtt, midpoint, timer)
        for _ in range(_TM_SAMPLES):
            t0 = self.clock.now_ns()
            reply = await self._request(link, scip.tm(1))
            t1 = self.clock.now_ns()
            timer_ms = scip.decode_timer(reply)
            if best is None or t1 - t0 < best[0]:
                best = (t1 - t0, (t0 + t1) // 2, timer_ms)
        await self._request(link, scip.tm(2), ok=("00", "03"))  # 03 = already out of it
        self.mapper.seed(best[2], best[1])
        self._tm_rtt_ns = best[0]

    async def _stream(self, link: _Link) -> None:
        self._stream_start_ns = self.clock.now_ns()
        self._detail = f"Waiting for the first scan from {self.cfg.host}:{self.cfg.port}."
        reading = asyncio.ensure_future(self._read_scans(link))
        watchdog = asyncio.ensure_future(self._watchdog())
        try:
            await asyncio.wait({reading, watchdog}, return_when=asyncio.FIRST_COMPLETED)
        finally:
            for task in (reading, watchdog):
                task.cancel()
            await asyncio.gather(reading, watchdog, return_exceptions=True)
        if reading.done() and not reading.cancelled() and reading.exception() is not None:
            raise reading.exception()
        silent_s = watchdog.result() if watchdog.done() and not watchdog.cancelled() else 0.0
        self._counters["stalls"] += 1
        raise _Fault("stall", f"no scan for {silent_s:.1f} s although connected; restarting the stream",
                     silent_s=round(silent_s, 3))

    async def _watchdog(self) -> float:
        """Returns the silence in seconds once no scan came for ``stall_timeout_s`` (clock time)."""
        limit_ns = int(self.cfg.stall_timeout_s * 1e9)
        while True:
            # one sleep to the deadline of the latest scan, re-armed only when it moved (no polling)
            last = self._last_scan_ns if self._last_scan_ns is not None else self._stream_start_ns
            last = max(last, self._stream_start_ns)
            silent = self.clock.now_ns() - last
            if silent > limit_ns:
                return silent / 1e9
            await self.clock.sleep(deadline_sleep_s(limit_ns - silent))

    async def _read_scans(self, link: _Link) -> None:
        while True:
            self._on_block(await link.next_reply())
            self._report_damage()

    def _report_damage(self) -> None:
        d, c = self._decoder, self._counters
        self._damage.check({"bad_checksum": d.bad_checksum, "malformed_blocks": d.malformed + d.oversize,
                            "decode_errors": c["decode_errors"], "skipped_blocks": c["skipped_blocks"],
                            "time_suspect": c["time_suspect"]})

    # ---------------------------------------------------------------- per block

    def _on_block(self, reply: scip.ScipReply) -> None:
        cmd = reply.command
        g = self._geometry
        if cmd is None or cmd.name != self.mode:
            self._counters["skipped_blocks"] += 1
            return
        if reply.status == scip.STATUS_OK:
            return  # a repeated acknowledgement
        if reply.status != scip.STATUS_DATA:
            self._counters["skipped_blocks"] += 1  # e.g. 0M "unstable" instead of 99 ([hlx])
            return
        if (cmd["start"], cmd["end"], max(1, cmd["cluster"])) != (g["start"], g["end"], g["cluster"]):
            self._counters["skipped_blocks"] += 1  # not the stream this session asked for
            return
        try:
            data = scip.decode_scan(reply)
        except scip.ScipError:
            self._counters["decode_errors"] += 1
            return
        if data.ranges.size != g["n_beams"]:
            self._counters["decode_errors"] += 1
            return
        arrival_ns = self.clock.now_ns()
        step0_ns, jump_ms = self.mapper.map(data.timestamp_ms, arrival_ns)
        if step0_ns is None:
            self._counters["time_suspect"] += 1  # not emitted: its host time is uncertain
            return
        if jump_ms is not None:
            self._counters["clock_jumps"] += 1
            self._event("clock_jump", Severity.WARNING,
                        f"lidar clock jumped by {jump_ms:+.0f} ms; time mapping restarted", jump_ms=round(jump_ms, 1))
        self._emit_scan(data, step0_ns + g["first_step_offset_ns"], arrival_ns)

    def _emit_scan(self, data: scip.ScanData, t_ns: int, arrival_ns: int) -> None:
        p, g = self.params, self._geometry
        mm = data.ranges
        range_m = mm.astype(np.float32) * np.float32(1e-3)
        range_m[(mm < p.dmin_mm) | (mm > p.dmax_mm)] = np.nan  # error codes (§1.6) and beyond range
        intensity = data.intensity.astype(np.float32) if data.intensity is not None else None
        scan = LidarScan(t_ns=int(t_ns), lidar=self.name, seq=self._seq, range_m=range_m,
                         angle0_rad=g["angle0_rad"], angle_step_rad=g["angle_step_rad"],
                         beam_dt_ns=g["beam_dt_ns"], intensity=intensity, stamp_ms=data.timestamp_ms)
        self._seq += 1
        self._counters["scans"] += 1
        self._session_scans += 1
        self._last_scan_ns = arrival_ns
        self._arrivals.append(arrival_ns)
        self._prune_arrivals(arrival_ns)
        if self._session_scans == 1:
            self._on_first_scan(arrival_ns)
        self.emit(scan)

    def _on_first_scan(self, now_ns: int) -> None:
        p = self.params
        ident = f"{p.model} serial {self.version.get('SERI', '?')}, firmware {self.version.get('FIRM', '?')}"
        back = self.outages.up(now_ns)
        if back.first:
            self._event("connected", Severity.INFO, f"lidar {ident} streaming from {self.cfg.host}:{self.cfg.port}",
                        model=p.model, serial=self.version.get("SERI", ""), firmware=self.version.get("FIRM", ""),
                        tm_rtt_ms=round(self._tm_rtt_ns / 1e6, 3), retries=back.attempts)
        elif back.gap_s is not None:
            self._counters["reconnects"] += 1
            self._event("reconnected", Severity.INFO,
                        f"lidar scans resumed after a {back.gap_s:.1f} s gap ({back.attempts} "
                        f"{'retry' if back.attempts == 1 else 'retries'})",
                        gap_s=round(back.gap_s, 3), retries=back.attempts)

    # ---------------------------------------------------------------- faults

    def _on_fault(self, fault: _Fault) -> None:
        # the gap starts at the last scan seen (or now, if this session never streamed)
        since = self._last_scan_ns if self._session_scans and self._last_scan_ns else None
        new_kind = self.outages.down(fault.kind, fault.message, self.clock.now_ns(), since_ns=since)
        self._detail = f"Lidar at {self.cfg.host}:{self.cfg.port}: {fault.message}; retrying."
        if new_kind:  # one event per kind and outage
            self._event(fault.kind, fault.severity, f"lidar: {fault.message}", host=self.cfg.host,
                        port=self.cfg.port, **fault.data)
        log.info("%s: %s (%s)", self.name, fault.kind, fault.message)

    def _prune_arrivals(self, now_ns: int) -> None:
        while self._arrivals and self._arrivals[0] < now_ns - _RATE_WINDOW_NS:
            self._arrivals.popleft()


__all__ = ["HokuyoDriver", "SensorTimeMapper"]
