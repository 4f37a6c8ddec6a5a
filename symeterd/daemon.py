"""Composition root: builds every component from the config and wires them (DESIGN §3).

One asyncio loop owns all I/O (drivers, the dashboard's uvicorn, periodic storage). Two
worker threads run the numeric stages: localization (IMU + GNSS -> poses) and mapping
(scans + poses -> grid -> compaction -> volume). Between them, bounded queues that drop
their oldest item when full and count it, so a slow stage never blocks a driver. The
mapping worker publishes immutable snapshots that the API, the 3D view and the store read.
The session rules (start/stop, operator inputs, alerts, figures) are the
:class:`~symeterd.session.SessionController`'s; the daemon hands it what it needs.

Seams for tests and benches: ``add_event_listener``, ``add_snapshot_listener``, ``record_event``,
``publish``, ``flush_events``, ``check_queues``, ``wait_for_stop_request``, ``session``,
``event_log``, ``store_thread``, ``workers``, ``tasks``.
"""

from __future__ import annotations

import asyncio
import collections
import logging
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any, Callable

from . import fleet, geo
from .button import Button
from .config import Config
from .drivers.gnss import GnssDriver
from .drivers.hokuyo import HokuyoDriver
from .drivers.xsens import XsensDriver
from .eventlog import EventListener, EventLog
from .memory import Releaser
from .messages import Event, GnssFix, ImuSample, LidarScan, MapSnapshot, Pose, RawBytes, RtcmChunk, Severity
from .pipeline.localization import make_localizer
from .pipeline.calibration_drive import CalibrationDrive
from .pipeline.mapper import Mapper
from .pipeline.mount_gate import SelftestFeed
from .pipeline.volume import FloorModel
from .preflight import bind_web_socket, check_data_dir, open_recorder, open_store
from .sdnotify import Notifier
from .resume import Checkpointer, DaemonMapping, MapperCall
from .session import SessionController
from .status import daemon_status
from .store.db import Store
from .timebase import Clock, MonotonicClock
from .workers import DropOldestQueue, QueueOverflowWatch, StoreThread, Worker, every, supervise

log = logging.getLogger("symeterd")

# the source tree's web/ (make setup's editable install), else the installed copy (pyproject data-files)
WEB_DIR = next((d for d in (Path(__file__).resolve().parent.parent / "web", Path(sys.prefix, "share", "symeter", "web"))
                if d.is_dir()), Path(__file__).resolve().parent.parent / "web")

SnapshotListener = Callable[[MapSnapshot], None]


class Daemon:
    """The appliance. ``await run()`` until ``request_stop()`` (or a signal)."""

    def __init__(self, cfg: Config, clock: Clock | None = None, *, serve_ui: bool = True,
                 install_signals: bool = True, db_path: str | Path | None = None):
        self.cfg = cfg
        self.clock = clock or MonotonicClock()
        self.serve_ui = serve_ui
        self.install_signals = install_signals
        self.db_path = Path(db_path) if db_path else Path(cfg.daemon.data_dir) / "symeter.sqlite"
        self.grid = geo.SiloGrid.from_config(cfg.silo)

        self.loc_queue = DropOldestQueue(cfg.daemon.queue_size, "localization")
        self.map_queue = DropOldestQueue(cfg.daemon.queue_size, "mapping")
        self.localizer = make_localizer(cfg)
        self.recorder = open_recorder(cfg)  # daemon.record
        self.mapper = Mapper(cfg)
        self._selftests = SelftestFeed(lambda: self.localizer.status().get("selftests", []))  # -> the mount gate
        self.calibration_drive = CalibrationDrive(cfg.mounts, cfg.localization, imu_rate_hz=cfg.imu.rate_hz)  # commissioning

        self.lidars = {name: HokuyoDriver(lcfg, self.clock, self._emit, name=name) for name, lcfg, _ in cfg.lidars()}
        self.lidar = self.lidars["lidar"]
        self.imu = XsensDriver(cfg.imu, self.clock, self._emit, name="imu")
        self.gnss = GnssDriver(cfg.gnss, self.clock, self._emit, name="gnss")
        self.rtcm_relay = self._build_rtcm_relay()

        self.counts = collections.Counter()
        self.event_log = EventLog(self.clock, self.counts, session_id=lambda: self.session.id)
        self.events = self.event_log.recent  # the last events, oldest first
        self._snapshot: MapSnapshot | None = None
        self._snapshot_lock = threading.Lock()
        self._snapshot_listeners: list[SnapshotListener] = []
        self.store: Store | None = None
        self.store_thread = StoreThread()
        self.mapping = DaemonMapping(self)
        self.session = SessionController(
            cfg, self.clock, self.grid, self.mapping, event=self.event, store_call=self.store_thread.call,
            sensor_status=self.sensor_status, counts=self.counts,
            tilt_settled=lambda: self.localizer.tilt_settled() if hasattr(self.localizer, "tilt_settled") else None,
            localization_ok=lambda: self.localizer.status().get("ok"), mount_gate=lambda: self.mapper.gate.status())
        self.button = Button(cfg.button, self.clock, self.event, start=self.session.start, stop=self.session.stop,
                             running=lambda: self.session.id is not None)  # [button]: the cab's push button
        self.checkpointer = self.session.checkpoints = Checkpointer(cfg, self.clock, self.session, self.mapping,
                                                                    self.store_thread.call)
        s = self.session  # the dashboard's operator actions (api.DashboardState) are the session's
        self.start_session, self.stop_session, self.add_load, self.set_inputs = s.start, s.stop, s.add_load, s.set_inputs
        self.list_loads, self.correct_load, self.delete_load = s.list_loads, s.correct_load, s.delete_load
        self.ack_alert, self.map_extras, self.set_driver = s.ack_alert, s.map_extras, s.set_driver
        self.set_settings = s.set_settings  # the tablet's settings (symeterd/settings.py)
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop = asyncio.Event()
        self.tasks: list[asyncio.Task] = []  # named: drivers' supervisors, periodic tasks, web
        self.workers: list[Worker] = []  # localization, mapping (once started)
        self._last_publish_wall, self._last_publish_ns = 0.0, 0
        self._overflow = QueueOverflowWatch([self.loc_queue, self.map_queue], self.clock, self.event)
        self.notifier = Notifier()
        self.memory = Releaser()  # freed memory back to the system once a minute (memory.py)
        self.view3d = self.web_server = self._web_socket = None
        self.started = asyncio.Event()
        if self.recorder is not None:
            self.recorder.attach(self)  # events, poses and map layers

    def _build_rtcm_relay(self):
        """Corrections for the receiver, from the source the config names (or none)."""
        from .drivers.ntrip import NtripClient
        from .drivers.rtcm import RtcmRelay, SerialRtcmSource

        source = self.cfg.gnss.rtcm_source
        if source == "none":
            return None
        src = (NtripClient(self.cfg.ntrip, self.clock, self.gnss.last_gga) if source == "ntrip"
               else SerialRtcmSource(self.cfg.gnss, self.clock))
        return RtcmRelay(self.gnss, self.clock, self._emit, sources=[src])

    # -------------------------------------------------------------- seams for tests and benches

    def add_event_listener(self, listener: EventListener) -> None:
        """``listener(event)`` for every event recorded from now on (on the loop thread)."""
        self.event_log.add_listener(listener)

    def add_snapshot_listener(self, listener: SnapshotListener) -> None:
        """``listener(snapshot)`` after every publish, on the publishing thread (the mapping
        worker's, or the one :meth:`drain` uses); it must be quick."""
        self._snapshot_listeners.append(listener)

    # -------------------------------------------------------------- message routing (loop thread)

    def _emit(self, msg: Any) -> None:
        if self.recorder is not None:
            self._record(msg)
        if isinstance(msg, RawBytes):
            return
        if isinstance(msg, LidarScan):
            self.counts["scans"] += 1
            self.map_queue.put(msg)
        elif isinstance(msg, ImuSample):
            self.counts["imu_samples"] += 1
            self.loc_queue.put(msg)
        elif isinstance(msg, GnssFix):
            self.counts["gnss_fixes"] += 1
            self.loc_queue.put(msg)
        elif isinstance(msg, Event):
            self.record_event(msg)
        elif isinstance(msg, RtcmChunk):
            self.counts["rtcm_frames"] += 1
        else:
            self.counts["other_messages"] += 1

    def _record(self, msg: Any) -> None:
        # runs inside the drivers' emit path: a recorder failure must never reach a driver
        try:
            self.recorder.add(msg)
        except Exception as exc:
            self.counts["recorder_errors"] += 1
            rec, self.recorder = self.recorder, None
            self.event("recorder", "recorder_failed", Severity.ERROR,
                       f"Recording to {rec.path} failed ({exc}); recording is off, measuring goes on.",
                       path=str(rec.path))

    def record_event(self, ev: Event) -> None:
        """Keep, log, store (at the next flush) and hand to the listeners an event (loop thread)."""
        self.event_log.record(ev)

    def event(self, source: str, kind: str, severity: Severity, message: str, **data: Any) -> None:
        self.record_event(Event(self.clock.now_ns(), source, kind, severity, message, data))

    def _event_from_thread(self, ev: Event) -> None:
        loop = self._loop
        if loop is not None and not loop.is_closed():
            loop.call_soon_threadsafe(self.record_event, ev)

    # -------------------------------------------------------------- worker bodies (worker threads)

    def _handle_localization(self, msg: Any) -> None:
        if isinstance(msg, MapperCall):  # a silo switch: the new filter, in order with the data
            return msg.fn()
        outs = self.localizer.update(msg)
        self.calibration_drive.update(msg)  # the commissioning page's drive (docs/commissioning.md)
        for out in outs:
            if isinstance(out, Pose):
                self.map_queue.put(out)
                if (rec := self.recorder) is not None:  # (the loop may drop a failed one meanwhile)
                    rec.add_pose(out)
            elif isinstance(out, Event):
                self._event_from_thread(out)
        if (checks := self._selftests.poll(msg, outs)) is not None:
            self.map_queue.put(checks)  # in order with the poses

    def _handle_mapping(self, msg: Any) -> None:
        if (rec := self.recorder) is not None:
            rec.add_mapping_step(msg)  # the order the mapper took its inputs in (replay keeps it)
        if isinstance(msg, MapperCall):
            msg.fn()
        else:
            for ev in self.mapper.update(msg) or ():
                self._event_from_thread(ev)
        # at publish_hz of wall and of data time: a run slower than its data (a loaded machine,
        # a headless demo) spends no more on snapshots per second of data than a live one
        period_s, data_s = 1.0 / self.cfg.daemon.publish_hz, (self.mapper._newest_ns - self._last_publish_ns) * 1e-9
        if time.monotonic() - self._last_publish_wall >= period_s and not 0 <= data_s < period_s:
            self.publish()

    def _end_of_data(self) -> None:
        """(The mapping worker's) the data ended: :meth:`Mapper.end_of_data`, its events stored."""
        for ev in self.mapper.end_of_data():
            self._event_from_thread(ev)

    def publish(self) -> None:
        """Publish the mapper's snapshot now (the mapping worker does, at ``daemon.publish_hz``)."""
        snap = self.mapper.snapshot()
        with self._snapshot_lock:
            self._snapshot = snap
        self._last_publish_wall, self._last_publish_ns = time.monotonic(), snap.t_ns
        for listener in self._snapshot_listeners:
            listener(snap)

    def _worker_error(self, source: str) -> Callable[[str], None]:
        def report(text: str) -> None:
            self._event_from_thread(Event(self.clock.now_ns(), source, "stage_error", Severity.ERROR,
                                          f"{source} stage error ({text}); the item was skipped", {}))
        return report

    # -------------------------------------------------------------- state for the dashboard (api.DashboardState)

    def map_snapshot(self) -> MapSnapshot | None:
        with self._snapshot_lock:
            return self._snapshot

    def sensor_status(self) -> dict[str, dict]:
        """Each sensor's status by name: the lidars, "imu", "gnss"."""
        return {**{name: d.status() for name, d in self.lidars.items()},
                "imu": self.imu.status(), "gnss": self.gnss.status()}

    def status(self) -> dict:
        return daemon_status(self)

    # -------------------------------------------------------------- pipeline flow control

    def pipeline_backlog(self) -> int:
        """Items queued for the workers and not yet processed (the simulator throttles on it)."""
        return self.loc_queue.unfinished + self.map_queue.unfinished

    async def drain(self, timeout_s: float = 30.0) -> None:
        """Wait (wall time) until the workers have processed everything queued (and the scans held for a
        start-up mount check still deciding are fused: the data ended), then publish."""
        deadline = time.monotonic() + timeout_s
        while self.pipeline_backlog() > 0 and time.monotonic() < deadline:
            await asyncio.sleep(0.005)
        # the data ended: scans held for a start-up mount check still deciding are fused, unverified
        # (a mapping step of its own, in order with the data: a recording keeps it, a replay repeats it)
        self.map_queue.put(MapperCall(self._end_of_data))
        while self.pipeline_backlog() > 0 and time.monotonic() < deadline:
            await asyncio.sleep(0.005)
        # the mapping worker may be mid-item; one more publish after it settles is enough
        await asyncio.to_thread(self.publish)

    # -------------------------------------------------------------- periodic tasks

    async def flush_events(self) -> None:
        """Store the events not stored yet (every second, and at shutdown; a full disk keeps them)."""
        if self.store is not None and not self.session.storage.full:
            store = self.store
            await self.event_log.flush(lambda rows: self.store_thread.call(store.add_stamped_events, rows))

    def _update_view3d(self) -> None:
        snap = self.map_snapshot()
        if self.view3d is not None and snap is not None:
            self.view3d.update(snap)  # cheap: viser's own thread redraws

    def check_queues(self) -> None:
        """A rate-limited ``queue_overflow`` event for each queue that dropped items."""
        self._overflow.check()

    def _watchdog(self) -> None:
        # only ping while the workers are alive: a hung pipeline should get us restarted
        if all(w.is_alive() for w in self.workers):
            self.notifier.watchdog()

    # -------------------------------------------------------------- lifecycle

    def request_stop(self) -> None:
        self._stop.set()

    async def wait_for_stop_request(self) -> None:
        """Return once :meth:`request_stop` (or SIGTERM/SIGINT) asked the daemon to stop."""
        await self._stop.wait()

    def _preflight(self) -> None:
        check_data_dir(self.cfg.source, self.db_path.parent)
        if self.serve_ui:
            self._web_socket = bind_web_socket(self.cfg.source, self.cfg.web)

    async def start(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        try:
            self._preflight()
            self.store = await self.store_thread.call(open_store, self.cfg.source, self.db_path)
        except Exception:
            self.store_thread.close(wait=False)
            raise
        await self.session.open(self.store)
        self.workers = [
            Worker("localization", self.loc_queue, self._handle_localization, self._worker_error("localization")),
            Worker("mapping", self.map_queue, self._handle_mapping, self._worker_error("mapping")),
        ]
        for w in self.workers:
            w.start()
        spawn = asyncio.get_running_loop().create_task
        clock, ev = self.clock, self.event
        drivers = {**self.lidars, "imu": self.imu, "gnss": self.gnss}
        if self.rtcm_relay is not None:
            drivers["rtcm"] = self.rtcm_relay
        if self.button.enabled:
            drivers["button"] = self.button
        self.tasks += [spawn(supervise(name, d.run, clock, ev), name=name) for name, d in drivers.items()]
        self.tasks += [
            spawn(every(self.cfg.daemon.snapshot_interval_s, self.session.store_snapshot, clock, ev), name="snapshots"),
            spawn(every(self.cfg.daemon.checkpoint_s, self.checkpointer.checkpoint, clock, ev), name="checkpoints"),
            spawn(every(1.0, self.session.store_timeseries, clock, ev), name="timeseries"),
            spawn(every(1.0, self.flush_events, clock, ev), name="events"),
            spawn(every(1.0, self.check_queues, clock, ev), name="queues"),
            spawn(every(1.0, self.session.storage.check, clock, ev), name="storage"),
            spawn(every(60.0, lambda: asyncio.to_thread(self.memory.release), clock, ev, wall=True), name="memory"),
        ]
        self.tasks += fleet.daemon_tasks(self)  # [fleet]: the map shared with the silo's other tractors (docs/fleet.md)
        if self.notifier.watchdog_interval_s:
            self.tasks.append(spawn(every(self.notifier.watchdog_interval_s, self._watchdog, clock, ev, wall=True)))
        if self.serve_ui:
            await self._start_ui()
        if self.install_signals:
            loop = asyncio.get_running_loop()
            for sig in (signal.SIGTERM, signal.SIGINT):
                loop.add_signal_handler(sig, self.request_stop)
        self.notifier.ready(f"serving {self.cfg.silo.name}")
        self.event("daemon", "started", Severity.INFO, "Symeter started.")
        self.started.set()

    async def _start_ui(self) -> None:
        from .api import create_app, embedded_server, tls_options

        if self.cfg.web.view3d:
            from .view3d import View3D

            try:
                self.view3d = View3D(self.cfg.web.view3d_host, self.cfg.web.view3d_port, proxied=True)
                await asyncio.to_thread(self.view3d.start)
                if self.view3d.port != self.cfg.web.view3d_port:
                    self.event("view3d", "port_moved", Severity.WARNING,
                               f"web.view3d_port {self.cfg.web.view3d_port} is taken; the 3D view serves on "
                               f"port {self.view3d.port} instead.", port=self.view3d.port)
                self.tasks.append(asyncio.get_running_loop().create_task(
                    every(1.0, self._update_view3d, self.clock, self.event, wall=True), name="view3d"))
            except OSError as exc:
                self.view3d = None
                self.event("view3d", "unavailable", Severity.WARNING,
                           f"3D view could not start on port {self.cfg.web.view3d_port} ({exc}).")
        from .pairing import TabletStore

        # every published snapshot goes to the tablets: a map update is its changed tiles only
        app = create_app(self, WEB_DIR, ws_hz=self.cfg.web.ws_hz, map_hz=self.cfg.daemon.publish_hz, web=self.cfg.web,
                         tablets=TabletStore.in_data_dir(self.db_path.parent))
        self.web_server = embedded_server(app, self.cfg.web.host, self.cfg.web.port, **tls_options(self.cfg.web))
        sockets = [self._web_socket] if self._web_socket is not None else None
        self.tasks.append(asyncio.get_running_loop().create_task(self.web_server.serve(sockets=sockets), name="web"))

    async def _step(self, what: str, fn: Callable, *args: Any) -> None:
        """One shutdown step; a failure is logged and the next steps still run."""
        try:
            result = fn(*args)
            if asyncio.iscoroutine(result):
                await result
        except Exception:
            self.counts["shutdown_errors"] += 1
            log.exception("shutdown: %s failed", what)

    async def _cancel_tasks(self) -> None:
        for t in self.tasks:
            t.cancel()
        await asyncio.gather(*self.tasks, return_exceptions=True)
        self.tasks.clear()

    async def _stop_workers(self) -> None:
        for w in self.workers:
            w.stop()
        for w in self.workers:
            await asyncio.to_thread(w.join, 2.0)

    async def shutdown(self) -> None:
        self.notifier.stopping()
        if self.web_server is not None:
            self.web_server.should_exit = True
        await self._step("closing the session", self.session.stop, "shutdown")  # with its results
        await self._step("writing kept records", self.session.storage.check)  # if space came back
        await self._step("storing events", self.flush_events)
        await self._step("stopping tasks", self._cancel_tasks)
        await self._step("stopping workers", self._stop_workers)
        if self.view3d is not None:
            await self._step("stopping the 3D view", asyncio.to_thread, self.view3d.stop)
        if self.recorder is not None:
            await self._step("closing the recording", asyncio.to_thread, self.recorder.close)
        if self.store is not None:
            await self._step("closing the store", self.store_thread.call, self.store.close)
        self.store_thread.close()

    async def run(self) -> None:
        await self.start()
        try:
            await self.wait_for_stop_request()
        finally:
            await self.shutdown()
