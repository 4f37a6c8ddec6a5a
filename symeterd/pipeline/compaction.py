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
(forwards <-> reverse, the sign of the step along the heading) starts a new traversal too: a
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
in between is unknown.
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
        self._s_last = np.full(self.grid.nu * self.grid.nv, np.nan)
        self._trav_last = np.full(self.grid.nu * self.grid.nv, -1, dtype=np.int64)
        self.traversal = 0
        self._direction = 0  # +1 forwards, -1 reversing, 0 unknown
        self.odometer_m = 0.0
        self._last_xy: np.ndarray | None = None
        self._last_heading = 0.0
        self.jumps = 0

    def update(self, pose: Pose) -> int:
        """Process one pose; returns the number of cells that got a new pass."""
        p = np.asarray(pose.position_m, dtype=float)
        if not (np.all(np.isfinite(p)) and np.all(np.isfinite(pose.quat_wxyz))):
            return 0
        xy = p[:2].copy()
        hd = _heading(np.asarray(pose.quat_wxyz, dtype=float))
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
        if step >= self.min_step_m and abs(along) > 0.5 * step:
            direction = 1 if along > 0 else -1
            if self._direction and direction != self._direction:
                self.traversal += 1
            self._direction = direction
        travel = step + self._half_track * abs(turn)
        self.odometer_m += travel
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
        return int(nc.size)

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


__all__ = ["PassCounter"]
