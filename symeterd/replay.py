"""`symeterd replay`: a recording's raw bytes back through the same drivers and pipeline.

The recording (docs/recording.md) holds every byte each device sent and every byte sent to
it, stamped with the host time at the read or write, and the opening of each link. Replay
stands up one *replay device* per recorded device, in the daemon's own process
(:mod:`~symeterd.drivers.memlink`: a TCP peer for a lidar and the NTRIP caster, a serial port
for the IMU, the GNSS receiver and a base radio, which the drivers open by the config's address
and path through their unchanged read paths), starts the unchanged
:class:`~symeterd.daemon.Daemon` on a
:class:`~symeterd.timebase.VirtualClock` against them, and walks the recording in order:

* ``rx`` (bytes the device sent): the clock is advanced to the recorded arrival time, the
  bytes are written, and the replay waits until the driver has read all of them (its own
  raw tap counts them), so every chunk is read at its recorded time and the drivers decode the
  same messages with the same ``t_ns``;
* ``tx`` (bytes the driver sent): the replay waits until the driver has sent as many bytes
  as it had then (a reply is never written before the request it answers);
* ``open``: the clock goes to the recorded time and the replay waits for the driver to open
  the link (a reconnect after a fault is part of the recording); ``close`` (the device closed
  a TCP link): the replay device closes it;
* the operator's session start and stop (``/events``, ``session.start``/``session.stop``)
  at their recorded times.

Each wait is woken by the driver's tap that satisfies it (:class:`TapWait`), not polled; a
wait that the driver does not satisfy within ``MAX_WAIT_S`` of wall time (a different config
whose driver asks something else) is counted in ``replay_stalls`` and the replay goes on. The
localization and mapping stages run inline on the loop (:class:`_OrderedQueue`): every item
is handled as soon as the order allows, on the thread that put it, so nothing is handed
between threads per item and the pipeline is done with a chunk before the next is written.
Every publish goes through the recorded order (:func:`_publish_as_recorded`), so the replay
publishes where the live run did and nowhere else; a recorded silo switch (``/session/silo``)
is re-applied where the localization queue took it; the clock moves only with no store call in
flight, so replays of one recording are identical to each other too. The replay records itself
only with ``record=True``; its periodic checkpoints are not encoded, and the dashboard's
calibration drive is not followed (nothing a headless replay reports reads them).
The summary has the headless demo's keys (plus ``replay_cpu_s`` and ``realtime_factor_cpu``);
the simulator's keys come from the recording's ``/sim/truth`` channel when it has one (a demo
recording).
"""

from __future__ import annotations

import asyncio
import collections
import dataclasses
import json
import shutil
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from .config import Config, parse_config
from .drivers import memlink
from .messages import RawBytes
from .pipeline.mount_gate import run_summary
from .store.mcap_read import open_recording
from .store.mcap_schemas import SILO_TOPIC
from .store.mcap_parts import part_of
from .store.recorder import PUBLISH, mapping_key
from .timebase import VirtualClock
from .resume import MapperCall
from .workers import DropOldestQueue

MAX_WAIT_S = 2.0  # wall seconds the replay waits for a driver before it goes on (counted)
MAX_BACKLOG = 32  # pipeline items let pile up before the replay waits (as the headless demo)
DEVICE_SECTIONS = ("lidar", "lidar2", "imu", "gnss", "ntrip")  # what the devices were asked: always the recording's


class _OrderedQueue(DropOldestQueue):
    """A worker's queue in a replay, whose stage runs *inline*: each item is handled on the
    thread that puts it (the loop for the drivers' messages and the session's calls; the
    localizer's handler, itself inline, for the poses) as soon as it may be, so the pipeline
    costs no thread hand-over per item and is always done with what the drivers emitted
    before the replay takes its next step. The worker threads stay up with nothing to take.

    With ``order`` (the recording's own config), items are handled in the order the live
    worker took them (``/pipeline/mapping``; the localizer's is the order of ``/imu`` and
    ``/gnss`` in the file), and the map is published where the live run published it; an
    item the live run never took (its queue dropped it) is held and counted at the end.
    Without, first in first out. Never drops."""

    def __init__(self, order: list | None, name: str, publish=None):
        super().__init__(1 << 30, name)
        self._fifo = order is None
        self._order = collections.deque(tuple(k) for k in order or ())
        self._held: dict[tuple, object] = {}
        self._publish = publish
        self._handle = None  # the worker's handle_one, once the daemon has started its workers
        self._owner: int | None = None  # the thread that handles (the loop's)
        self._loop: asyncio.AbstractEventLoop | None = None
        self._busy = False
        self.released = 0
        self._released_at_publish = 0  # `released` at the last publish
        self._recorded = order is not None  # the recorded order is still being followed

    def bind(self, handle, loop: asyncio.AbstractEventLoop) -> None:
        """Handle the items from now on with ``handle`` on ``loop``'s thread."""
        self._handle, self._loop, self._owner = handle, loop, threading.get_ident()
        self._pump()

    def task_done(self) -> None:
        self.done_count += 1

    def _key(self, item) -> tuple:
        return tuple(mapping_key(item))

    def put(self, item) -> None:
        if self._owner is not None and threading.get_ident() != self._owner:
            self._loop.call_soon_threadsafe(self.put, item)  # (no stage puts from elsewhere; kept safe)
            return
        key = self._key(item)
        if self._fifo:
            self._order.append(key)
        self._held[key] = item
        self.put_count += 1
        self._pump()

    def _pump(self) -> None:
        """Handle every item that may be handled now (a put from inside a handler of this queue
        is picked up by the running pump)."""
        if self._busy or self._handle is None:
            return
        self._busy = True
        try:
            while (item := self._next()) is not None:
                self.released += 1
                self._handle(item)
        finally:
            self._busy = False

    def _next(self):
        if not self._order:
            # past the recorded order (a recording cut by a power cut, the stop's last checkpoint):
            # the daemon's own calls still run, in the order made; data stays held (the live run never took it)
            call = next((k for k in self._held if k[0] == "c"), None)
            return self._held.pop(call) if call is not None else None
        head = self._order[0]
        if head == tuple(PUBLISH):
            self._order.popleft()
            self.put_count += 1  # a publish is an item of its own: task_done() balances it
            return self._publish
        item = self._held.pop(head, None)
        if item is not None:
            self._order.popleft()
        return item

    def get(self, timeout: float):
        """The worker thread's: nothing to take (the stage runs inline); it waits for its stop."""
        with self._cond:
            self._cond.wait(timeout)
        return None

    def _idle(self) -> bool:
        """Nothing the stage could take now, and nothing it is working on."""
        head = self._order[0] if self._order else None
        ready = head is not None and (head == tuple(PUBLISH) or head in self._held)
        return not ready and self.done_count >= self.released

    @property
    def unfinished(self) -> int:
        return 0 if self._idle() else 1

    def may_publish(self) -> bool:
        """Whether a publish asked for from outside this queue's own recorded ``P`` steps (a
        checkpoint's, inside its call; a drain's) is one the live run made: the recorded order
        has a ``P`` next (taken here), or the order is done with and items were handled since
        the last publish (the end of a cut recording). Otherwise the live run did not publish
        there, and a publish would move the map's state where the live run's did not."""
        if not self._recorded:
            return self._fifo or self.released > self._released_at_publish
        if self._order and self._order[0] == tuple(PUBLISH):
            self._order.popleft()
            return True
        return False

    def published(self) -> None:
        self._released_at_publish = self.released

    def finish(self) -> int:
        """The end of the recording: what is left is handled in arrival order; returns how many
        recorded steps found no item."""
        missing = sum(1 for k in self._order if k != tuple(PUBLISH))
        self._recorded = False
        self._order = collections.deque(self._held)
        self._pump()
        return missing


class TapWait:
    """One wait at a time for a condition on what the drivers' raw taps have counted (bytes read
    or sent, links opened): :meth:`poke` (from the tap) wakes it the moment the condition holds,
    so the loop sleeps in its selector meanwhile instead of polling, and the replay goes on right
    after the driver's read (the callback the tap runs in) has finished."""

    def __init__(self, max_wait_s: float = MAX_WAIT_S):
        self.max_wait_s = max_wait_s
        self._done = None
        self._fut: asyncio.Future | None = None

    async def until(self, done) -> bool:
        """True once ``done()`` holds; False after ``max_wait_s`` of wall time without."""
        if done():
            return True
        loop = asyncio.get_running_loop()
        self._done, self._fut = done, loop.create_future()
        timer = loop.call_later(self.max_wait_s, self._settle, self._fut, False)
        try:
            return await self._fut
        finally:
            timer.cancel()
            self._done = self._fut = None

    def poke(self) -> None:
        if self._fut is not None and self._done():
            self._settle(self._fut, True)

    @staticmethod
    def _settle(fut: asyncio.Future, value: bool) -> None:
        if not fut.done():
            fut.set_result(value)


def recording_config(rec, override: Config | None = None) -> Config:
    """The recording's own config, or ``override`` with the recording's device sections (the
    drivers must ask the replay what they asked the devices)."""
    data = rec.config_json()
    if data is None:
        raise ValueError(f"{rec.path} holds no config (not written by symeterd's recorder)")
    recorded = parse_config(data, f"{rec.path} (recorded config)")
    if override is None:
        return recorded
    return override.replace(**{s: getattr(recorded, s) for s in DEVICE_SECTIONS})


class Replay:
    def __init__(self, path: str | Path | list, *, config: Config | None = None, data_dir: str | Path | None = None,
                 exact: bool = True, whole_set: bool = True, observe=None, record: bool = False):
        # one part stands for its whole run (the devices' handshakes are in the first part);
        # whole_set=False: that file alone; a list: those files in order
        self.rec = open_recording(path, whole_set=whole_set)
        self.cfg = recording_config(self.rec, config)
        self.same_config = config is None
        self.work = Path(tempfile.mkdtemp(prefix="symeter-replay-"))
        self.data_dir = Path(data_dir) if data_dir else self.work / "data"
        self.clock = VirtualClock()
        self.devices: dict[str, memlink.MemoryTcpPeer | memlink.MemorySerialPort] = {}
        self.seen = collections.defaultdict(collections.Counter)  # device -> rx/tx bytes, opens the driver made
        self.fed = collections.defaultdict(collections.Counter)  # device -> what the recording said so far
        self.stalls = collections.Counter()
        self.truth: dict | None = None
        self.daemon = None
        self.session_id: int | None = None
        self.exact = exact
        self.order: list = []  # the live mapper's input order (the recording's own config only)
        self.loc_order: list = []  # and the localizer's
        self._advance_after: dict[str, tuple[int, int]] = {}  # device -> (rx bytes, then clock to t_ns)
        self.unmatched = 0
        self._tap_wait = TapWait()  # the replay's wait for what the drivers' taps count
        self._next_publish_ns = 0
        self.record = record  # the replay records itself (its own MCAP in data_dir/recordings): off by default
        self._switch: asyncio.Task | None = None  # a recorded silo switch under way
        self.silo_switches = 0
        self.observe = observe  # observe(daemon): a coroutine run beside the replay (a bench's probe, a test's task)

    async def _devices(self, names: set[str]) -> dict:
        """One in-process replay device per recorded device (drivers/memlink.py): a TCP peer for
        a lidar and the NTRIP caster at their recorded address, a serial port for the IMU, the
        receiver and a base radio. The drivers open them as they would the OS's."""
        cfg, changes = self.cfg, {}
        for name in sorted(names):
            if name in ("lidar", "lidar2") or (name == "rtcm" and cfg.gnss.rtcm_source == "ntrip"):
                section = getattr(cfg, "ntrip" if name == "rtcm" else name)  # the recorded address: requests as live
                dev = memlink.MemoryTcpPeer(section.host, section.port)
            else:
                dev = memlink.MemorySerialPort(str(self.work / name))
                key = {"imu": ("imu", "port"), "gnss": ("gnss", "port"), "rtcm": ("gnss", "rtcm_port")}[name]
                changes.setdefault(key[0], {})[key[1]] = dev.path
            self.devices[name] = dev
        return changes

    def _tap(self, original):
        def emit(msg):
            if isinstance(msg, RawBytes):
                self.seen[msg.device][msg.direction] += len(msg.data) if msg.direction in ("rx", "tx") else 1
                after = self._advance_after.get(msg.device)
                if msg.direction == "rx" and after is not None and self.seen[msg.device]["rx"] >= after[0]:
                    del self._advance_after[msg.device]
                    # after the driver's read has run (FIFO: before the continuation that sends)
                    asyncio.get_running_loop().call_soon(self.clock.advance_to, after[1])
                self._tap_wait.poke()  # the replay goes on once this read has run
            original(msg)
        return emit

    async def _wait(self, what: str, done) -> None:
        if not await self._tap_wait.until(done):
            self.stalls[what] += 1

    async def _settle(self) -> None:
        """With the stages inline (``exact``) they are done with what the drivers emitted; the
        map is published every 1/publish_hz of recorded time (without a recorded order).
        Otherwise (throttled) the replay waits while the workers' backlog is over MAX_BACKLOG."""
        d = self.daemon
        if not self.exact and d.pipeline_backlog() > MAX_BACKLOG:
            # blocking the loop here is what is wanted: nothing may happen on it until the workers
            # are done; a 20 us sleep hands the GIL to them at once (an asyncio sleep is >= 1 ms)
            deadline = time.monotonic() + 30.0
            while d.pipeline_backlog() > MAX_BACKLOG and time.monotonic() < deadline:
                time.sleep(0.00002)
        if self.exact and not self.order and self.clock.now_ns() >= self._next_publish_ns:
            self._next_publish_ns = self.clock.now_ns() + int(1e9 / d.cfg.daemon.publish_hz)
            d.publish()  # the stages are idle: on the loop thread, as drain() does

    async def run(self) -> dict:
        from .daemon import Daemon

        wall0, cpu0 = time.monotonic(), time.process_time()  # (CPU: every thread of this process)
        start_ns, devices = self._scan()
        self.clock = VirtualClock(start_ns)
        changes = await self._devices(devices)
        cfg = self.cfg.replace(daemon={"data_dir": str(self.data_dir), "record": self.record, "foxglove_port": 0},
                               localization={"record": False}, **changes)
        self.daemon = d = Daemon(cfg, self.clock, serve_ui=False, install_signals=False)
        for drv in [*d.lidars.values(), d.imu, d.gnss] + ([d.rtcm_relay] if d.rtcm_relay is not None else []):
            drv.emit = self._tap(drv.emit)
        if self.exact or self.order:  # publishes where the live run did, or on the recorded time (_settle)
            _no_wall_clock_publish(d)  # ... never on the mapping worker's wall clock
        if self.exact:
            d.map_queue = _OrderedQueue(self.order or None, "mapping", MapperCall(d.publish))
            d.loc_queue = _OrderedQueue(self.loc_order or None, "localization")
            _publish_as_recorded(d, d.map_queue)
        _checkpoints_at_stops_only(d)
        # the commissioning page's calibration drive (docs/commissioning.md) follows every IMU sample
        # for the dashboard alone: a headless replay serves none, and nothing it reports reads it
        d.calibration_drive.update = _not_followed
        t_end = start_ns
        await d.start()
        d.store_thread.on_idle = self._tap_wait.poke
        for w in d.workers:  # the stages run inline, on the loop (_OrderedQueue)
            if isinstance(w.queue, _OrderedQueue):
                w.queue.bind(w.handle_one, asyncio.get_running_loop())
        observer = asyncio.get_running_loop().create_task(self.observe(d)) if self.observe is not None else None
        try:
            prev = None
            for rec in self._device_records():
                if prev is not None:
                    await self._step(*prev, next_record=rec)
                prev = rec
                t_end = max(t_end, rec[1])
            if prev is not None:
                await self._step(*prev, next_record=None)
            self.clock.advance_to(t_end)
            await asyncio.sleep(0.05)
            if isinstance(d.map_queue, _OrderedQueue):
                self.unmatched = d.loc_queue.finish() + d.map_queue.finish()
            await self._switched()  # (a recording cut during a switch: it completes on what came)
            await d.drain()
            return await self._summary(time.monotonic() - wall0, (t_end - start_ns) * 1e-9,
                                       time.process_time() - cpu0)
        finally:
            if observer is not None:
                observer.cancel()
                await asyncio.gather(observer, return_exceptions=True)
            await d.shutdown()
            for dev in self.devices.values():
                dev.close()
            if self.work not in self.data_dir.parents:  # the replay's own directory: the session went elsewhere
                shutil.rmtree(self.work, ignore_errors=True)

    def _device_records(self):
        """(topic, t_ns, data) of what the replay acts on, in file order."""
        for ch, m in self.rec.records():
            if ch.topic.startswith("/raw/") or ch.topic in ("/events", SILO_TOPIC):
                yield ch.topic, m.log_time, m.data

    def _scan(self) -> tuple[int, set[str]]:
        """The daemon's start time in the recording and the devices it recorded."""
        start, devices = None, set()
        for ch, m in self.rec.records():
            if ch.topic == "/daemon":
                start = start if start is not None else json.loads(m.data)["start_ns"]
            elif ch.topic.startswith("/raw/"):
                devices.add(ch.topic.split("/")[2])
            elif ch.topic == "/sim/truth":
                self.truth = json.loads(m.data)
            elif ch.topic == "/pipeline/mapping" and self.same_config:
                self.order.append(json.loads(m.data))
            elif ch.topic == SILO_TOPIC and self.same_config:  # a silo switch: the new filter, in that order too
                self.loc_order.append(["c", "swap_localizer"])
            elif ch.topic in ("/imu", "/gnss") and self.same_config:  # written in the localization queue's order
                d = json.loads(m.data)
                self.loc_order.append(["i", d["counter"], d["t_ns"]] if ch.topic == "/imu" else ["g", d["t_ns"]])
        if start is None:
            info = part_of(self.rec.path)
            if info is not None and info[1] > 0:
                raise ValueError(f"{self.rec.path} is part {info[1]} of the recording {info[0].name}: a replay starts "
                                 "at its first part (the devices' handshakes); give that part or the whole set")
            raise ValueError(f"{self.rec.path}: no /daemon record (not a daemon recording)")
        return start, devices

    async def _advance(self, t_ns: int) -> None:
        """The clock to ``t_ns``, once every driver has sent what it had sent before then in the
        recording (a driver answers a reply in a later loop turn: the clock must not run ahead
        of it, or its request and its clock reads carry a later time than they did live)."""
        if t_ns > self.clock.now_ns():
            store = self.daemon.store_thread
            while store.in_flight:  # every store call back on the loop first, at the same data time every run
                if not await self._tap_wait.until(lambda: store.in_flight == 0):
                    self.stalls["store"] += 1
                    break
            for name in self.fed:
                tx = self.fed[name]["tx"]
                if self.seen[name]["tx"] < tx:
                    await self._wait(f"{name}_tx", lambda: self.seen[name]["tx"] >= tx)
            self.clock.advance_to(t_ns)

    async def _step(self, topic: str, t_ns: int, data: bytes, next_record=None) -> None:
        if topic.startswith("/raw/"):
            parts = topic.split("/")
            name = parts[2]
            dev = self.devices[name]
            kind = "rx" if len(parts) == 3 else parts[3]
            if kind == "rx":
                await self._advance(t_ns)
                tx = self.fed[name]["tx"]
                if self.seen[name]["tx"] < tx:
                    # a reply at the same time as its request: the driver sends the request first (the
                    # file's order), so it is written only once the driver has sent what it had then
                    await self._wait(f"{name}_tx", lambda: self.seen[name]["tx"] >= tx)
                self.fed[name]["rx"] += len(data)
                want = self.fed[name]["rx"]
                if next_record is not None and next_record[0] == f"/raw/{name}/tx" and next_record[1] > t_ns:
                    # the driver answers this at once: its request went out at the recorded time (a
                    # handshake step, the lidar's clock sync), so the clock is there when it sends
                    self._advance_after[name] = (want, next_record[1])
                dev.write(data)
                await self._wait(f"{name}_rx", lambda: self.seen[name]["rx"] >= want)
                await self._settle()
            elif kind == "tx":
                await self._advance(t_ns)  # a request on a timer (the caster's GGA) is due then
                self.fed[name]["tx"] += len(data)
            else:
                event = json.loads(data).get("event")
                await self._advance(t_ns)
                if event == "open":
                    self.fed[name]["open"] += 1
                    want = self.fed[name]["open"]
                    await self._wait(f"{name}_open", lambda: self.seen[name]["open"] >= want)
                elif event == "close":
                    dev.close_link()
        elif topic == SILO_TOPIC:
            await self._advance(t_ns)
            # as a task: the switch completes once the stages have taken it in the recorded order,
            # which may need data still to come; the next session's start waits for it
            self._switch = asyncio.get_running_loop().create_task(self._switch_silo(json.loads(data)["silo"]))
        elif topic == "/events":
            e = json.loads(data)
            if e.get("source") == "session" and e.get("kind") in ("start", "stop"):
                await self._advance(t_ns)
                await self._switched()
                if e["kind"] == "start":
                    # where the recorded run started one (its own check passed then, or predates it)
                    self.session_id = (await self.daemon.start_session(check_sensors=False)).get("session_id")
                elif self.daemon.session.id is not None:
                    await asyncio.sleep(0.05)  # as the demo: the last bytes reach the drivers, the
                    await self.daemon.drain()  # pipeline empties, then the session stops
                    await self.daemon.stop_session()

    async def _switch_silo(self, silo: dict) -> None:
        """The recorded silo switch (POST /api/session/start {"silo_id"} between sessions): the
        silo into this replay's store (its id there is its own), then the daemon's own switch
        (symeterd/silos.py: localization and mapping rebuilt on its frame and grid, its floor
        and map continuation from this replay's store)."""
        from .silos import use_silo

        d = self.daemon
        cfg = dataclasses.replace(d.session.cfg.silo, **silo)
        silo_id = await d.store_thread.call(d.store.ensure_silo, cfg)
        await use_silo(d.session, silo_id)
        self.silo_switches += 1

    async def _switched(self) -> None:
        """A silo switch under way has completed (the session's start or stop comes after it)."""
        if self._switch is not None:
            switch, self._switch = self._switch, None
            await switch  # (a failed switch fails the replay: the rest would be mapped on the wrong silo)

    async def _summary(self, wall_s: float, sim_s: float, cpu_s: float) -> dict:
        d = self.daemon
        snap = d.map_snapshot()
        session_id = d.session.id if d.session.id is not None else self.session_id
        status = d.status()
        if d.session.id is not None:
            await d.stop_session()
        t = self.truth or {}
        volume = snap.volume if snap is not None else None
        vol = float(volume.volume_m3) if volume is not None else 0.0
        truth_volume = t.get("truth_volume_m3")
        out = {
            "session_id": session_id, "scenario": t.get("scenario"), "seed": t.get("seed"),
            "sim_seconds": t.get("sim_seconds", round(sim_s, 3)),
            "wall_seconds": round(wall_s, 3), "realtime_factor": round(sim_s / wall_s, 2) if wall_s > 0 else None,
            "scans": d.counts["scans"], "imu_samples": d.counts["imu_samples"], "gnss_fixes": d.counts["gnss_fixes"],
            "gnss_rate_hz": d.cfg.gnss.rate_hz,
            "scans_fused": snap.scans if snap is not None else 0,
            "scans_refused_pose": snap.scans_refused if snap is not None else 0,
            "scans_fused_float": int(d.mapper.counters.get("scans_fused_float", 0)),
            "scans_dropped_no_pose": int(d.mapper.counters.get("scans_dropped_no_pose", 0)),
            "cells_observed": int((snap.count > 0).sum()) if snap is not None else 0,
            "coverage": round(volume.coverage, 4) if volume is not None else 0.0,
            "volume_m3": round(vol, 3),
            "volume_std_m3": round(float(volume.std_m3), 3) if volume is not None else None,
            "unobserved_area_m2": round(float(volume.unobserved_area_m2), 2) if volume is not None else None,
            "interpolated_area_m2": round(float(volume.interpolated_area_m2), 2) if volume is not None else None,
            "interpolated_volume_m3": round(float(volume.interpolated_volume_m3), 3) if volume is not None else None,
            "truth_volume_m3": truth_volume,
            "volume_error_pct": (round(100.0 * (vol - truth_volume) / truth_volume, 2)
                                 if truth_volume else None),
            "queue_drops": d.loc_queue.dropped + d.map_queue.dropped,
            "lidars": sorted(d.lidars),
            "scans_by_lidar": {n: drv.status()["counters"].get("scans", 0) for n, drv in d.lidars.items()},
            "gnss_quality_counts": t.get("gnss_quality_counts", {}),
            "rtcm_frames": d.counts.get("rtcm_frames", 0),
            "imu_link": {"sent": t.get("imu_sent"), "dropped": t.get("imu_dropped"),
                         **{k: d.imu.status()["counters"].get(k, 0) for k in ("samples", "gaps", "stalls", "reconnects", "resyncs")}},
            "truth_mass_kg": t.get("truth_mass_kg"), "truth_max_passes": t.get("truth_max_passes"),
            "truth": None,  # the simulator's truth.npz stays with the live run; its figures are above
            "events": len(d.events),
            **run_summary(status),
            "db": str(d.db_path),
            "recording": str(self.rec.path), "recording_truncated": self.rec.truncated,
            "recording_parts": len(self.rec.parts),
            "recording_missing_parts": [p.name for p in self.rec.missing],
            "replay_stalls": dict(self.stalls),
            "replay_mode": "recorded order" if self.order else ("exact" if self.exact else "throttled"),
            "replay_unmatched_steps": self.unmatched,
            "replay_silo_switches": self.silo_switches, "silo": d.cfg.silo.name,
            # recorded seconds per CPU second of this process (all threads, daemon start to here):
            # what the replay costs, whatever else the machine runs
            "replay_cpu_s": round(cpu_s, 3),
            "realtime_factor_cpu": round(sim_s / cpu_s, 2) if cpu_s > 0 else None,
        }
        self.data_dir.mkdir(parents=True, exist_ok=True)
        out["map"] = _save_map(snap, self.data_dir / "map.npz")
        return out


def _no_wall_clock_publish(d) -> None:
    """The daemon's mapping worker also publishes when a period of wall time has passed since
    the last publish (daemon.py); a replay publishes only where the recording says (or on data
    time), so every publish puts the wall-clock mark out of reach again."""
    daemon_publish = d.publish

    def publish() -> None:  # (named so: the replay's own /pipeline/mapping records a publish as one)
        daemon_publish()
        d._last_publish_wall = float("inf")
    d._last_publish_wall = float("inf")
    d.publish = publish


def _publish_as_recorded(d, queue: _OrderedQueue) -> None:
    """Every publish of the replay goes through ``queue``: its own recorded ``P`` steps publish,
    any other (a checkpoint's inside its call, a drain's) only where the live run published
    (:meth:`_OrderedQueue.may_publish`), so the replay makes the live run's publishes and no
    more. And on the loop's thread: the daemon's ``drain`` publishes on a worker thread, which
    here would race the stages running inline on the loop."""
    daemon_publish = d.publish

    def recorded_publish() -> None:  # a P step of the recorded order
        queue.published()
        daemon_publish()

    def publish() -> None:
        if queue.may_publish():
            recorded_publish()

    async def drain(timeout_s: float = 30.0) -> None:  # the stages are inline: nothing is queued
        # as the live drain: the data ended — where the live run's drain was (its recorded step), and
        # only as often; a recording without the step (older) keeps its order
        key = ("c", "_end_of_data")
        if key not in queue._held and (queue._fifo or key in queue._order):
            queue.put(MapperCall(d._end_of_data))
        publish()

    recorded_publish.__name__ = "publish"  # (a publish step: the replay's own recording keeps it as one)
    queue._publish = MapperCall(recorded_publish)
    d.publish, d.drain = publish, drain


def _not_followed(msg) -> None:
    """(A dashboard-only stage a headless replay leaves out.)"""


def _checkpoints_at_stops_only(d) -> None:
    """A replay's periodic checkpoints keep their place in the mapping order and what they do to
    the map (the snapshot published, the state taken: pending scans fused first), but are not
    encoded nor stored: they are for resuming a session after a power cut, and a stop replaces
    them by its final keyframe anyway (resume.Checkpointer.final), which is written as live. So
    the stored session is the live run's, for ≈ 40 ms of encoding and a commit less every
    ``daemon.checkpoint_s``."""
    ck = d.checkpointer
    full = ck.checkpoint

    async def checkpoint(*, keyframe: bool | None = None):
        if keyframe:
            return await full(keyframe=keyframe)
        s = d.session
        if s.id is None or s.store is None or s.storage.full:
            return None

        def encode() -> None:  # (as the live checkpoint's call: its step's name in the order is the call's)
            ck.mapping.publish()
            ck.mapping.mapper.checkpoint_state()
        await ck.mapping.call(encode)
        return None
    ck.checkpoint = checkpoint


def _save_map(snap, path: Path) -> str | None:
    """The replayed map (as the demo's map.npz) for a cell-by-cell comparison."""
    if snap is None:
        return None
    np.savez_compressed(path, t_ns=np.int64(snap.t_ns), height_m=snap.height_m, variance_m2=snap.variance_m2,
                        count=snap.count, passes=snap.passes, last_seen_ns=snap.last_seen_ns)
    return str(path)


async def replay(path: str | Path | list, *, config: Config | None = None, data_dir: str | Path | None = None,
                 whole_set: bool = True, record: bool = False) -> dict:
    return await Replay(path, config=config, data_dir=data_dir, whole_set=whole_set, record=record).run()


__all__ = ["MAX_WAIT_S", "Replay", "TapWait", "recording_config", "replay"]
