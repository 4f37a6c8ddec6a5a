"""RTK GNSS receiver driver: the serial transport of the NMEA codec (PROTOCOLS.md §3).

:mod:`symeterd.drivers.nmea` turns bytes into sentences and fixes (pure); this module owns
the port: :class:`GnssDriver` reads the receiver (SerialStream), emits fixes and events
(fix changes, disconnects, stalls), reopens with the shared back-off
(:mod:`symeterd.drivers._policy`) and relays RTCM corrections to the receiver
(:meth:`GnssDriver.write_rtcm`). It closes an epoch once the line has been quiet for half an
epoch period (the hold, at most 0.1 s; see the codec's "Epoch assembly").
"""

from __future__ import annotations

import asyncio
import dataclasses
import math
from collections import deque
from typing import Callable

from symeterd.config import GnssConfig
from symeterd.drivers._alarm import Alarm
from symeterd.drivers._policy import START_S, Backoff, DriverEvents, DriverStatus, Outages, tap
from symeterd.drivers._report import DataErrorReporter, deadline_sleep_s
from symeterd.drivers.nmea import EpochAssembler, GnssStreamDecoder
from symeterd.drivers.serialio import SerialStream
from symeterd.messages import FixType, GnssFix, Message, Severity
from symeterd.timebase import Clock

# data_errors at INFO: foreign input (UBX/RTCM on the port) and a VTG left out of an epoch
# (its cause, a lost sentence, is counted as damage itself; a receiver that sends RMC at a
# lower rate than VTG changes the sentence before VTG now and then without any damage)
INFO_COUNTERS = frozenset({"other_bytes", "ubx_frames", "rtcm_frames", "unplaced_vtg"})
RTCM_MAX_PENDING_BYTES = 8192  # ~0.7 s of the port at 115200 bit/s; several epochs of a base's MSM (estimate)
#: the longest quiet that closes an epoch (0.5/rate_hz below 5 Hz would be more): a receiver sends
#: an epoch's sentences back to back (gaps of a few ms), so 0.1 s of quiet ends an epoch
HOLD_MAX_S = 0.1


class GnssDriver:
    """The RTK receiver on ``cfg.port`` (driver contract: docs/drivers.md, opening paragraph).

    Emits :class:`GnssFix` per epoch and :class:`Event` for connects, disconnects, stalls
    (no GGA for ``cfg.stall_timeout_s`` of clock time) and fix-type changes. RTCM frames
    handed to :meth:`write_rtcm` are written to the same port.
    """

    def __init__(self, cfg: GnssConfig, clock: Clock, emit: Callable[[Message], None], name: str = "gnss"):
        self.cfg = cfg
        self.clock = clock
        self.emit = emit
        self.name = name
        self.decoder = GnssStreamDecoder(cfg)
        # close an epoch after half a period of silence (module docstring, "Epoch assembly"), at
        # most HOLD_MAX_S: a receiver sends an epoch's sentences in one burst, and a 1 Hz one's
        # fixes held 0.5 s reached the filter older than its 0.5 s limit (all dropped)
        self.hold_s = min(HOLD_MAX_S, max(0.02, 0.5 / cfg.rate_hz))
        self._hold_ns = int(self.hold_s * 1e9)
        self._hold = Alarm(clock, self._on_hold)
        self.state = "idle"
        self.last_fix: GnssFix | None = None
        self._stream: SerialStream | None = None
        self._last_rx_ns = 0
        self._last_gga_ns = 0
        self._fix_times: deque[int] = deque(maxlen=50)
        self.detail = "not started"
        self.counters = {"opens": 0, "open_failures": 0, "disconnects": 0, "stalls": 0, "fixes": 0,
                         "fix_changes": 0, "rtcm_frames_out": 0, "rtcm_bytes_out": 0, "rtcm_dropped": 0,
                         "time_jumps": 0, "t_ns_held": 0}
        self._resyncs_seen = 0
        self._event = DriverEvents(clock, emit, name)
        self.outages = Outages()  # begins when the port fails or goes quiet, ends when it opens
        # UBX/RTCM on the same port is normal (INFO); bad checksums, broken sentences and
        # implausible fields are damage (WARNING)
        self._damage = DataErrorReporter(self._event, "GNSS receiver", info_only=INFO_COUNTERS)

    # ---------------------------------------------------------------- public
    def write_rtcm(self, frame: bytes) -> bool:
        """Queue one RTCM frame for the receiver; False (counted in ``rtcm_dropped``) when the
        port is not open or the receiver is not taking what was queued: more than
        RTCM_MAX_PENDING_BYTES waiting means corrections seconds old, useless for RTK."""
        stream = self._stream
        if stream is None or stream.pending_out + len(frame) > RTCM_MAX_PENDING_BYTES:
            self.counters["rtcm_dropped"] += 1
            return False
        try:
            queued = stream.write(frame)
        except OSError:
            queued = False
        if not queued:
            self.counters["rtcm_dropped"] += 1
            return False
        tap(self.emit, self.clock, self.name, "tx", frame)
        self.counters["rtcm_frames_out"] += 1
        self.counters["rtcm_bytes_out"] += len(frame)
        return True

    @property
    def port_open(self) -> bool:
        """The receiver port is open (RTCM can be written to it)."""
        return self._stream is not None

    @property
    def rtcm_pending_bytes(self) -> int:
        """Bytes queued for the receiver and not yet taken by it (0 while the port is closed)."""
        return self._stream.pending_out if self._stream is not None else 0

    def last_gga(self) -> bytes | None:
        """The receiver's latest GGA with a position, for the NTRIP caster (VRS)."""
        return self.decoder.assembler.last_gga_raw

    async def run(self) -> None:
        backoff = Backoff(START_S["serial"], self.cfg.reconnect_max_s)
        while True:
            self.state = "opening"
            try:
                stream = await SerialStream.open(self.cfg.port, self.cfg.baudrate)
            except OSError as exc:
                self.counters["open_failures"] += 1
                self.state = "disconnected"
                self.detail = f"Cannot open {self.cfg.port}: {exc.strerror or exc}."
                if self.outages.down("disconnected", self.detail, self.clock.now_ns()):
                    self._event("disconnected", Severity.ERROR,
                                f"GNSS receiver port {self.cfg.port} cannot be opened; check the receiver's "
                                "power, USB cable and udev link.", error=str(exc))
                await self.clock.sleep(backoff.wait_s())
                continue
            self.counters["opens"] += 1
            self._stream = stream
            tap(self.emit, self.clock, self.name, "open")
            self.decoder.nmea.reset()
            self.decoder.assembler.reset()
            now = self.clock.now_ns()
            self._last_rx_ns = self._last_gga_ns = now
            self.state = "streaming"
            self.detail = f"Port {self.cfg.port} open, waiting for NMEA."
            first = self.outages.up(now).first
            self._event("connected" if first else "reconnected", Severity.INFO,
                        f"GNSS receiver port {self.cfg.port} open.")
            reader = asyncio.create_task(self._read_loop(stream), name=f"{self.name}-read")
            watchdog = asyncio.create_task(self._watchdog(), name=f"{self.name}-watchdog")
            try:
                done, _ = await asyncio.wait({reader, watchdog}, return_when=asyncio.FIRST_COMPLETED)
            finally:
                self._hold.cancel()
                for t in (reader, watchdog):
                    t.cancel()
                await asyncio.gather(reader, watchdog, return_exceptions=True)
                self._stream = None
                stream.close()
            got_data = self.decoder.assembler.ggas > 0 and self._last_gga_ns > now
            if reader in done:
                exc = reader.exception()
                self.counters["disconnects"] += 1
                self.state = "disconnected"
                self.detail = f"Receiver port {self.cfg.port} lost."
                if self.outages.down("disconnected", self.detail, self.clock.now_ns()):
                    self._event("disconnected", Severity.ERROR,
                                f"GNSS receiver on {self.cfg.port} disconnected ({exc}); reopening.", error=str(exc))
            else:
                self.counters["stalls"] += 1
                self.state = "stalled"
                self.detail = f"No GGA from {self.cfg.port} for {self.cfg.stall_timeout_s:g} s."
                if self.outages.down("stall", self.detail, self.clock.now_ns()):
                    self._event("stall", Severity.WARNING,
                                f"No GGA from the GNSS receiver for {self.cfg.stall_timeout_s:g} s; reopening the "
                                "port. Check that GGA output is enabled at the configured baud rate.")
            backoff.session_ended(delivered=got_data)
            await self.clock.sleep(backoff.wait_s())

    def status(self) -> dict:
        return self.driver_status().as_dict()

    def driver_status(self) -> DriverStatus:
        f = self.last_fix
        now = self.clock.now_ns()
        rate = 0.0
        if len(self._fix_times) >= 2 and now - self._fix_times[-1] < 2e9 + 2e9 / self.cfg.rate_hz:
            span = self._fix_times[-1] - self._fix_times[0]
            rate = (len(self._fix_times) - 1) / (span * 1e-9) if span > 0 else 0.0
        fresh = f is not None and (now - self._last_gga_ns) * 1e-9 < self.cfg.stall_timeout_s
        ok = self.state == "streaming" and fresh and f.fix != FixType.NONE
        if self.state == "streaming" and f is not None and fresh:
            age = f" corrections {f.age_s:.1f} s old" if math.isfinite(f.age_s) else " no corrections"
            detail = f"{f.fix.label}, {f.num_sats} satellites,{age}."
        else:
            detail = self.detail
        nm = self.decoder.nmea.counters()
        asm = self.decoder.assembler
        return DriverStatus.build(
            self.outages, state=self.state, ok=bool(ok), rate_hz=rate, detail=detail,
            counters={**self.counters, **nm, **asm.rejected, "ggas": asm.ggas, "duplicate_ggas": asm.duplicates,
                      "too_few_satellites": asm.too_few_satellites, "time_resyncs": asm.resyncs},
            connected=self._stream is not None,
            # the fix is the receiver's now, not the last one it sent before it went quiet
            extra={"fix": f.fix.label if f and fresh and self.state == "streaming" else FixType.NONE.label,
                   "sats": f.num_sats if f else 0,
                   "age_s": f.age_s if f else math.nan, "hdop": f.hdop if f else math.nan, "pdop": asm.pdop,
                   "sentences_seen": dict(self.decoder.nmea.seen)})

    # ---------------------------------------------------------------- internals

    async def _read_loop(self, stream: SerialStream) -> None:
        dec = self.decoder
        while True:
            data = await stream.read()
            now = self.clock.now_ns()
            tap(self.emit, self.clock, self.name, "rx", data)
            self._last_rx_ns = now
            ggas = dec.assembler.ggas
            fixes = dec.feed(data, now)
            if dec.assembler.ggas != ggas:
                self._last_gga_ns = now
            for fix in fixes:
                self._publish(fix)
            if dec.assembler.pending:  # close the epoch after hold_s of quiet (one timer per epoch)
                self._hold.at(now + self._hold_ns)
            self._damage.check(self._input_counters())

    def _input_counters(self) -> dict[str, int]:
        """What the codec skipped or rejected (the data_errors report): all but the sentence count."""
        nm = self.decoder.nmea.counters()
        del nm["sentences"]
        return {**nm, **self.decoder.assembler.rejected}

    def _on_hold(self) -> None:
        """The hold alarm: the line was quiet for ``hold_s`` after the last read."""
        if self.decoder.assembler.pending and self.clock.now_ns() - self._last_rx_ns >= self._hold_ns:
            for fix in self.decoder.flush():
                self._publish(fix)

    async def _watchdog(self) -> None:
        """Returns once no GGA came for ``stall_timeout_s``: one sleep per deadline, no polling."""
        stall_ns = int(self.cfg.stall_timeout_s * 1e9)
        while True:
            silent = self.clock.now_ns() - self._last_gga_ns
            if silent > stall_ns:
                return
            await self.clock.sleep(deadline_sleep_s(stall_ns - silent))

    def _publish(self, fix: GnssFix) -> None:
        resyncs = self.decoder.assembler.resyncs
        if resyncs != self._resyncs_seen:  # the epoch just built restarted the UTC -> host mapping
            self._resyncs_seen = resyncs
            self.counters["time_jumps"] += 1
            self._event("time_jump", Severity.WARNING,
                        "The GNSS receiver's UTC time jumped by more than "
                        f"{EpochAssembler.RESYNC_NS / 1e9:g} s; its time mapping was restarted.",
                        utc_ns=fix.utc_ns)
        prev = self.last_fix
        if prev is not None and fix.t_ns <= prev.t_ns:
            # a restarted UTC -> host mapping (a jump) can place an epoch at or before the last one:
            # one stream's host times never go backwards (DESIGN §4), so it follows the last by 1 ns
            self.counters["t_ns_held"] += 1
            fix = dataclasses.replace(fix, t_ns=prev.t_ns + 1)
        self.last_fix = fix
        self.counters["fixes"] += 1
        self._fix_times.append(self.clock.now_ns())
        self.emit(fix)
        if prev is not None and prev.fix != fix.fix:
            self.counters["fix_changes"] += 1
            worse = fix.fix < prev.fix
            self._event("fix_change", Severity.WARNING if worse else Severity.INFO,
                        f"GNSS fix changed from {prev.fix.label} to {fix.fix.label}"
                        + (" (check corrections: NTRIP / base radio)." if worse and prev.fix >= FixType.RTK_FLOAT
                           else "."),
                        **{"from": prev.fix.label, "to": fix.fix.label, "gga_quality": fix.gga_quality})
        elif prev is None:
            self._event("fix_change", Severity.INFO, f"GNSS fix: {fix.fix.label}.",
                        **{"from": None, "to": fix.fix.label, "gga_quality": fix.gga_quality})
