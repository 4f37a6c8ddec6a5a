"""The mapping stage: poses + scans -> elevation grid, passes, volume (DESIGN §3, §6).

Used by the mapping worker thread; knows nothing about threads or queues. Poses and scans
arrive interleaved and in any order relative to each other (separate queues upstream), so a
scan waits in a small buffer until the pose history covers its last beam; a scan whose last
beam is more than ``scan_timeout_s`` older than the newest time seen and still not coverable
is dropped and counted (GNSS outage, localization not ready, queue drops of poses).
"""

from __future__ import annotations

import collections
import dataclasses

import numpy as np

from .. import geo
from ..config import Config, MountConfig
from ..layers import BY_NAME, MapLayers, TiledLayer
from ..messages import Event, FixType, LidarScan, MapSnapshot, Pose, Severity
from . import state
from ._events import EventLimiter
from .compaction import CompactionState, PassCounter
from .elevation import TILE_CELLS, ElevationGrid
from .guidance import LaneGuide, pose_in_silo
from .mount_gate import GatedScans, MountChecks, MountGate
from .lidar_mount import LidarMountCheck
from .lidar_overlap import off_the_walls
from .pose_history import PoseHistory
from .scan_points import BodyMask, scans_to_points
from .tyre_contact import AXLES, ContactCalibration
from .volume import FloorModel, TiledVolume, gap_halo


COUNTERS = ("poses", "poses_low_fix", "poses_out_of_order", "scans", "scans_fused", "scans_dropped_no_pose",
            "scans_dropped_overflow", "scans_unknown_lidar", "points_fused", "points_outside_grid", "points_wall",
            "cells_relearnt", "scans_refused_pose", "points_dust", "points_body", "scans_fused_float", "scans_paused",
            "scans_held_dropped", "scans_held_fused_unverified", "contact_cells", "contact_cells_uncalibrated", "contact_samples")


def _readonly(a: np.ndarray) -> np.ndarray:
    a.flags.writeable = False
    return a


class Mapper:
    """Composition of PoseHistory, PassCounter, scan_to_points, ElevationGrid and TiledVolume.

    * ``min_fix``: poses with a worse GNSS solution are not used (a 2.5 m single-point pose
      would smear the map and invent passes); their scans time out and are counted.
    * ``scan_timeout_s``: how long a scan may wait for poses.
    * ``max_pending_scans``: bound of the wait buffer (oldest dropped first).

    Scans the pose history covers are converted to points in batches of
    ``convert_batch_scans`` (= ``mapping.grid_batch_scans``, the grid's batch) by
    :func:`scans_to_points`; :meth:`snapshot`, :meth:`flush` and the resets convert a partial
    batch. A scan's events (refused, dropped for a pose gap) come out of the update that
    completes its batch, or of the next update after a snapshot.
    """

    def __init__(
        self,
        cfg: Config,
        *,
        min_fix: FixType = FixType.RTK_FLOAT,
        scan_timeout_s: float = 1.0,
        max_pending_scans: int = 64,
        pose_capacity: int = 4096,
        max_pose_gap_s: float = 0.2,
    ):
        self.cfg = cfg
        self.grid = geo.SiloGrid.from_config(cfg.silo)
        self.min_fix = FixType(min_fix)
        self.scan_timeout_ns = int(scan_timeout_s * 1e9)
        self.poses = PoseHistory(pose_capacity, int(max_pose_gap_s * 1e9))
        mc = cfg.mapping
        self.elevation = ElevationGrid(
            self.grid, k_sigma=mc.k_sigma, confirm_scans=mc.confirm_scans, wall_margin_m=mc.wall_margin_m,
            wall_tol_m=mc.wall_tol_m, process_noise_m2_per_s=mc.process_noise_m2_per_s,
            batch_scans=mc.grid_batch_scans)
        self._gap_cells = int(round(mc.gap_fill_m / self.grid.cell_m))
        self.elevation.dirty_halo_cells = gap_halo(self._gap_cells)  # a change moves the gap filling that far
        self._volume = TiledVolume(self.grid, self._gap_cells, TILE_CELLS)  # recomputed on dirty tiles
        self._grid_seen = (0, 0, 0, 0)  # grid counters already added to self.counters
        self._float_t: collections.deque[int] = collections.deque(maxlen=1024)  # times of RTK-float poses
        self.body = BodyMask.from_config(mc)
        self.floor = FloorModel.plane(self.grid)
        self._floor32 = _readonly(self.floor.z.astype(np.float32))
        # lower surface of the session volume: max(surface at the session's start, floor), float32
        self._session_lower: np.ndarray | None = None
        self._session_volume = TiledVolume(self.grid, 0, TILE_CELLS)
        self._session_all_dirty = True
        self._pose_var_sum = 0.0  # Σ over fused scans of their mean vertical pose variance
        gl = cfg.mounts.gnss  # the pass counter re-bases the IMU heading on the course over ground
        self.passes = PassCounter(self.grid, cfg.tractor, gnss_lever_m=(gl.x_m, gl.y_m, gl.z_m),
                                  contacts=mc.tyre_contact)
        # the tyres' height offset against the lidar (fused only once learnt); None while tyre
        # contacts are off (its per-cell arrays are as large as a third of the grid's)
        self._contact_announced = [False, False]
        self.contact_cal = (ContactCalibration(self.grid, min_cells=mc.tyre_contact_calibration_cells,
                                               window_cells=mc.tyre_contact_window_cells, gate_m=mc.tyre_contact_gate_m)
                            if mc.tyre_contact else None)
        self.compaction = CompactionState(self.grid, cfg.compaction)
        self.guide = LaneGuide(self.grid, cfg.tractor, cfg.guidance, cfg.compaction.target_passes) if cfg.guidance.enabled else None
        g = self.grid  # the lidar mount checks (lidar_mount.py), one per fitted lidar
        self.mount_checks = {name: LidarMountCheck(m, cfg.tractor, name, floor_z=lambda en: g.floor_z(g.site_to_silo(en)[..., 0]),
                                                   inner=off_the_walls(g), walls=g)
                             for name, _, m in cfg.lidars()} if cfg.localization.selftests else {}
        # the layers of the last snapshot, and the pass tiles changed since (see snapshot())
        self._published: dict[str, TiledLayer] = {}
        self._passes_changed = np.ones(self.elevation.dirty_tiles.shape, dtype=bool)
        self._pending: collections.deque[LidarScan] = collections.deque(maxlen=max_pending_scans)
        # scans the history covers, converted to points together (one numpy pass per batch, as
        # the grid fuses them: the per-call overhead dominates a single scan's conversion)
        self._ready: list[LidarScan] = []
        self.convert_batch_scans = mc.grid_batch_scans
        self._late_events: list[Event] = []  # events of a batch converted by snapshot()/reset_*()
        self._ev = EventLimiter("pipeline")
        # a failed mount check pauses the fusion into the map (mount_gate.py)
        self.gate = MountGate(cfg.localization.selftest_pending_warn_s,
                              hold=("gravity", "heading") if mc.hold_scans_until_checked else ())
        self._seq = 0
        self._newest_ns = 0
        self.counters: dict[str, int] = dict.fromkeys(COUNTERS, 0)
        self.gated = GatedScans(self.gate, self.counters, lidars=len(list(cfg.lidars())))  # the scans the gate pauses or holds

    def set_targets(self, target_passes: int, max_layer_m: float) -> None:
        """The session's target passes and layer limit as set on the tablet (symeterd/settings.py):
        the advice, the figures (packed %), the alerts and the lane guide use them from the next
        snapshot on."""
        self.compaction.set_targets(target_passes, max_layer_m)
        if self.guide is not None:
            self.guide.target = int(target_passes)

    def set_floor(self, floor: FloorModel) -> None:
        """The floor the volume is measured from (a stored empty-silo survey, or the plane)."""
        self.floor = floor
        self._floor32 = _readonly(floor.z.astype(np.float32))
        self.elevation.dirty_tiles[:] = True  # every tile's volume changes with the floor
        if self._session_lower is not None:
            self._set_session_lower()

    def flush(self) -> list[Event]:
        """Convert and queue the ready scans now (else done per ``convert_batch_scans`` and by
        :meth:`snapshot`); returns their events and any left from an earlier snapshot."""
        self._convert(self._late_events)
        out, self._late_events = self._late_events, []
        return out

    def end_of_data(self) -> list[Event]:
        """The data ended (the demo's or a replay's end, before a session stops): scans still held
        for a start-up check that has not failed are fused, counted and said (mount_gate.py)."""
        out, self._late_events = self._late_events, []
        self._convert(out)
        held = self.gated.release_at_end()
        for scan, pts in held:
            self._fuse(scan, pts, out)
        if held:
            waiting = ", ".join(c["title"] for c in self.gate.status()["holding_for"])
            self._ev.make(int(held[-1][0].t_ns), "scans_fused_unverified", Severity.WARNING,
                          f"The data ended before the mount check decided ({waiting}): {len(held)} held scans fused "
                          "unverified.", out, scans=len(held))
        return out

    def reset_map(self) -> None:
        """Forget the surface (an empty-silo survey starts from nothing)."""
        self._convert(self._late_events)
        self.gated.clear()  # scans from before the survey
        self.elevation.flush()
        self._sync_grid_counters()
        self.elevation.reset()
        if self.contact_cal is not None:
            self.contact_cal.reset()
        self._grid_seen = (0, 0, 0, 0)
        self.compaction.reset_layers()
        self._session_lower = None
        self._pose_var_sum = 0.0

    def reset_passes(self) -> None:
        """A new packing session: passes start from zero (the surface map and layers are kept)."""
        self.passes.reset()
        self._passes_changed[:] = True
        self.compaction.reset_session(self._newest_ns)
        self._convert(self._late_events)
        self._session_base_h = self.elevation.snapshot_arrays(("height_m",))["height_m"]
        self._set_session_lower()

    def _set_session_lower(self) -> None:
        b, f = self._session_base_h, self.floor.z
        self._session_lower = np.where(np.isfinite(b), np.maximum(b, f), f).astype(np.float32)
        self._session_all_dirty = True

    def update(self, msg: object) -> list[Event]:
        out, self._late_events = self._late_events, []
        if isinstance(msg, Pose):
            self._on_pose(msg, out)
        elif isinstance(msg, LidarScan):
            self._on_scan(msg, out)
        elif isinstance(msg, MountChecks):
            self.gate.update(msg.source, msg.results, msg.t_ns, out)
            for scan, pts in self.gated.release():
                self._fuse(scan, pts, out)
        return out

    # ------------------------------------------------------------------ inputs

    def _on_pose(self, pose: Pose, out: list) -> None:
        self._newest_ns = max(self._newest_ns, int(pose.t_ns))
        if pose.fix < self.min_fix:
            self.counters["poses_low_fix"] += 1
            return
        if not self.poses.add(pose):
            self.counters["poses_out_of_order"] += 1
            return
        self.counters["poses"] += 1
        self.gate.tick(int(pose.t_ns), out)
        if not self.gate.holding:  # a start-up check gave up holding (mount_gate.HOLD_MAX_S)
            for scan, pts in self.gated.release():
                self._fuse(scan, pts, out)
        for check in self.mount_checks.values():
            check.on_pose(pose)
        if pose.fix == FixType.RTK_FLOAT:
            self._float_t.append(int(pose.t_ns))
        self.passes.update(pose)
        if self.passes.last_new_cells.size:
            iu, iv = np.divmod(self.passes.last_new_cells, self.grid.nv)
            self._passes_changed[iu // TILE_CELLS, iv // TILE_CELLS] = True
        mc = self.cfg.mapping
        if self.passes.last_new_cells.size:  # a tyre sank these cells: let the next scans re-learn them
            self.elevation.disturb(self.passes.last_new_cells, mc.tyre_pass_var_m2)
        if mc.tyre_contact and self.passes.last_contact_cells.size and pose.fix >= FixType.RTK_FIXED \
                and not (self.gate.paused or self.gate.holding):
            up = float(pose.pos_std_m[2]) if np.isfinite(pose.pos_std_m[2]) else np.inf
            if up <= mc.max_pose_std_up_m:  # the rear tyres stand on the surface the pose says
                self._on_contacts(int(pose.t_ns), up, out)
        new = self.passes.last_new_cells
        self.compaction.on_pose(int(pose.t_ns), self.passes.last_moved, new,
                                seen_ns=self.elevation.last_seen_ns(new) if new.size else None)
        self._flush(out)

    def _on_contacts(self, t_ns: int, up_std_m: float, out: list) -> None:
        """The tyres' contact cells of this pose: awaiting the lidar for the offset's samples, and
        fused with the offset of their axle once it is learnt (tyre_contact.py)."""
        pc, mc, cal = self.passes, self.cfg.mapping, self.contact_cal
        cells, z, front = pc.last_contact_cells, pc.last_contact_z, pc.last_contact_front
        cal.on_contacts(cells, z, front, t_ns)
        off = cal.offsets(front)
        ok = np.isfinite(off)
        self.counters["contact_cells_uncalibrated"] += int(np.count_nonzero(~ok))
        if ok.any():
            var = up_std_m ** 2 + np.where(front[ok], mc.tyre_contact_front_std_m, mc.tyre_contact_std_m) ** 2
            self.counters["contact_cells"] += self.elevation.observe_contacts(cells[ok], z[ok] - off[ok], var, t_ns)

    def _announce_calibration(self, t_ns: int, out: list) -> None:
        for a, name in enumerate(AXLES):
            if not self._contact_announced[a] and self.contact_cal.offset(bool(a)) is not None:
                self._contact_announced[a] = True
                st = self.contact_cal.status()[name]
                self._ev.always(t_ns, f"tyre_contact_calibrated_{name}", Severity.INFO,
                                f"Tyre contacts ({name} axle) calibrated against the lidar: offset "
                                f"{st['offset_m'] * 1000:+.0f} mm (spread ±{st['spread_m'] * 1000:.0f} mm, "
                                f"{st['samples']} cells); the map now follows the sinking under them", out,
                                offset_m=st["offset_m"], spread_m=st["spread_m"], samples=st["samples"])

    def _on_scan(self, scan: LidarScan, out: list) -> None:
        self.counters["scans"] += 1
        t_last = self._t_last(scan)
        self._newest_ns = max(self._newest_ns, t_last)
        if len(self._pending) == self._pending.maxlen:
            self.counters["scans_dropped_overflow"] += 1
        self._pending.append(scan)
        self._flush(out)

    @staticmethod
    def _t_last(scan: LidarScan) -> int:
        return int(scan.t_ns + round(scan.beam_dt_ns * max(scan.n_beams - 1, 0)))

    def _mount(self, name: str) -> MountConfig | None:
        m = getattr(self.cfg.mounts, name, None)
        return m if isinstance(m, MountConfig) else None

    def _flush(self, out: list) -> None:
        latest = self.poses.latest_t_ns
        keep: list[LidarScan] = []
        while self._pending:
            scan = self._pending.popleft()
            t_last = self._t_last(scan)
            if latest is not None and t_last <= latest:
                if self._mount(scan.lidar) is None:
                    self._process(scan, None, out)  # unknown lidar: reported now
                elif not self.poses.covers(int(scan.t_ns), t_last):
                    self._drop(scan, out, "the pose history does not cover them")
                else:
                    self._ready.append(scan)  # a gap inside it is found at conversion
            elif self._newest_ns - t_last > self.scan_timeout_ns:
                self._drop(scan, out, "no poses for it in time")
            else:
                keep.append(scan)
        self._pending.extend(keep)
        if len(self._ready) >= self.convert_batch_scans:
            self._convert(out)

    def _convert(self, out: list) -> None:
        """Ready scans -> points, per lidar in one batch, then fused in arrival order."""
        if not self._ready:
            return
        ready, self._ready = self._ready, []
        groups: dict[str, list[int]] = {}
        for i, scan in enumerate(ready):
            groups.setdefault(scan.lidar, []).append(i)
        pts: list = [None] * len(ready)
        mc = self.cfg.mapping
        for name, ii in groups.items():
            mount = self._mount(name)
            if mount is None:
                continue
            lidar = getattr(self.cfg, name, self.cfg.lidar)
            res = scans_to_points([ready[i] for i in ii], self.poses, mount, lidar.min_range_m, lidar.max_range_m,
                                  body=self.body, dust_jump_m=mc.dust_jump_m)
            for i, p in zip(ii, res):
                pts[i] = p
        for scan, p in zip(ready, pts):
            self._process(scan, p, out)

    def _drop(self, scan: LidarScan, out: list, why: str) -> None:
        self.counters["scans_dropped_no_pose"] += 1
        self._ev.make(int(scan.t_ns), "scan_dropped", Severity.WARNING,
                      f"Lidar scans dropped: {why} (is localization running with an RTK fix?)", out,
                      dropped_total=self.counters["scans_dropped_no_pose"])

    def _process(self, scan: LidarScan, pts, out: list) -> None:
        if self._mount(scan.lidar) is None:
            self.counters["scans_unknown_lidar"] += 1
            self._ev.make(int(scan.t_ns), "unknown_lidar", Severity.ERROR,
                          f"Scan from lidar '{scan.lidar}' has no [mounts.{scan.lidar}] in the config; ignored", out)
            return
        mc = self.cfg.mapping
        if pts is None:  # older than the history or across a pose gap
            self._drop(scan, out, "the pose history does not cover them")
            return
        self.counters["points_dust"] += pts.n_dust
        self.counters["points_body"] += pts.n_body
        if (pts.pose_std_up_m > mc.max_pose_std_up_m
                or pts.pose_att_std_rad > np.radians(mc.max_pose_att_std_deg)):
            self.counters["scans_refused_pose"] += 1
            self._ev.make(int(scan.t_ns), "scan_refused_pose", Severity.WARNING,
                          f"Lidar scans refused: pose too uncertain (height ±{pts.pose_std_up_m:.3f} m, "
                          f"attitude ±{np.degrees(pts.pose_att_std_rad):.2f}°); is RTK fixed?", out,
                          refused_total=self.counters["scans_refused_pose"])
            return
        if self.gated.admit(scan, pts):  # not while a mount check fails or a start-up one decides
            self._fuse(scan, pts, out)

    def _fuse(self, scan: LidarScan, pts, out: list) -> None:
        mc = self.cfg.mapping
        if self._is_float(scan) and pts.var_pose is not None and len(pts):
            # RTK float within the thresholds: fused, down-weighted (pose variance inflated)
            k = mc.float_var_factor - 1.0
            pts = dataclasses.replace(pts, var_z=pts.var_z + k * pts.var_pose, var_pose=pts.var_pose * mc.float_var_factor)
            self.counters["scans_fused_float"] += 1
        if len(pts) and pts.var_pose is not None:
            self._pose_var_sum += float(np.mean(pts.var_pose))
        if mc.tyre_contact:  # cells a tyre crossed before this scan: the contacts' offset samples
            self.counters["contact_samples"] += self.contact_cal.on_points(pts)
            self._announce_calibration(int(scan.t_ns), out)
        check = self.mount_checks.get(scan.lidar)
        if check is not None:
            check.on_scan(scan, self.poses, out)
            self.gated.hear(check, int(scan.t_ns), out)
        self.elevation.update(pts)  # queued: fused per batch of grid_batch_scans (flushed by snapshot)
        self.counters["scans_fused"] += 1
        self._sync_grid_counters()

    def _is_float(self, scan: LidarScan) -> bool:
        """Whether a pose inside the scan's time span (±1 pose period) was RTK float."""
        lo, hi = int(scan.t_ns) - 10_000_000, self._t_last(scan) + 10_000_000
        for t in reversed(self._float_t):
            if t < lo:
                return False
            if t <= hi:
                return True
        return False

    def _sync_grid_counters(self) -> None:
        e = self.elevation
        now = (e.points_fused, e.points_outside, e.points_wall, e.cells_relearnt)
        for key, a, b in zip(("points_fused", "points_outside_grid", "points_wall", "cells_relearnt"), now,
                             self._grid_seen):
            self.counters[key] += a - b
        self._grid_seen = now

    # ------------------------------------------------------------------ output

    def snapshot(self) -> MapSnapshot:
        """All layers plus the volume, the latest pose and the counters, immutable (DESIGN §3).

        The mapper's own layers are published as :class:`~symeterd.layers.TiledLayer`: only
        the tiles changed since the last snapshot are copied, the others shared with it. The
        volume and the compaction state read the grid's state in place (this thread)."""
        return _snapshot(self)

    def _publish(self, name: str, source: np.ndarray, changed_tiles: np.ndarray) -> None:
        """The next published version of a layer: its changed tiles copied, the rest shared."""
        prev = self._published.get(name)
        self._published[name] = (TiledLayer.from_array(source, TILE_CELLS, BY_NAME[name].unknown) if prev is None
                                 else prev.updated(source, changed_tiles))

    # ------------------------------------------------------------------ checkpoints (symeterd/checkpoint.py)

    def checkpoint_state(self) -> dict:
        """Everything the map, the passes and the compaction learnt, flat (``part.attribute``),
        as live arrays: encode it on this (the mapping) thread before the next update. Scans
        not fused yet are fused first; the pose history is not kept (a restart waits for poses)."""
        return _checkpoint_state(self)

    def restore_state(self, st: dict, shift_ns: int = 0) -> list[str]:
        """Put a :meth:`checkpoint_state` back. ``shift_ns`` moves its times (``*_ns``, nonzero:
        0 is "never") onto this run's clock (a reboot restarts the monotonic clock). Returns
        the entries not restored (another grid, a part switched off in the config)."""
        return _restore_state(self, st, shift_ns)
    def selftests(self) -> list[dict]:
        """The lidar mount checks' results (the self-tests' shape, selftest.py)."""
        return [r for c in self.mount_checks.values() for r in c.results()]

    def status(self) -> dict:
        return {"pending_scans": len(self._pending), "ready_scans": len(self._ready), "counters": dict(self.counters),
                "odometer_m": self.passes.odometer_m, "grid": dataclasses.asdict(self.grid),
                "tyre_contact": self.contact_cal.status() if self.contact_cal is not None else None}


# the pass counter's state (the rest is its config, or the last pose: after a restart the first
# pose starts the track afresh, so a gap is never swept as a pass)
_PASSES_STATE = ("passes", "_s_last", "_trav_last", "traversal", "odometer_m", "jumps", "heading_bias_rad",
                 "heading_bias_n")
_CONTACT_SKIP = frozenset({"grid", "min_cells", "window_cells", "gate_m", "min_points", "record"})
_OWN_STATE = ("_seq", "_newest_ns", "counters", "_grid_seen", "_pose_var_sum", "_contact_announced",
              "_session_base_h")


#: the precision a checkpoint keeps of a per-cell array (symeterd/checkpoint.py, ``quantize``)
#: and how far a cell may move before it is written again: heights to 1 mm, every change (the
#: rounding is unbiased, a lag would not be: a rising heap's volume would come back short), the
#: lowest and highest points written once moved by 1 cm, variances and point counts to 1/8
#: octave written once moved by 2/8 (19 %), observation times to 1 s written once 5 s old. The
#: rest (passes, layers, their counts and times) is kept bit for bit.
_MM, _CM, _OCT8, _S = ("lin", 0.001), ("lin", 0.001, 10), ("log", 8.0, 2), ("lin", 1e9, 4)
CHECKPOINT_QUANTUM = {
    "elevation._h": _MM, "elevation._var": _OCT8, "elevation._count": _OCT8, "elevation._zmin": _CM,
    "elevation._zmax": _CM, "elevation._last": _S, "compaction.height": _MM, "compaction.base": _MM,
    "compaction.peak": _MM, "compaction.low": _MM, "compaction.session_base": _MM, "compaction._ref_h": _MM,
    "compaction.peak_ns": _S, "compaction.layer_start_ns": _S, "contact._ct": _S, "mapper._session_base_h": _MM,
}


#: the grid's estimate bookkeeping (lowest and highest points, variances, point counts,
#: observation times) is written by a checkpoint delta at most every CHECKPOINT_SLOW_S
#: seconds: while a cell is in view it changes at every scan, and none of the driver's
#: figures read it. After a restart from a checkpoint up to 30 s older there, the kernel
#: weighs a cell's first new points as if its estimate were that much older (a larger
#: variance, a longer time since seen), which the next scans settle. Heights, passes and
#: layers are written at every checkpoint: the map work a cut loses stays <= checkpoint_s.
CHECKPOINT_SLOW_S = {name: 30.0 for name in ("elevation._zmin", "elevation._zmax", "elevation._var",
                                             "elevation._count", "elevation._last")}


def _snapshot(m: Mapper) -> MapSnapshot:
    m._convert(m._late_events)  # their events come out of the next update()/flush()
    live = m.elevation.live_layers()  # flushes the queued scans
    m._sync_grid_counters()
    h, var, last_seen = live["height_m"], live["variance_m2"], live["last_seen_ns"]
    n_fused = max(m.counters["scans_fused"], 1)
    common = float(np.sqrt(m._pose_var_sum / n_fused))
    vol = m._volume.update(h, var, m.floor.z, m.elevation.dirty_tiles, common)
    vol_session = None
    if m._session_lower is not None:  # = volume_between(h, P, base, grid, floor), per tile
        dirty = np.ones_like(m.elevation.dirty_tiles) if m._session_all_dirty else m.elevation.dirty_tiles
        vol_session = m._session_volume.update(h, var, m._session_lower, dirty)
        m._session_all_dirty = False
    dirty = m.elevation.dirty_tiles.copy()  # the compaction state steps only these tiles
    m.elevation.dirty_tiles[:] = False
    m.compaction.on_surface(h, m._newest_ns, dirty_tiles=dirty)
    comp = m.compaction.arrays()  # read-only, shared while unchanged
    summary = m.compaction.snapshot_summary(m._newest_ns, last_seen)
    if m.guide is not None:  # the next lane and the cue, on this (the mapping) thread
        summary = dataclasses.replace(summary, guidance=m.guide.update(
            m._newest_ns, pose_in_silo(m.poses.latest(), m.grid), comp["layer_passes"], comp["advice"], h,
            m._floor32, m.compaction.session_t0_ns))
    m._seq += 1
    changed = m.elevation.take_changed_tiles()
    for name, a in live.items():
        m._publish(name, a, changed)
    m._publish("passes", m.passes.passes, m._passes_changed)
    m._passes_changed = np.zeros_like(m._passes_changed)
    layers = MapLayers({**m._published, "floor_m": m._floor32, **comp})
    return MapSnapshot(
        t_ns=m._newest_ns, seq=m._seq, grid=m.grid, layers=layers, volume=vol, pose=m.poses.latest(),
        scans=m.counters["scans_fused"], points=m.counters["points_fused"], compaction=summary,
        floor_source=m.floor.source, volume_session=vol_session,
        scans_refused=m.counters["scans_refused_pose"],
    )


def _checkpoint_state(m: Mapper) -> dict:
    m._convert(m._late_events)
    out = {f"elevation.{k}": v for k, v in m.elevation.checkpoint_state().items()}
    m._sync_grid_counters()
    out.update({f"compaction.{k}": v for k, v in m.compaction.checkpoint_state().items()})
    out.update({f"passes.{k}": getattr(m.passes, k) for k in _PASSES_STATE})
    if m.contact_cal is not None:
        out.update({f"contact.{k}": v for k, v in state.capture(m.contact_cal, _CONTACT_SKIP, copy=False).items()})
    out.update({f"mapper.{k}": getattr(m, k, None) for k in _OWN_STATE})
    return out


def _restore_state(m: Mapper, st: dict, shift_ns: int) -> list[str]:
    parts: dict[str, dict] = {}
    for name, value in st.items():
        part, _, attr = name.partition(".")
        if shift_ns and (attr.endswith("_ns") or name in ("elevation._last", "contact._ct")):
            value = _shifted(value, shift_ns)
        parts.setdefault(part, {})[attr] = value
    refused = [f"elevation.{k}" for k in m.elevation.restore_state(parts.get("elevation", {}))]
    refused += [f"compaction.{k}" for k in m.compaction.restore_state(parts.get("compaction", {}))]
    m.compaction._last_pose_ns = None  # standing until the first pose after the restart
    refused += [f"passes.{k}" for k in state.restore(m.passes, parts.get("passes", {}))]
    if m.contact_cal is not None:
        refused += [f"contact.{k}" for k in state.restore(m.contact_cal, parts.get("contact", {}))]
    elif parts.get("contact"):
        refused.append("contact")
    own = parts.get("mapper", {})
    base = own.pop("_session_base_h", None)
    refused += [f"mapper.{k}" for k in state.restore(m, own)]
    if isinstance(base, np.ndarray) and base.shape == (m.grid.nu, m.grid.nv):
        m._session_base_h = base
        m._set_session_lower()
    m._published = {}  # the next snapshot tiles every layer afresh
    m._passes_changed[:] = True
    m._session_all_dirty = True
    return refused


def _shifted(value, shift_ns: int):
    """Times moved by ``shift_ns`` where set (0 and None: never)."""
    if value is None or isinstance(value, bool):
        return value
    if isinstance(value, np.ndarray):
        if value.dtype.kind not in "iu" or value.dtype.itemsize < 8:
            return value
        return np.where(value > 0, value + np.int64(shift_ns), value)
    if isinstance(value, (int, np.integer)):
        return int(value) + shift_ns if value > 0 else value
    return value


__all__ = ["Mapper"]
