"""Tyre passes per cell from the tractor's poses (DESIGN §6, compaction).

What is counted: **tractor passes** — what the driver means by "I went over it four times".
A cell gets one pass per traversal of the tractor, whichever and however many tyres cover it
during that traversal: driving straight, the rear tyre rolls in the front tyre's track a
wheelbase later, and that is still one pass. (Agronomic practice sometimes counts each tyre
passage; that number is about twice this one for a straight run and can be derived later.)

How: the tractor's path length s (odometer, metres: translation of the rear-axle centre plus
half the track times the heading change, so a turn on the spot also advances it) is kept, and
each cell remembers s_last, the odometer value when a tyre last covered it. When a tyre covers
a cell now,

    new pass  ⇔  the cell was never covered  or  s − s_last > gap,   gap = wheelbase + 1 m (default)

so front and rear tyre of one traversal fall into one pass. A change of driving direction
(forwards <-> reverse: the sign of the step along the heading, confirmed by the sign of the
pose's speed along the heading, so position noise at a standstill is no reversal) starts a
new traversal too: a
cell covered in the previous traversal gets a new pass as soon as a tyre rolls back over it,
even right at the turnaround. A stationary tractor adds nothing: a pose is processed only when
it is at least ``min_step_m`` (or ``min_turn_deg``) from the last processed one *and* the
pose's speed is at least ``min_speed_mps`` (or the step exceeds ``creep_step_m``, so very slow
creeping is still swept) — GNSS jitter of a standing tractor is not driving.

Footprints: four contact patches (rear axle at x = 0, front axle at x = wheelbase; tracks and
tyre widths from :class:`TractorConfig`; ``patch_length_m`` along the tyre), swept between
processed poses by sub-sampling the motion every ≤ half a cell; a cell is covered when its
centre lies in a patch. Front-wheel steering angle is neglected (the patch is aligned with the
vehicle). A jump longer than ``max_step_m`` (outage, re-initialisation) is not swept: the path
in between is unknown. With ``gnss_lever_m`` the IMU heading is re-based on the course over
ground first (:meth:`PassCounter._corrected`, docs/compaction.md "Passes: which pose").

Layers and advice (:class:`CompactionState`): each cell follows its surface from the elevation
grid; a rise of more than ``[compaction] new_layer_threshold_m`` above the last compacted
surface starts a new layer. Passes are counted per layer; advice per cell is *too thick*
(loose thickness above ``max_layer_m`` and not yet packed to target), *needs passes*
(fewer than ``target_passes`` on the current layer) or *done*. docs/compaction.md explains
every quantity.
"""

from __future__ import annotations

import math

import numpy as np

from .. import geo
from ..config import TractorConfig
from ..messages import Pose


def _heading(q: np.ndarray) -> float:
    """Heading of the vehicle x axis projected on the horizontal, ENU (CCW from east)."""
    r = geo.quat_to_matrix(q)
    return math.atan2(r[1, 0], r[0, 0])


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


class PassCounter:
    def __init__(
        self,
        grid: geo.SiloGrid,
        tractor: TractorConfig,
        *,
        patch_length_m: float = 0.4,
        same_pass_gap_m: float | None = None,
        min_step_m: float = 0.05,
        min_turn_deg: float = 2.0,
        min_speed_mps: float = 0.15,
        creep_step_m: float = 0.3,
        max_step_m: float = 3.0,
        gnss_lever_m: tuple[float, float, float] | None = None,
        cog_baseline_m: float = 1.5,
        cog_gain: float = 0.3,
        cog_max_std_m: float = 0.08,
    ):
        self.grid = grid
        self.tractor = tractor
        self.patch_length_m = float(patch_length_m)
        self.same_pass_gap_m = float(same_pass_gap_m if same_pass_gap_m is not None else tractor.wheelbase_m + 1.0)
        self.min_step_m = float(min_step_m)
        self.min_turn_rad = math.radians(min_turn_deg)
        self.min_speed_mps = float(min_speed_mps)
        self.creep_step_m = float(creep_step_m)
        self.max_step_m = float(max_step_m)
        self.gnss_lever = None if gnss_lever_m is None else np.asarray(gnss_lever_m, dtype=float).reshape(3)
        self.cog_baseline_m = float(cog_baseline_m)
        self.cog_gain = float(cog_gain)
        self.cog_max_std_m = float(cog_max_std_m)
        L = tractor.wheelbase_m
        # tyre centres in the vehicle frame (x, y) and patch half sizes (along, across)
        self._tyres = np.array([
            [L, tractor.front_track_m / 2], [L, -tractor.front_track_m / 2],
            [0.0, tractor.rear_track_m / 2], [0.0, -tractor.rear_track_m / 2],
        ])
        self._half = np.array([
            [patch_length_m / 2, tractor.front_tyre_width_m / 2], [patch_length_m / 2, tractor.front_tyre_width_m / 2],
            [patch_length_m / 2, tractor.rear_tyre_width_m / 2], [patch_length_m / 2, tractor.rear_tyre_width_m / 2],
        ])
        self._half_track = max(tractor.front_track_m, tractor.rear_track_m) / 2
        self.reset()

    def reset(self) -> None:
        """New session: no passes, forget the last pose."""
        self.passes = np.zeros((self.grid.nu, self.grid.nv), dtype=np.int16)
        self._s_last = np.full(self.grid.nu * self.grid.nv, np.nan, dtype=np.float32)  # odometer (m), 4 mm at 50 km
        self._trav_last = np.full(self.grid.nu * self.grid.nv, -1, dtype=np.int32)
        self.traversal = 0
        self._direction = 0  # +1 forwards, -1 reversing, 0 unknown
        self.odometer_m = 0.0
        self._last_xy: np.ndarray | None = None
        self._last_heading = 0.0
        self.jumps = 0
        self.last_new_cells = np.zeros(0, dtype=np.int64)  # flat cells that got a pass in the last update
        self.last_moved = False  # the last update was processed as motion
        self.heading_bias_rad = 0.0  # course over ground - pose heading (estimated, see _corrected)
        self.heading_bias_n = 0  # course measurements behind it
        self._cog_anchor: list | None = None  # chord start, previous xy and heading, ∫, path

    def update(self, pose: Pose) -> int:
        """Process one pose; returns the number of cells that got a new pass."""
        self.last_new_cells = np.zeros(0, dtype=np.int64)
        self.last_moved = False
        p = np.asarray(pose.position_m, dtype=float)
        if not (np.all(np.isfinite(p)) and np.all(np.isfinite(pose.quat_wxyz))):
            return 0
        std = np.asarray(pose.pos_std_m, dtype=float)
        precise = bool(np.all(np.isfinite(std[:2])) and math.hypot(std[0], std[1]) <= self.cog_max_std_m)
        xy, hd = self._corrected(p, np.asarray(pose.quat_wxyz, dtype=float), precise)
        if self._last_xy is None:
            self._last_xy, self._last_heading = xy, hd
            return 0
        step = float(np.hypot(*(xy - self._last_xy)))
        turn = _wrap(hd - self._last_heading)
        if step < self.min_step_m and abs(turn) < self.min_turn_rad:
            return 0  # stationary (or jitter): keep the reference pose
        vel = np.asarray(pose.velocity_mps, dtype=float)
        speed = float(np.hypot(vel[0], vel[1])) if np.all(np.isfinite(vel[:2])) else 0.0
        if speed < self.min_speed_mps and step < self.creep_step_m:
            return 0  # standing: a jitter excursion, not motion
        if step > self.max_step_m:
            self.jumps += 1
            self._last_xy, self._last_heading = xy, hd
            return 0
        along = (xy - self._last_xy) @ np.array([math.cos(hd), math.sin(hd)])
        v_along = float(vel[:2] @ np.array([math.cos(hd), math.sin(hd)])) if np.all(np.isfinite(vel[:2])) else along
        # driving direction: the step along the heading, confirmed by the signed speed (a
        # reversal is a real change of the speed's sign, not position or heading noise)
        if step >= self.min_step_m and abs(along) > 0.5 * step and along * v_along > 0:
            direction = 1 if along > 0 else -1
            if self._direction and direction != self._direction:
                self.traversal += 1
            self._direction = direction
        travel = step + self._half_track * abs(turn)
        self.odometer_m += travel
        self.last_moved = True
        cells = self._swept_cells(self._last_xy, self._last_heading, xy, turn, travel)
        self._last_xy, self._last_heading = xy, hd
        if cells.size == 0:
            return 0
        prev = self._s_last[cells]
        new = np.isnan(prev) | (self.odometer_m - prev > self.same_pass_gap_m) | (self._trav_last[cells] != self.traversal)
        flat = self.passes.reshape(-1)
        nc = cells[new]
        flat[nc] = np.minimum(flat[nc].astype(np.int32) + 1, np.iinfo(np.int16).max).astype(np.int16)
        self._s_last[cells] = self.odometer_m
        self._trav_last[cells] = self.traversal
        self.last_new_cells = nc
        return int(nc.size)

    def _corrected(self, p: np.ndarray, q: np.ndarray, precise: bool = True) -> tuple[np.ndarray, float]:
        """Rear-axle centre (site xy) and heading for the tyre patches.

        Without ``gnss_lever_m``: the pose as given. With it, the heading is re-based on the
        course over ground: the pose heading comes from the IMU (a magnetic heading, turned by
        steel in the walls: docs/compaction.md "Passes: which pose"), and a heading error δ also shifts the
        rear axle sideways by δ times the antenna's lever (the localizer subtracts R·l from
        the RTK antenna position a). The rear axle moves along the true heading (no side
        slip), so over a chord of ``cog_baseline_m`` of path, chord = e^{iδ} · ∫ e^{iψ} ds
        (ψ the pose heading, ds signed: reversing counts backwards) whatever the curve, as long
        as δ is constant over it: δ = arg(chord) − arg(∫ e^{iψ} ds). The pose's own Δ(R·l)
        removes roll and pitch motion of the tall antenna, and the slowly varying δ·R·l shift
        cancels in the difference. Chords with a reversal or turning on the spot (|chord| or
        |∫| < 0.9 path), or with a pose less precise than ``cog_max_std_m`` horizontally
        (RTK float), are skipped. δ̂ follows the measurements with gain ``cog_gain``;
        then heading' = ψ + δ̂ and p' = a − Rz(δ̂)·R·l.
        """
        hd = _heading(q)
        if self.gnss_lever is None:
            return p[:2].copy(), hd
        rl = (geo.quat_to_matrix(q) @ self.gnss_lever)[:2]
        a = p[:2] + rl
        pe = p[:2]
        if self._cog_anchor is None or not precise:
            self._cog_anchor = [pe.copy(), pe.copy(), hd, np.zeros(2), 0.0]
        else:
            anchor, prev, hprev, acc, path = self._cog_anchor
            d = pe - prev
            ds = float(np.hypot(d[0], d[1]))
            hm = hprev + 0.5 * _wrap(hd - hprev)
            e = np.array([math.cos(hm), math.sin(hm)])
            acc = acc + (ds if d @ e >= 0 else -ds) * e  # ∫ (cos h, sin h) ds, signed ds
            path += ds
            self._cog_anchor = [anchor, pe.copy(), hd, acc, path]
            if path >= self.cog_baseline_m:
                chord = pe - anchor
                nc, na = float(np.hypot(*chord)), float(np.hypot(*acc))
                if nc > 0.9 * path and na > 0.9 * path and path <= 3.0 * self.cog_baseline_m:
                    meas = _wrap(math.atan2(chord[1], chord[0]) - math.atan2(acc[1], acc[0]))
                    if abs(meas) < math.radians(20.0):
                        if self.heading_bias_n == 0:
                            self.heading_bias_rad = meas
                        else:
                            self.heading_bias_rad += self.cog_gain * _wrap(meas - self.heading_bias_rad)
                        self.heading_bias_n += 1
                self._cog_anchor = [pe.copy(), pe.copy(), hd, np.zeros(2), 0.0]
        b = self.heading_bias_rad
        cb, sb = math.cos(b), math.sin(b)
        xy = a - np.array([cb * rl[0] - sb * rl[1], sb * rl[0] + cb * rl[1]])
        return xy, _wrap(hd + b)

    def _swept_cells(self, xy0: np.ndarray, h0: float, xy1: np.ndarray, turn: float, travel: float) -> np.ndarray:
        """Flat indices of cells whose centre lies under any tyre patch along the step."""
        g = self.grid
        c = g.cell_m
        n_sub = max(1, int(math.ceil(travel / (0.5 * min(c, self.patch_length_m)))))
        f = np.linspace(0.0, 1.0, n_sub + 1)
        pos = xy0[None, :] + f[:, None] * (xy1 - xy0)[None, :]  # (S, 2) site
        hd = h0 + f * turn  # (S,)
        ch, sh = np.cos(hd), np.sin(hd)
        # tyre centres in site: pos + Rz(hd) (x, y), shape (S, 4, 2)
        tx, ty = self._tyres[:, 0], self._tyres[:, 1]
        cen = np.stack([pos[:, 0:1] + ch[:, None] * tx - sh[:, None] * ty,
                        pos[:, 1:2] + sh[:, None] * tx + ch[:, None] * ty], axis=-1)
        uv = g.site_to_silo(cen)  # (S, 4, 2)
        a = hd - g.yaw_rad  # patch heading in the silo frame
        ca, sa = np.cos(a), np.sin(a)
        out = []
        for k in range(4):
            ha, hb = self._half[k]
            rad = math.hypot(ha, hb)
            lo = uv[:, k, :].min(axis=0) - rad
            hi = uv[:, k, :].max(axis=0) + rad
            iu0 = max(0, int(math.floor((lo[0] - g.u0_m) / c)))
            iu1 = min(g.nu - 1, int(math.floor((hi[0] - g.u0_m) / c)))
            iv0 = max(0, int(math.floor((lo[1] - g.v0_m) / c)))
            iv1 = min(g.nv - 1, int(math.floor((hi[1] - g.v0_m) / c)))
            if iu1 < iu0 or iv1 < iv0:
                continue
            iu = np.arange(iu0, iu1 + 1)
            iv = np.arange(iv0, iv1 + 1)
            IU, IV = np.meshgrid(iu, iv, indexing="ij")
            cu = (g.u0_m + (IU.ravel() + 0.5) * c)[:, None]  # (C, 1)
            cv = (g.v0_m + (IV.ravel() + 0.5) * c)[:, None]
            du = cu - uv[None, :, k, 0]  # (C, S)
            dv = cv - uv[None, :, k, 1]
            along = du * ca + dv * sa
            across = -du * sa + dv * ca
            hit = ((np.abs(along) <= ha) & (np.abs(across) <= hb)).any(axis=1)
            if hit.any():
                out.append((IU.ravel() * g.nv + IV.ravel())[hit])
        if not out:
            return np.zeros(0, dtype=np.int64)
        return np.unique(np.concatenate(out))


# ---------------------------------------------------------------------------------- layers

#: Advice codes per cell (``MapSnapshot.advice``); larger = more urgent, so a block of cells
#: reduced by ``max`` shows its worst cell.
ADVICE_NONE = 0  # never observed
ADVICE_DONE = 1  # current layer has the target passes
ADVICE_NEEDS_PASSES = 2  # fewer passes than the target on the current layer
ALERT_WALL_BAND_M = 0.3  # no alerts from cells this close to an inner wall face
ADVICE_TOO_THICK = 3  # current loose layer thicker than the maximum and not yet packed to target
ADVICE_LABELS = {ADVICE_NONE: "no data", ADVICE_DONE: "done", ADVICE_NEEDS_PASSES: "needs passes",
                 ADVICE_TOO_THICK: "layer too thick"}


#: closed layers kept per cell (oldest dropped first; totals are kept exactly regardless)
HISTORY_LAYERS = 4


class CompactionState:
    """Per-cell layers, passes per layer and advice (module docstring of this file, and
    docs/compaction.md).

    Surface history per cell, from the elevation grid, sampled at every snapshot (float32):

    * ``base``: the last compacted surface under the current layer (NaN for layer 0, the
      surface found when the cell was first seen: its thickness is unknown);
    * ``peak``: the highest surface of the layer;
    * ``low``: the lowest surface since the peak, i.e. the surface compacted so far.

    A layer (k >= 1) *grows* while its surface rises within ``[compaction]
    layer_growth_window_s`` of its last rise (a loader spreads it in several goes, and the
    tractor packs it in between): above its peak, peak and low follow; a rise of more than
    the threshold above ``low`` inside the window is the same push, not a new layer. After the
    window a rise below the threshold is settling noise and changes nothing.

    A new layer starts when ``h > low + new_layer_threshold_m`` (outside the growth window):
    the closed layer goes to the history, ``base = low``, ``peak = low = h``. Loose thickness
    of the current layer is ``peak - base``, its settlement ``peak - h`` (>= 0).

    *Removed, not packed*: a tipped mound waiting to be spread (or forage pushed on) rises
    like a layer and then goes away again. Tyres can at most halve a loose layer, so when the
    surface of the current layer falls back below ``base + REMOVED_SHARE * (peak - base)``,
    the "layer" was carried away: the cell returns to the layer below it (restored from the
    history), keeping its passes.

    History: the last ``HISTORY_LAYERS`` closed layers per cell in fixed arrays
    (loose and settlement float16, passes uint8, start/cover time int32 s since the reset), so
    memory is bounded whatever the session length; :meth:`layer_history` reads them.
    """

    #: share of the loose thickness below which a sunk layer counts as removed
    REMOVED_SHARE = 0.3

    def __init__(self, grid: geo.SiloGrid, cfg=None, history_layers: int = HISTORY_LAYERS):
        from ..config import CompactionConfig

        self.grid = grid
        self.cfg = cfg if cfg is not None else CompactionConfig()
        self.growth_window_ns = int(self.cfg.layer_growth_window_s * 1e9)
        self.history_layers = max(1, int(history_layers))
        self._inside = grid.inside_mask().reshape(-1)
        # Alerts ignore the band along the inner wall faces: wall faces and tops leak into its
        # points (docs/mapping.md), and a false "too thick" there teaches the driver to ignore alarms.
        _, v = grid.cell_centres()
        self._alert_zone = self._inside & (np.abs(v).reshape(-1) < grid.width_m / 2 - ALERT_WALL_BAND_M)
        # The same band in the volume gain: wall tops read as forage there (docs/compaction.md,
        # "volume gain"), so a band cell's gain is the mean gain of the next band inwards in its
        # row (columns per side: band and reference)
        d_wall = grid.width_m / 2 - np.abs(v[0])  # distance of each column from its wall face
        inside_col = self._inside.reshape(grid.nu, grid.nv).any(axis=0)
        self._gain_cols = []
        for side in (v[0] < 0, v[0] > 0):
            band = np.flatnonzero(side & inside_col & (d_wall < ALERT_WALL_BAND_M))
            ref = np.flatnonzero(side & inside_col & (d_wall >= ALERT_WALL_BAND_M) & (d_wall < 2 * ALERT_WALL_BAND_M))
            if band.size and ref.size:
                self._gain_cols.append((band, ref))
        # loose volume: the band's layers are those of the rest of its row (same share per row)
        zone_cols = inside_col & (d_wall >= ALERT_WALL_BAND_M)
        self._band_scale = float(inside_col.sum() / zone_cols.sum()) if zone_cols.any() else 1.0
        self.reset_layers()

    def reset_layers(self) -> None:
        """Forget everything (a new silo): no layers, no passes."""
        nc = self.grid.nu * self.grid.nv
        K = self.history_layers
        f32 = np.float32
        self.layer_index = np.full(nc, -1, dtype=np.int16)
        self.base = np.full(nc, np.nan, dtype=f32)
        self.peak = np.full(nc, np.nan, dtype=f32)
        self.low = np.full(nc, np.nan, dtype=f32)
        self.peak_ns = np.zeros(nc, dtype=np.int64)  # last rise of the current layer
        self.height = np.full(nc, np.nan, dtype=f32)
        self.layer_start_ns = np.zeros(nc, dtype=np.int64)
        self._t_ref_ns: int | None = None  # history times are int32 s after this
        self._h_loose = np.full((K, nc), np.nan, dtype=np.float16)
        self._h_settle = np.full((K, nc), np.nan, dtype=np.float16)
        self._h_passes = np.zeros((K, nc), dtype=np.uint8)
        self._h_start_s = np.zeros((K, nc), dtype=np.int32)
        self._h_cover_s = np.zeros((K, nc), dtype=np.int32)
        self.layers_started = 0  # cells x layers started since the reset (layer >= 1)
        self.layers_removed = 0  # cells x "layers" found carried away (mounds)
        self.layer_epochs: list[tuple[int, int]] = []  # (first t_ns, layer k) when layer k first appeared
        self._closed_n = 0  # closed layers (k >= 1): count and sum of their passes, for the mean
        self._closed_passes = 0
        self.reset_session(0)

    def reset_session(self, t_ns: int) -> None:
        """A new packing session: passes and the volume baseline restart; layers are kept."""
        nc = self.grid.nu * self.grid.nv
        self.layer_passes = np.zeros(nc, dtype=np.int16)
        self.total_passes = np.zeros(nc, dtype=np.int32)
        self.last_pass_ns = np.zeros(nc, dtype=np.int64)
        self.session_base = self.height.copy()  # volume-gain baseline (NaN: first seen later)
        self._late_base = np.zeros(nc, dtype=np.uint8)  # 1: baseline = a sighting after the start; 2: its lowest
        self.session_t0_ns = int(t_ns)
        self._loose_closed_session = 0.0  # Σ loose thickness of this session's closed layers (m, off the band)
        self.packing_s = 0.0
        self._last_pose_ns: int | None = None
        self.new_thick_ns = 0  # last time a new layer started thicker than the maximum

    # ------------------------------------------------------------------ inputs

    def on_pose(self, t_ns: int, moved: bool, new_cells: np.ndarray) -> None:
        """After PassCounter.update: passes of this pose, packing time (tractor moving)."""
        t_ns = int(t_ns)
        if moved:
            if self._last_pose_ns is not None:
                self.packing_s += min(1.0, max(0.0, (t_ns - self._last_pose_ns) * 1e-9))
            self._last_pose_ns = t_ns
        elif self._last_pose_ns is not None and t_ns - self._last_pose_ns > 1_000_000_000:
            self._last_pose_ns = None  # standing: the time until it moves again is not packing
        if new_cells.size:
            lp = self.layer_passes
            lp[new_cells] = np.minimum(lp[new_cells].astype(np.int32) + 1, 32767).astype(np.int16)
            self.total_passes[new_cells] += 1
            self.last_pass_ns[new_cells] = t_ns

    def _rel_s(self, t_ns) -> np.ndarray:
        return ((np.asarray(t_ns, dtype=np.int64) - self._t_ref_ns) // 1_000_000_000).astype(np.int32)

    def _abs_ns(self, s) -> int:
        return int(self._t_ref_ns + int(s) * 1_000_000_000)

    def on_surface(self, height_m: np.ndarray, t_ns: int) -> None:
        """One sample of the elevation grid (flat or (nu, nv); NaN = unobserved)."""
        h = np.asarray(height_m, dtype=np.float32).reshape(-1)
        t_ns = int(t_ns)
        if self._t_ref_ns is None:
            self._t_ref_ns = t_ns
        obs = np.isfinite(h)
        np.copyto(self.height, h, where=obs)
        first = obs & (self.layer_index < 0)
        if first.any():
            self.layer_index[first] = 0
            self.peak[first] = self.low[first] = h[first]
            self.peak_ns[first] = t_ns
            self.layer_start_ns[first] = t_ns
            sb = np.isnan(self.session_base) & first
            self.session_base[sb] = h[sb]
            self._late_base[sb] = 1
        # a cell first seen after the session began: its start surface is unknown. The first
        # sight is the baseline, unless the surface later falls more than max_layer_m below it
        # (more than tyres can settle a layer: the first sight was on a tipped mound that has
        # gone); from then on the lowest surface seen is the baseline
        lb = (self._late_base > 0) & obs
        if lb.any():
            with np.errstate(invalid="ignore"):
                self._late_base[lb & (h < self.session_base - np.float32(self.cfg.max_layer_m))] = 2
            np.minimum(self.session_base, h, out=self.session_base, where=obs & (self._late_base == 2))
        known = obs & ~first
        thr = np.float32(self.cfg.new_layer_threshold_m)
        in_window = known & (self.layer_index >= 1) & (t_ns - self.peak_ns <= self.growth_window_ns)
        # growing: above the peak, or a push-sized rise above the packed surface, within the window
        growing = in_window & ((h > self.peak) | (h > self.low + thr))
        up = growing & (h > self.peak)
        self.peak[up] = h[up]
        self.low[growing] = h[growing]
        self.peak_ns[growing] = t_ns
        known &= ~growing
        new = known & ~in_window & (h > self.low + thr)
        if new.any():
            self._close(np.flatnonzero(new), h, t_ns)
        rest = known & ~new  # below the threshold: settling or noise, the reference stays put
        np.minimum(self.low, h, out=self.low, where=rest)
        # carried away (a mound spread, forage pushed on): back to the layer below
        with np.errstate(invalid="ignore"):
            gone = rest & (self.layer_index >= 1) & (self.peak - self.base >= thr) & \
                (h < self.base + np.float32(self.REMOVED_SHARE) * (self.peak - self.base))
        if gone.any():
            self._revert(np.flatnonzero(gone), h)
        thick = (self.layer_index >= 1) & (self.peak - self.base > self.cfg.max_layer_m) & \
            (self.layer_passes < self.cfg.target_passes)
        fresh = thick & (self.layer_start_ns >= t_ns - 60_000_000_000)
        if fresh.any():
            self.new_thick_ns = t_ns

    def _close(self, c: np.ndarray, h: np.ndarray, t_ns: int) -> None:
        """Cells ``c`` start a new layer at ``t_ns``: their current layer goes to the history."""
        K = self.history_layers
        k = self.layer_index[c].astype(np.int64)
        slot = k % K
        loose = self.peak[c] - self.base[c]
        self._h_loose[slot, c] = loose
        self._h_settle[slot, c] = np.maximum(0.0, self.peak[c] - self.low[c])
        self._h_passes[slot, c] = np.minimum(self.layer_passes[c], 255).astype(np.uint8)
        self._h_start_s[slot, c] = self._rel_s(self.layer_start_ns[c])
        self._h_cover_s[slot, c] = self._rel_s(t_ns)
        real = k >= 1
        self._closed_n += int(real.sum())
        self._closed_passes += int(self.layer_passes[c][real].sum())
        sess = real & (self.layer_start_ns[c] >= self.session_t0_ns) & self._alert_zone[c]
        self._loose_closed_session += float(np.nansum(loose[sess]))
        self.base[c] = self.low[c]
        self.peak[c] = self.low[c] = h[c]
        self.peak_ns[c] = t_ns
        self.layer_index[c] += 1
        self.layer_passes[c] = 0
        self.layer_start_ns[c] = t_ns
        self.layers_started += int(c.size)
        kmax = int(self.layer_index[c].max())
        known_k = {kk for _, kk in self.layer_epochs}
        for kk in range(1, kmax + 1):
            if kk not in known_k:
                self.layer_epochs.append((t_ns, kk))

    def _revert(self, c: np.ndarray, h: np.ndarray) -> None:
        """Cells ``c``: the current layer was removed; the closed layer below is current again."""
        K = self.history_layers
        j = self.layer_index[c].astype(np.int64) - 1
        slot = j % K
        settle = self._h_settle[slot, c].astype(np.float32)
        loose = self._h_loose[slot, c].astype(np.float32)
        peak = self.base[c] + settle  # the closed layer's low was our base
        real = j >= 1
        sess = real & (self._h_start_s[slot, c] >= self._rel_s(self.session_t0_ns)) & self._alert_zone[c]
        self._loose_closed_session -= float(np.nansum(loose[sess]))
        self._closed_n -= int(real.sum())
        self._closed_passes -= int(self._h_passes[slot, c][real].astype(np.int64).sum())
        self.low[c] = np.minimum(self.base[c], h[c])
        self.peak[c] = peak
        self.base[c] = peak - loose  # NaN for layer 0
        self.layer_passes[c] = np.minimum(self.layer_passes[c].astype(np.int32) + self._h_passes[slot, c], 32767)
        self.layer_start_ns[c] = self._t_ref_ns + self._h_start_s[slot, c].astype(np.int64) * 1_000_000_000
        self.peak_ns[c] = 0
        self.layer_index[c] -= 1
        self._h_loose[slot, c] = np.nan
        self._h_settle[slot, c] = np.nan
        self.layers_removed += int(c.size)

    # ------------------------------------------------------------------ read-out

    def thickness(self) -> np.ndarray:
        """Loose thickness of the current layer (m), NaN where unknown (layer 0, unobserved)."""
        return self.peak - self.base

    def settlement(self) -> np.ndarray:
        """Sinking of the current layer since its peak (m, >= 0), NaN where unobserved."""
        with np.errstate(invalid="ignore"):
            return np.where(np.isfinite(self.height), np.maximum(0.0, self.peak - self.height), np.nan)

    def advice(self) -> np.ndarray:
        cfg = self.cfg
        a = np.full(self.layer_index.shape, ADVICE_NONE, dtype=np.int8)
        seen = self.layer_index >= 0
        needs = seen & (self.layer_passes < cfg.target_passes)
        with np.errstate(invalid="ignore"):
            thick = needs & (self.thickness() > cfg.max_layer_m)
        a[seen] = ADVICE_DONE
        a[needs] = ADVICE_NEEDS_PASSES
        a[thick] = ADVICE_TOO_THICK
        return a

    def layer_history(self, iu: int, iv: int) -> list[dict]:
        """Earlier layers of one cell, oldest first (the last ``history_layers``), plus the
        current one (``current``: True). Times of closed layers are to the second."""
        c = int(iu) * self.grid.nv + int(iv)
        k = int(self.layer_index[c])
        out = []
        K = self.history_layers
        for j in range(max(0, k - K), max(k, 0)):
            sl = j % K
            out.append({"layer": j, "loose_m": float(self._h_loose[sl, c]), "settlement_m": float(self._h_settle[sl, c]),
                        "passes": int(self._h_passes[sl, c]), "start_ns": self._abs_ns(self._h_start_s[sl, c]),
                        "covered_ns": self._abs_ns(self._h_cover_s[sl, c]), "current": False})
        if k >= 0:
            out.append({"layer": k, "loose_m": float(self.thickness()[c]),
                        "settlement_m": float(self.settlement()[c]), "passes": int(self.layer_passes[c]),
                        "start_ns": int(self.layer_start_ns[c]), "covered_ns": None, "current": True})
        return out

    def volume_gain_m3(self) -> float:
        """Mapped volume gained this session: sum over cells seen since the session began of
        (surface now - surface when first seen in the session), inside the walls. A cell in the
        wall band (``ALERT_WALL_BAND_M`` from a wall face) counts the mean gain of the band next
        to it inwards in its row (the wall's top and face leak into its own surface); without a
        seen reference cell in that row it counts its own."""
        ok = self._inside & np.isfinite(self.session_base) & np.isfinite(self.height)
        gain = np.where(ok, self.height.astype(np.float64) - self.session_base, np.nan).reshape(self.grid.nu, self.grid.nv)
        for band, ref in self._gain_cols:
            r = gain[:, ref]
            n = np.isfinite(r).sum(axis=1)
            with np.errstate(invalid="ignore", divide="ignore"):
                mean = np.where(n > 0, np.nansum(r, axis=1) / np.maximum(n, 1), np.nan)
            b = gain[:, band]
            gain[:, band] = np.where(np.isfinite(b) & np.isfinite(mean)[:, None], mean[:, None], b)
        return float(np.nansum(gain) * self.grid.cell_area_m2)

    def loose_volume_m3(self) -> float:
        """Loose (peak) volume of the layers started this session, inside the walls: summed
        away from the wall band and scaled to the full width (the band's "layers" are partly
        wall tops; the layers there are those of the rest of the row)."""
        a = self.grid.cell_area_m2
        cur = self._alert_zone & (self.layer_index >= 1) & (self.layer_start_ns >= self.session_t0_ns)
        v = float(np.nansum(self.thickness()[cur].astype(np.float64))) + self._loose_closed_session
        return v * a * self._band_scale

    def alerts(self, t_ns: int) -> list[dict]:
        """Active compaction conditions: ``thick_layer`` and ``not_packed`` (area, centre)."""
        cfg = self.cfg
        g = self.grid
        out = []
        area = g.cell_area_m2
        inside = self._alert_zone

        def centre(mask):  # mean (u, v) of the cells in ``mask`` (no full-grid coordinate arrays)
            iu, iv = np.divmod(np.flatnonzero(mask), g.nv)
            return float(g.u0_m + (iu.mean() + 0.5) * g.cell_m), float(g.v0_m + (iv.mean() + 0.5) * g.cell_m)

        with np.errstate(invalid="ignore"):
            # only layers spread during this session are "freshly spread"
            thick = inside & (self.layer_index >= 1) & (self.thickness() > cfg.max_layer_m) & \
                (self.layer_passes < cfg.target_passes) & (self.layer_start_ns >= self.session_t0_ns)
        n = int(thick.sum())
        if n * area >= cfg.alert_min_area_m2:
            uc, vc = centre(thick)
            mx = float(np.nanmax(self.thickness()[thick]))
            out.append({"kind": "thick_layer", "severity": "error", "area_m2": n * area,
                        "u_m": uc, "v_m": vc, "max_m": mx,
                        "message": (f"Layer too thick: {n * area:.0f} m² spread more than "
                                    f"{cfg.max_layer_m * 100:.0f} cm (up to {mx * 100:.0f} cm) "
                                    f"around {uc:.0f} m. Spread thinner or pack it extra.")})
        limit_ns = int(cfg.not_packed_alert_min * 60e9)
        last = np.maximum(self.last_pass_ns, self.layer_start_ns)
        stale = inside & (self.layer_index >= 1) & (self.layer_passes < cfg.target_passes) & (t_ns - last > limit_ns)
        n = int(stale.sum())
        if n * area >= cfg.alert_min_area_m2:
            uc, vc = centre(stale)
            out.append({"kind": "not_packed", "severity": "warning", "area_m2": n * area,
                        "u_m": uc, "v_m": vc,
                        "message": (f"Not packed for {cfg.not_packed_alert_min:.0f} min: {n * area:.0f} m² of fresh "
                                    f"layer around {uc:.0f} m has fewer than {cfg.target_passes} passes.")})
        return out

    def most_in_need(self, block_m: float = 2.0, n: int = 5) -> list[dict]:
        """The ``n`` blocks (``block_m`` square) with the largest pass deficit on the current
        layer, worst first: centre (u, v), mean deficit in passes, and share too thick."""
        g = self.grid
        k = max(1, int(round(block_m / g.cell_m)))
        seen = (self.layer_index >= 0) & self._inside
        deficit = np.where(seen, np.maximum(0, self.cfg.target_passes - self.layer_passes.astype(np.int32)), 0)
        with np.errstate(invalid="ignore"):
            thick = seen & (self.thickness() > self.cfg.max_layer_m)
        nu, nv = g.nu, g.nv
        pu, pv = -nu % k, -nv % k

        def red(a):
            a = np.pad(a.reshape(nu, nv).astype(float), ((0, pu), (0, pv)))
            return a.reshape((nu + pu) // k, k, (nv + pv) // k, k).sum(axis=(1, 3))

        cnt, dsum, tsum = red(seen), red(deficit), red(thick)
        with np.errstate(invalid="ignore", divide="ignore"):
            mean = np.where(cnt >= 0.5 * k * k, dsum / cnt, 0.0)
        order = np.argsort(-mean, axis=None)[:n]
        out = []
        for flat in order:
            bu, bv = np.unravel_index(flat, mean.shape)
            if mean[bu, bv] <= 0:
                break
            out.append({"u_m": float(g.u0_m + (bu + 0.5) * k * g.cell_m), "v_m": float(g.v0_m + (bv + 0.5) * k * g.cell_m),
                        "deficit_passes": float(mean[bu, bv]), "thick_share": float(tsum[bu, bv] / cnt[bu, bv])})
        return out

    def summary(self, t_ns: int) -> dict:
        """Per-silo figures for the dashboard (JSON-ready)."""
        cfg = self.cfg
        area = self.grid.cell_area_m2
        seen = (self.layer_index >= 0) & self._inside
        a = self.advice()
        n_seen = int(seen.sum())
        done = int((seen & (a == ADVICE_DONE)).sum())
        cur = self.layer_passes[seen & (self.layer_index >= 1)]
        n_layers = self._closed_n + int(cur.size)
        mean_passes = (self._closed_passes + int(cur.sum())) / n_layers if n_layers else None
        th = self.thickness()[seen & self._alert_zone & (self.layer_index >= 1)]  # not the wall band
        return {
            "target_passes": cfg.target_passes, "max_layer_m": cfg.max_layer_m,
            "coverage_target": done / n_seen if n_seen else None,
            "area_done_m2": done * area,
            "area_needs_passes_m2": int((seen & (a == ADVICE_NEEDS_PASSES)).sum()) * area,
            "area_too_thick_m2": int((seen & (a == ADVICE_TOO_THICK)).sum()) * area,
            "area_seen_m2": n_seen * area,
            "mean_passes_per_layer": float(mean_passes) if mean_passes is not None else None,
            "mean_layer_thickness_m": float(np.nanmean(th)) if th.size and np.isfinite(th).any() else None,
            "layers_max": int(self.layer_index.max()) if n_seen else 0,
            "volume_gain_m3": self.volume_gain_m3(),
            "loose_volume_m3": self.loose_volume_m3(),
            "packing_s": self.packing_s,
            "most_in_need": self.most_in_need(),
            "alerts": self.alerts(t_ns),
        }

    def arrays(self) -> dict[str, np.ndarray]:
        """Layers for the snapshot, shaped (nu, nv)."""
        sh = (self.grid.nu, self.grid.nv)
        return {
            "layer_thickness_m": self.thickness().reshape(sh).astype(np.float32),
            "settlement_m": self.settlement().reshape(sh).astype(np.float32),
            "layer_passes": self.layer_passes.reshape(sh).copy(),
            "advice": self.advice().reshape(sh),
            "layer_index": self.layer_index.reshape(sh).copy(),
            "last_pass_ns": self.last_pass_ns.reshape(sh).copy(),
        }


__all__ = ["ADVICE_DONE", "ADVICE_LABELS", "ADVICE_NEEDS_PASSES", "ADVICE_NONE", "ADVICE_TOO_THICK",
           "HISTORY_LAYERS", "CompactionState", "PassCounter"]
