"""The tyres' contact height against the lidar, learnt online (docs/mapping.md, "Tyre contacts").

A tyre's contact height (:meth:`PassCounter.update`, the pose's ground plane under the tyre)
and the lidar do not measure the same height: the tyre's rut springs back when it has rolled
on, the pose's origin is a nominal rear-axle point on the ground (the tyres' loaded radius and
their sinking into loose crop are not known to a centimetre), and the front axle swings. So a
contact is fused only after subtracting an *offset* learnt from the lidar itself: on every cell
the lidar sees after a tyre crossed it, and before another crossing, the residual

    r = z_contact − z̄_lidar      (z̄_lidar: the inverse-variance mean of the scan points that
                                  fell in the cell after the contact)

is one sample; the offset of each axle (rear, front: they stand differently on the ground) is
the median of its last ``window_cells`` samples within ``gate_m`` (crop spread on the cell
between the pass and the sighting gives a large negative residual: excluded). The contacts
of an axle are fused once ``min_cells`` samples are in. The lidar's own error (range noise,
attitude) is in the samples too, so the corrected contacts agree with the lidar where it does
see — the map's reference stays the lidar's — and bring the sinking it cannot see.
"""

from __future__ import annotations

import collections

import numpy as np

from .. import geo
from .scan_points import Points

AXLES = ("rear", "front")


class ContactCalibration:
    """Per-axle offset of the tyres' contact heights against the lidar (module docstring).

    * :meth:`on_contacts` — cells a tyre just crossed, their raw contact heights and axle;
    * :meth:`on_points` — a fused scan's points; cells awaiting a sighting take them;
    * :meth:`offset` — the axle's offset, or None until ``min_cells`` samples are in.
    """

    def __init__(self, grid: geo.SiloGrid, *, min_cells: int = 300, window_cells: int = 20000,
                 gate_m: float = 0.15, min_points: int = 2):
        self.grid = grid
        self.min_cells = max(1, int(min_cells))
        self.window_cells = max(self.min_cells, int(window_cells))
        self.gate_m = float(gate_m)
        self.min_points = max(1, int(min_points))
        n = grid.nu * grid.nv
        self._cz = np.full(n, np.nan, dtype=np.float32)  # raw contact height awaiting a sighting
        self._ct = np.zeros(n, dtype=np.int64)  # its time
        self._front = np.zeros(n, dtype=bool)  # ... by a front tyre
        self._sw = np.zeros(n, dtype=np.float64)  # Σ 1/σ² of the points after the contact
        self._swz = np.zeros(n, dtype=np.float64)  # Σ z/σ²
        self._np = np.zeros(n, dtype=np.int32)  # points after the contact
        self._awaiting = 0
        self._res = [collections.deque(maxlen=self.window_cells) for _ in AXLES]
        self._offset: list[float | None] = [None, None]
        self._spread: list[float | None] = [None, None]
        self._fresh = [0, 0]  # samples since the median was last taken
        self.samples = [0, 0]  # residuals taken (within the gate), per axle
        self.gated = [0, 0]  # residuals outside the gate (crop spread, dust), per axle
        self.record: list | None = None  # diagnostics (bench --dump): (t_contact, t_seen, cells, z, r, front)

    def reset(self) -> None:
        """Forget the awaiting cells (the map was reset); the offsets are kept."""
        self._cz[:] = np.nan
        self._np[:] = 0
        self._awaiting = 0

    def on_contacts(self, cells: np.ndarray, z_m: np.ndarray, front: np.ndarray, t_ns: int) -> None:
        c = np.asarray(cells, dtype=np.int64).reshape(-1)
        if c.size == 0:
            return
        z = np.asarray(z_m, dtype=np.float64).reshape(-1)
        was = np.isfinite(self._cz[c])
        self._cz[c] = z
        self._ct[c] = int(t_ns)
        self._front[c] = np.asarray(front, dtype=bool).reshape(-1)
        self._sw[c] = 0.0
        self._swz[c] = 0.0
        self._np[c] = 0
        fin = np.isfinite(z)
        self._awaiting += int(np.count_nonzero(~was & fin)) - int(np.count_nonzero(was & ~fin))

    def on_points(self, pts: Points) -> int:
        """Take a scan's points in the cells awaiting a sighting; returns the samples taken."""
        if self._awaiting == 0 or len(pts) == 0:
            return 0
        g = self.grid
        iu, iv, ok = g.cell_of(g.site_to_silo(pts.xyz_site[:, :2]))
        c = iu[ok] * g.nv + iv[ok]
        t = pts.t_ns[ok]
        wait = np.isfinite(self._cz[c]) & (t > self._ct[c])
        if not wait.any():
            return 0
        c = c[wait]
        z = pts.xyz_site[ok, 2][wait]
        var = pts.var_z[ok][wait]
        w = 1.0 / np.where(np.isfinite(var) & (var > 0), var, np.inf)
        cells, inv = np.unique(c, return_inverse=True)
        self._sw[cells] += np.bincount(inv, weights=w)
        self._swz[cells] += np.bincount(inv, weights=w * z)
        self._np[cells] += np.bincount(inv).astype(np.int32)
        done = cells[(self._np[cells] >= self.min_points) & (self._sw[cells] > 0)]
        if done.size == 0:
            return 0
        r = self._cz[done].astype(np.float64) - self._swz[done] / self._sw[done]
        front = self._front[done]
        if self.record is not None:
            self.record.append((self._ct[done].copy(), int(pts.t_ns.max()), done, self._cz[done].copy(), r, front))
        self._cz[done] = np.nan
        self._np[done] = 0
        self._awaiting -= int(done.size)
        inside = np.abs(r) <= self.gate_m
        for a in (0, 1):
            sel = front == bool(a)
            self.gated[a] += int(np.count_nonzero(sel & ~inside))
            take = r[sel & inside]
            if take.size:
                self._res[a].extend(take.tolist())
                self.samples[a] += int(take.size)
                self._fresh[a] += int(take.size)
                # the median again after every tenth of the window (or until calibrated)
                if len(self._res[a]) >= self.min_cells and (
                        self._offset[a] is None or self._fresh[a] * 10 >= self.window_cells):
                    self._fresh[a] = 0
                    arr = np.fromiter(self._res[a], dtype=np.float64)
                    med = float(np.median(arr))
                    self._offset[a] = med
                    self._spread[a] = float(1.4826 * np.median(np.abs(arr - med)))  # MAD as sigma
        return int(done.size)

    def offset(self, front: bool) -> float | None:
        return self._offset[int(bool(front))]

    def offsets(self, front: np.ndarray) -> np.ndarray:
        """Per-cell offsets for an axle mask (NaN where that axle is not calibrated)."""
        o = np.array([np.nan if v is None else v for v in self._offset])
        return o[np.asarray(front, dtype=np.int64)]

    def status(self) -> dict:
        return {a: {"offset_m": self._offset[i], "spread_m": self._spread[i], "samples": self.samples[i],
                    "gated": self.gated[i], "calibrated": self._offset[i] is not None}
                for i, a in enumerate(AXLES)} | {"awaiting_cells": int(self._awaiting)}


__all__ = ["AXLES", "ContactCalibration"]
