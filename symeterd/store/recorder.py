"""The recorder: every byte to and from each device, and the decoded stream, in one MCAP file.

MCAP (the ``mcap`` package) with zstd-compressed chunks; channels and schemas in
:mod:`symeterd.store.mcap_schemas` and docs/recording.md. ``add`` is called on the daemon's
loop thread (raw bytes, scans, IMU samples, fixes, events) and by the mapping worker's
snapshot listener (poses, map layers): it only appends the message to a buffer under a lock;
every ``FLUSH_EVERY`` messages the buffer goes to a writer thread that encodes, compresses and
writes it, so a slow or full disk never blocks a driver. A chunk is written (and the file
flushed) once ``CHUNK_BYTES`` of messages are in it: a power cut loses at most the chunk being
filled, and the file still opens (:func:`symeterd.store.mcap_read.messages` reads up to the cut).

A long run is split into numbered **parts** (:func:`part_path`: ``drive-<time>.mcap``, then
``drive-<time>.p001.mcap`` ...): every ``part_s`` of data time (``daemon.record_part_s``) or
``PART_MAX_BYTES``, between two batches, the writer finishes the file (summary, chunk index) and
starts the next one with the same metadata. The ``mcap`` writer keeps one index entry per chunk
in memory until it finishes a file (≈ 1.6 MB per recorded hour), so a part bounds that memory; it
also lets retention free space a part at a time. Read back in order the parts are the run's one
stream (:func:`symeterd.store.mcap_read.open_recording`).

A write error (disk full), or free space below ``min_free_bytes`` (``daemon.min_free_mb``, the
StorageGuard's floor), is kept and raised by the next ``add``/``close`` as
:class:`RecorderError`, and the file is closed at once (a deleted recording held open would
keep its space); batches that find the writer's bounded queue full are dropped and counted in
``dropped``. A file is never overwritten: names carry the local time and, when that name
exists (a board without RTC, DST fall-back), a suffix.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import queue
import shutil
import threading
import time
from pathlib import Path
from typing import Any

from mcap.writer import CompressionType, Writer

from ..messages import Event, GnssFix, ImuSample, LidarScan, Pose, RawBytes
from . import mcap_schemas as ms
from .mcap_parts import part_path

FLUSH_EVERY = 400  # messages per batch handed to the writer (~1 s of a session: ~350 messages/s)
MAX_PENDING_BATCHES = 64  # batches waiting for the disk; beyond that they are dropped and counted
CHUNK_BYTES = 1 << 20  # uncompressed bytes per chunk: ~4 s of a session (280 kB/s), what a power cut can lose
MAP_EVERY_NS = 60_000_000_000  # a map layer on /map/height every 60 s of data time (~0.7 MB each before zstd)
POSE_HZ = 20  # poses on /pose and /tf per second (enough to follow the tractor in Foxglove)
SCAN_HZ = 10  # decoded scans on /<lidar>/scan per second and lidar (viewing, calibration); every scan is in /raw
PROFILE = "symeter"
PART_S = 600.0  # data seconds per part (daemon.record_part_s): ~100 chunks, the writer's index bounded
PART_MAX_BYTES = 256 << 20  # a part is finished at this size whatever its duration (a faster data rate)
class RecorderError(OSError):
    """The recording could not be written (e.g. disk full); the recorder is unusable."""


class Recorder:
    def __init__(self, path: str | Path, *, min_free_bytes: int = 0, exclusive: bool = False,
                 metadata: dict[str, dict[str, str]] | None = None, part_s: float = PART_S,
                 part_max_bytes: int = PART_MAX_BYTES, live=None):
        self.path = Path(path)  # the part being written
        self.live = live  # a LiveView (store/live_view.py): the decoded channels served as they are written
        self.first_path = self.path
        self.parts = [self.path]  # every part so far, in order
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.min_free_bytes = min_free_bytes
        self.part_ns = int(part_s * 1e9)
        self.part_max_bytes = int(part_max_bytes)
        self._metadata = dict(metadata or {})
        # exclusive (in_dir): FileExistsError rather than overwrite an earlier recording
        self._exclusive = exclusive
        self._open_part(self.path)
        self._lock = threading.Lock()
        self._buf: list[tuple] = []
        self._seq = itertools.count()
        self._last_map_ns = -MAP_EVERY_NS
        self._last_pose_ns = -1
        self._step_t = 0
        self._last_scan_ns: dict[str, int] = {}
        self.count = 0
        self.dropped = 0  # messages whose batch found the writer queue full
        self.bytes_raw = 0  # device bytes recorded (rx + tx)
        self.error: BaseException | None = None
        self._q: queue.Queue = queue.Queue(maxsize=MAX_PENDING_BATCHES)
        self._writer = threading.Thread(target=self._write_loop, name="recorder", daemon=True)
        self._writer.start()

    def _open_part(self, path: Path) -> None:
        self._f = open(path, "xb" if self._exclusive else "wb")
        self._w = Writer(self._f, chunk_size=CHUNK_BYTES, compression=CompressionType.ZSTD)
        self._w.start(profile=PROFILE, library="symeterd")
        for name, data in self._metadata.items():  # every part carries the run's config
            self._w.add_metadata(name, data)
        self._channels: dict[str, int] = {}  # a part registers its channels and schemas anew
        self._schemas: dict[str, int] = {}
        self._part_t0: int | None = None

    def _roll(self) -> None:
        """Finish this part (summary, chunk index: the writer's memory is freed) and start the next."""
        self._w.finish()
        self._f.close()
        nxt = part_path(self.first_path, len(self.parts))
        self._open_part(nxt)
        self.parts.append(nxt)
        self.path = nxt

    def _part_due(self) -> bool:
        if self._part_t0 is None:
            return False
        return self._step_t - self._part_t0 >= self.part_ns or self._f.tell() >= self.part_max_bytes

    @classmethod
    def in_dir(cls, directory: str | Path, *, min_free_bytes: int = 0, prefix: str = "drive",
               metadata: dict[str, dict[str, str]] | None = None, part_s: float = PART_S, live=None) -> "Recorder":
        """A new recording ``<prefix>-<local time>[-n].mcap`` (its later parts ``….pNNN.mcap``) in
        ``directory``; a name whose parts are still there from an earlier run is not reused."""
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        stem = time.strftime(f"{prefix}-%Y%m%d-%H%M%S")
        for n in itertools.count():
            first = directory / f"{stem}{f'-{n}' if n else ''}.mcap"
            if part_path(first, 1).exists():  # its first part pruned, its others kept
                continue
            try:
                return cls(first, min_free_bytes=min_free_bytes, exclusive=True, metadata=metadata, part_s=part_s,
                           live=live)
            except FileExistsError:
                continue

    # -------------------------------------------------------------- producers (any thread)

    def attach(self, daemon) -> None:
        """Record the daemon's clock at its start (replay starts there), its events and, from its
        snapshots, the map layer."""
        self._put(("json", daemon.clock.now_ns(), ("/daemon", {"start_ns": daemon.clock.now_ns(),
                                                                "silo": daemon.cfg.silo.name})))
        daemon.add_event_listener(self._on_event)
        daemon.add_snapshot_listener(self._on_snapshot)

    def add_pose(self, pose: Pose) -> None:
        """A pose of the localization worker (its thread); at most POSE_HZ of them are kept. Never
        raises: a failed recording is reported by the loop's next add()."""
        t = int(pose.t_ns)
        if self.error is None and t - self._last_pose_ns >= 1_000_000_000 // POSE_HZ:
            self._last_pose_ns = t
            self._put(("pose", t, pose))

    def _on_event(self, ev: Event) -> None:
        if self.error is None:  # else the loop's next add() reports it
            self._put(("Event", ev.t_ns, ev))

    def add_mapping_step(self, msg: Any) -> None:
        """One input of the mapping worker, in the order it took them (its thread): the replay
        gives the mapper the same sequence whatever the threads' timing (``/pipeline/mapping``)."""
        key = mapping_key(msg)
        if self.error is None and key != ["c", "publish"]:  # a replay's publish: its snapshot says so
            self._put(("step", 0, key))

    def _on_snapshot(self, snap) -> None:
        if self.error is not None:
            return
        self._put(("step", 0, PUBLISH))  # a publish between two inputs: the map's state is read there
        if snap.t_ns > 0 and snap.t_ns - self._last_map_ns >= MAP_EVERY_NS:
            self._last_map_ns = snap.t_ns
            self._put(("map", int(snap.t_ns), snap))

    def add_json(self, topic: str, t_ns: int, payload: dict) -> None:
        """A JSON message on a channel of its own (the simulator's truth, operator inputs)."""
        self._check()
        self._put(("json", int(t_ns), (topic, payload)))

    def add(self, msg: Any) -> None:
        self._check()
        if isinstance(msg, RawBytes):
            self.bytes_raw += len(msg.data)
            self._put(("raw", msg.t_ns, msg))
        elif isinstance(msg, LidarScan):
            last = self._last_scan_ns.get(msg.lidar, -1 << 62)
            if msg.t_ns - last >= 1_000_000_000 // SCAN_HZ - 1_000_000:  # 1 ms slack: a 40 Hz lidar keeps every 4th
                self._last_scan_ns[msg.lidar] = msg.t_ns
                self._put(("LidarScan", msg.t_ns, msg))
        elif isinstance(msg, (ImuSample, GnssFix)):  # events come from the event log's listener
            self._put((type(msg).__name__, msg.t_ns, msg))

    def _put(self, item: tuple) -> None:
        with self._lock:
            self._buf.append(item)
            self.count += 1
            full = len(self._buf) >= FLUSH_EVERY
        if full:
            self.flush()

    def flush(self) -> None:
        with self._lock:
            batch, self._buf = self._buf, []
        if batch:
            try:
                self._q.put_nowait(batch)
            except queue.Full:
                self.dropped += len(batch)

    def _check(self) -> None:
        if self.error is not None:
            raise RecorderError(f"recording {self.path} failed: {self.error}") from self.error

    # -------------------------------------------------------------- the writer thread

    def _channel(self, topic: str) -> int:
        cid = self._channels.get(topic)
        if cid is None:
            if topic.startswith("/raw/"):
                cid = self._w.register_channel(topic, ms.RAW_ENCODING, 0)
            else:
                schema = ms.TOPICS.get(topic, "symeter.Json")
                sid = self._schemas.get(schema)
                if sid is None:
                    body = ms.SCHEMAS.get(schema, {"type": "object"})
                    sid = self._schemas[schema] = self._w.register_schema(schema, "jsonschema", json.dumps(body).encode())
                cid = self._w.register_channel(topic, ms.JSON, sid)
            self._channels[topic] = cid
        return cid

    def _emit(self, topic: str, t_ns: int, data: bytes) -> None:
        self._w.add_message(self._channel(topic), log_time=t_ns, data=data, publish_time=t_ns,
                            sequence=next(self._seq) & 0xFFFFFFFF)
        if self.live is not None:
            self.live.emit(topic, t_ns, data)

    def _encode(self, kind: str, t_ns: int, m: Any) -> None:
        if kind != "step":
            self._step_t = max(self._step_t, t_ns)  # a step is logged at the newest time written before it
            if self._part_t0 is None:
                self._part_t0 = self._step_t
        if kind == "raw":
            self._emit(ms.raw_topic(m.device, m.direction), t_ns,
                       m.data if m.direction in ("rx", "tx") else json.dumps({"event": m.direction}).encode())
        elif kind == "ImuSample":
            self._emit("/imu", t_ns, ms.encode_imu(m))
        elif kind == "GnssFix":
            self._emit("/gnss", t_ns, ms.encode_fix(m))
            self._emit("/gnss/fix", t_ns, ms.encode_location(m))
        elif kind == "LidarScan":
            self._emit(f"/{m.lidar}/scan", t_ns, ms.encode_scan(m))
        elif kind == "Event":
            self._emit("/events", t_ns, ms.encode_event(m))
        elif kind == "pose":
            pose, tf = ms.encode_pose(m)
            self._emit("/pose", t_ns, pose)
            self._emit("/tf", t_ns, tf)
        elif kind == "map":
            self._emit("/map/height", t_ns, ms.encode_grid(m))
        elif kind == "step":
            self._emit("/pipeline/mapping", self._step_t, json.dumps(m, separators=(",", ":")).encode())
        elif kind == "json":
            topic, payload = m
            self._emit(topic, t_ns, json.dumps(payload, separators=(",", ":"), default=str).encode())

    def _write_loop(self) -> None:
        while True:
            batch = self._q.get()
            if batch is None:
                return
            if self.error is not None:
                continue  # after a failure nothing more is written; drain until closed
            try:
                free = shutil.disk_usage(self.path.parent).free
                if free < self.min_free_bytes:
                    raise OSError(f"{free / 1e6:.0f} MB free, below the floor of {self.min_free_bytes / 1e6:.0f} MB")
                for kind, t_ns, m in batch:
                    self._encode(kind, t_ns, m)
                self._f.flush()  # every chunk written so far reaches the OS
                if self._part_due():
                    self._roll()
            except Exception as exc:  # ENOSPC, EIO, ...: reported by the next add()
                self._release()  # now: freeing space must free this recording's too
                self.error = exc  # published after the release: whoever sees the error finds the file closed

    def close(self) -> None:
        """Write what is buffered, the summary, and close the file (blocks until written)."""
        self.flush()
        self._q.put(None)
        self._writer.join()
        if self.error is None:
            try:
                self._w.finish()
                self._f.close()
            except Exception as exc:
                self.error = exc
        self._release()
        self._check()

    def _release(self) -> None:
        if self.live is not None:
            self.live.stop()
        try:
            self._f.close()  # on a full disk the last chunk fails to write; the descriptor is freed all the same
        except Exception:
            pass


PUBLISH = ["P"]


def mapping_key(msg: Any) -> list:
    """What identifies an input of a worker across runs: a scan by lidar and sequence number, an
    IMU sample by its counter and time, a pose or a fix by its time, the mount checks' results
    by their source and time, a call by its name."""
    if isinstance(msg, LidarScan):
        return ["s", msg.lidar, int(msg.seq)]
    if isinstance(msg, Pose):
        return ["p", int(msg.t_ns)]
    if isinstance(msg, ImuSample):
        return ["i", int(msg.counter), int(msg.t_ns)]
    if isinstance(msg, GnssFix):
        return ["g", int(msg.t_ns)]
    if hasattr(msg, "results") and hasattr(msg, "source"):  # mount_gate.MountChecks: several may wait at once
        return ["m", str(msg.source), int(msg.t_ns)]
    fn = getattr(msg, "fn", None)
    return ["c", getattr(fn, "__name__", type(msg).__name__)]


def config_metadata(cfg) -> dict[str, str]:
    """The config a recording was made with, as MCAP metadata (replay's default config)."""
    d = dataclasses.asdict(cfg)
    source = d.pop("source", "")
    # [sim.true_mounts.NAME] as the file writes it (the dataclass keeps the given keys as pairs)
    d["sim"]["true_mounts"] = {name: dict(keys) for name, keys in cfg.sim.true_mounts.given}
    return {"config_json": json.dumps(d, default=float), "source": str(source)}


def read(path):
    """The decoded IMU samples, fixes and lidar scans of a recording, in time order
    (see :func:`symeterd.store.mcap_read.sensor_messages`)."""
    from .mcap_read import sensor_messages

    return sensor_messages(path)


__all__ = ["PART_S", "PUBLISH", "Recorder", "RecorderError", "config_metadata", "mapping_key", "read"]
