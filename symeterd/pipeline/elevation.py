"""Elevation grid over the silo: inverse-variance fusion with change acceptance (DESIGN §6).

Per cell: height estimate h, its variance P, points fused, min/max of those points, time of
last observation. Unobserved cells hold NaN height (never zero: zero is a real floor height).

Each scan (:class:`~symeterd.pipeline.scan_points.Points`) is first reduced per cell to an
inverse-variance mean. The range noise of the points is independent, the pose part of their
variance (``Points.var_pose``) is shared by all points of the scan, so it is *not* averaged
down over the points::

    w_i = 1/σ_i²,   S = Σ w_i,   m = Σ w_i z_i / S,   σ_m² = 1/S + Σ w_i σ_pose,i² / S

Between observations the surface may change (settling, a layer, feed-out): the estimate's
variance follows a random walk, P ← P + q·Δt (``process_noise_m2_per_s``, Δt since the cell
was last seen), so a cell observed for long does not become deaf to new data. The scan mean
is then compared with the estimate, d = (m − h)/sqrt(P + σ_m²):

* |d| ≤ k (consistent): Kalman/inverse-variance update  P' = 1/(1/P + 1/σ_m²),
  h' = P' (h/P + m/σ_m²) — on a static surface with q = 0, P falls as 1/n;
* |d| > k (departure): the scan is *not* fused but held in a per-cell pending accumulator. A
  following departing scan of the cell that agrees with the pending mean (within k σ) joins
  it; one that does not restarts it; a consistent scan clears it. The cell is re-learnt from
  the pending data alone once ``confirm_scans`` agreeing pieces of evidence are in: its own
  departing scans, plus **support** from a neighbouring cell (8-neighbourhood) that departed,
  or was re-learnt, by the same step (within k σ) in an *earlier* scan no more than
  ``support_window_scans`` ago. A moving lidar line sees each 5 cm cell in only one or two
  scans per pass; with neighbour support a new layer is learnt as a front: the first row
  after two scans, every following row at its first sight. A single outlier scan (all its
  cells depart together, in the same scan) and isolated outlier points never touch the
  estimate; a real change is consistent across points, scans and neighbouring cells.

Wall faces: the lidar sees the inner faces of the concrete walls; points on them land, with
their horizontal noise, in the interior cells next to the face and would smear wall heights
(up to 3 m) into the volume. Inside cells whose centre is within ``wall_margin_m`` of an inner
wall face (side walls, and the back wall when present) take only points that are not above the
*lower envelope*: z ≤ min(z_min,scan + ``envelope_tol_m`` + 3σ_i, h_ref + ``wall_tol_m`` + 3σ),
where z_min,scan is the lowest point of this scan in the cell and h_ref the estimate of the
nearest interior cell outside the band (when known; interior cells are updated first in each
scan, so a new layer reaches the band one scan after the interior). The first term handles a scan that
sees the wall foot and the face in one cell; the second a scan that sees only the face there
(a tilted scan plane cuts the face along a slanted line through many band cells); while the
reference is unknown the band cell takes no points at all (a scan may see only the wall face
or top there: the band follows its interior). Silage
heaped against the wall higher than ``wall_tol_m`` above the surface 0.2 m inwards is clipped
in the band — a deliberate, bounded bias in a strip whose volume share is small.
"""

from __future__ import annotations

import numpy as np

from .. import geo
from .scan_points import Points


class ElevationGrid:
    def __init__(
        self,
        grid: geo.SiloGrid,
        *,
        k_sigma: float = 3.0,
        confirm_scans: int = 2,
        wall_margin_m: float = 0.2,
        wall_tol_m: float = 0.15,
        envelope_tol_m: float = 0.02,
        process_noise_m2_per_s: float = 0.0,
        support_window_scans: int = 40,
    ):
        self.grid = grid
        self.q = float(process_noise_m2_per_s)
        self.support_window_scans = int(support_window_scans)
        self.k_sigma = float(k_sigma)
        self.confirm_scans = max(1, int(confirm_scans))
        self.wall_margin_m = float(wall_margin_m)
        self.wall_tol_m = float(wall_tol_m)
        self.envelope_tol_m = float(envelope_tol_m)
        self._nc = grid.nu * grid.nv
        self._band_ref = self._make_band_ref()
        self.reset()

    def reset(self) -> None:
        nc = self._nc
        self._h = np.full(nc, np.nan)
        self._var = np.full(nc, np.nan)
        self._count = np.zeros(nc, dtype=np.int32)
        self._zmin = np.full(nc, np.nan)
        self._zmax = np.full(nc, np.nan)
        self._last = np.zeros(nc, dtype=np.int64)
        self._p_sw = np.zeros(nc)
        self._p_swz = np.zeros(nc)
        self._p_n = np.zeros(nc, dtype=np.int16)
        self._p_count = np.zeros(nc, dtype=np.int32)
        self._p_min = np.full(nc, np.inf)
        self._p_max = np.full(nc, -np.inf)
        # latest departure seen in each cell (pending or re-learnt): scan number, step, variance
        self._dep_scan = np.full(nc, -(1 << 30), dtype=np.int32)
        self._dep_d = np.zeros(nc, dtype=np.float32)
        self._dep_var = np.zeros(nc, dtype=np.float32)
        self.scans = 0
        self.points_fused = 0
        self.points_outside = 0
        self.points_wall = 0
        self.points_pending = 0
        self.cells_relearnt = 0

    def _make_band_ref(self) -> np.ndarray:
        """Flat index of each wall-band cell's reference interior cell, −1 off the band."""
        g = self.grid
        c, m = g.cell_m, self.wall_margin_m
        uc = g.u0_m + (np.arange(g.nu) + 0.5) * c
        vc = g.v0_m + (np.arange(g.nv) + 0.5) * c
        half = g.width_m / 2
        U, V = np.meshgrid(uc, vc, indexing="ij")
        inside = g.inside_mask()
        ref = np.full((g.nu, g.nv), -1, dtype=np.int64)
        iv_ok = np.flatnonzero(np.abs(vc) <= half - m)
        u_hi = g.length_m - m if g.back_wall else g.length_m
        iu_ok = np.flatnonzero((uc > 0) & (uc <= u_hi))
        if m <= 0 or iv_ok.size == 0 or iu_ok.size == 0:
            return ref.ravel()
        band_side = inside & (np.abs(V) > half - m)
        band_back = inside & (U > u_hi) if g.back_wall else np.zeros_like(inside)
        band = band_side | band_back
        map_iv = iv_ok[np.argmin(np.abs(vc[iv_ok][None, :] - vc[:, None]), axis=1)]
        map_iu = iu_ok[np.argmin(np.abs(uc[iu_ok][None, :] - uc[:, None]), axis=1)]
        IU, IV = np.meshgrid(np.arange(g.nu), np.arange(g.nv), indexing="ij")
        r_iu = np.where(band_back, map_iu[IU], IU)
        r_iv = np.where(band_side, map_iv[IV], IV)
        ref[band] = (r_iu * g.nv + r_iv)[band]
        return ref.ravel()

    @property
    def wall_band_mask(self) -> np.ndarray:
        return (self._band_ref >= 0).reshape(self.grid.nu, self.grid.nv)

    # ------------------------------------------------------------------ fusion

    def update(self, points: Points) -> int:
        """Fuse one scan's points; returns how many points were fused into estimates."""
        self.scans += 1
        xyz = np.asarray(points.xyz_site, dtype=np.float64)
        if xyz.shape[0] == 0:
            return 0
        g = self.grid
        var = np.asarray(points.var_z, dtype=np.float64)
        vp = points.var_pose
        vp = np.zeros(var.shape) if vp is None else np.asarray(vp, dtype=np.float64)
        finite = np.isfinite(xyz).all(axis=1) & np.isfinite(var) & (var > 0)
        if not finite.all():
            xyz = np.where(finite[:, None], xyz, 0.0)  # placeholder, masked out below
        iu, iv, ok = g.cell_of(g.site_to_silo(xyz))
        z = xyz[:, 2]
        ok &= finite
        self.points_outside += int(xyz.shape[0] - np.count_nonzero(ok))
        if not ok.any():
            return 0
        flat = (iu * g.nv + iv)[ok]
        order = np.argsort(flat, kind="stable")
        flat = flat[order]
        z = z[ok][order]
        var = var[ok][order]
        vp = vp[ok][order]
        t = np.asarray(points.t_ns, dtype=np.int64)[ok][order]
        starts = np.flatnonzero(np.r_[True, flat[1:] != flat[:-1]])
        band_group = self._band_ref[flat[starts]] >= 0
        fused = 0
        # interior cells first, so the wall band below compares with this scan's interior
        if not band_group.any():
            fused += self._reduce_and_fuse(flat, z, var, vp, t, starts, None, None)
        else:
            if not band_group.all():
                fused += self._reduce_and_fuse(flat, z, var, vp, t, starts, ~band_group, None)
            fused += self._reduce_and_fuse(flat, z, var, vp, t, starts, band_group, self._band_keep)
        return fused

    def _band_keep(self, flat: np.ndarray, z: np.ndarray, var: np.ndarray, starts: np.ndarray) -> np.ndarray:
        """Lower-envelope rule for wall-band points (module docstring)."""
        sizes = np.diff(np.r_[starts, flat.size])
        zmin_pt = np.repeat(np.minimum.reduceat(z, starts), sizes)
        lim = zmin_pt + self.envelope_tol_m + 3.0 * np.sqrt(var)
        r = self._band_ref[flat]
        href, vref = self._h[r], self._var[r]
        known = np.isfinite(href)
        lim_ref = href + self.wall_tol_m + 3.0 * np.sqrt(var + np.where(known, vref, 0.0))
        keep = known & (z <= np.minimum(lim, lim_ref))
        self.points_wall += int(keep.size - np.count_nonzero(keep))
        return keep

    def _reduce_and_fuse(self, flat, z, var, vp, t, starts, groups, keep_fn) -> int:
        """Per-cell sums over the selected groups of the sorted points, then the cell update."""
        if groups is not None and not groups.all():
            sizes = np.diff(np.r_[starts, flat.size])
            pt = np.repeat(groups, sizes)
            flat, z, var, vp, t = flat[pt], z[pt], var[pt], vp[pt], t[pt]
            starts = np.r_[0, np.cumsum(sizes[groups])[:-1]]
        keep = keep_fn(flat, z, var, starts) if keep_fn is not None else None
        w = 1.0 / var if keep is None else np.where(keep, 1.0 / var, 0.0)
        sw = np.add.reduceat(w, starts)
        swz = np.add.reduceat(w * z, starts)
        swp = np.add.reduceat(w * vp, starts)
        tmax = np.maximum.reduceat(t, starts)
        cells = flat[starts]
        if keep is None:
            n = np.diff(np.r_[starts, flat.size]).astype(np.int32)
            zlo = np.minimum.reduceat(z, starts)
            zhi = np.maximum.reduceat(z, starts)
        else:
            n = np.add.reduceat(keep.astype(np.int32), starts)
            zlo = np.minimum.reduceat(np.where(keep, z, np.inf), starts)
            zhi = np.maximum.reduceat(np.where(keep, z, -np.inf), starts)
            sel = sw > 0
            if not sel.all():
                cells, sw, swz, swp, n, zlo, zhi, tmax = (a[sel] for a in (cells, sw, swz, swp, n, zlo, zhi, tmax))
        if cells.size == 0:
            return 0
        return self._fuse_cells(cells, sw, swz, swp, n, zlo, zhi, tmax)

    def _fuse_cells(self, cells, sw, swz, swp, n, zlo, zhi, tmax) -> int:
        k = self.k_sigma
        m = swz / sw
        vs = (1.0 + swp) / sw  # 1/S + the (shared) pose variance
        wm = 1.0 / vs  # weight of this scan's mean
        h = self._h[cells]
        P = self._var[cells]
        new = np.isnan(h)
        if self.q > 0:
            last = self._last[cells]
            dt = np.maximum(tmax - last, 0) * 1e-9
            P = P + self.q * np.where(last > 0, dt, 0.0)
        with np.errstate(invalid="ignore"):
            dev = np.abs(m - h) / np.sqrt(P + vs)
        consistent = ~new & (dev <= k)
        depart = ~new & ~consistent
        self._last[cells] = np.maximum(self._last[cells], tmax)
        fused = 0

        # first observation: the scan is the estimate
        c = cells[new]
        if c.size:
            self._h[c], self._var[c], self._count[c] = m[new], vs[new], n[new]
            self._zmin[c], self._zmax[c] = zlo[new], zhi[new]
            fused += int(n[new].sum())

        # consistent: inverse-variance update
        c = cells[consistent]
        if c.size:
            Pc = P[consistent]
            Pn = 1.0 / (1.0 / Pc + wm[consistent])
            self._h[c] = Pn * (h[consistent] / Pc + m[consistent] * wm[consistent])
            self._var[c] = Pn
            self._count[c] += n[consistent]
            self._zmin[c] = np.minimum(self._zmin[c], zlo[consistent])
            self._zmax[c] = np.maximum(self._zmax[c], zhi[consistent])
            fused += int(n[consistent].sum())
        pend_clear = cells[new | consistent]
        self._clear_pending(pend_clear)
        self._dep_scan[pend_clear] = -(1 << 30)

        # departure: pending accumulator, re-learn after confirm_scans agreeing scans
        c = cells[depart]
        if c.size:
            md, vsd = m[depart], vs[depart]
            swd, swzd = wm[depart], md * wm[depart]
            d_step = md - h[depart]
            v_step = vsd + P[depart]
            support = self._neighbour_support(c, d_step, v_step)
            pn = self._p_n[c]
            psw = self._p_sw[c]
            with np.errstate(invalid="ignore", divide="ignore"):
                pm = self._p_swz[c] / psw
                agree = (pn > 0) & (np.abs(md - pm) <= k * np.sqrt(1.0 / psw + vsd))
            self._p_sw[c] = np.where(agree, psw, 0.0) + swd
            self._p_swz[c] = np.where(agree, self._p_swz[c], 0.0) + swzd
            self._p_count[c] = np.where(agree, self._p_count[c], 0) + n[depart]
            self._p_min[c] = np.minimum(np.where(agree, self._p_min[c], np.inf), zlo[depart])
            self._p_max[c] = np.maximum(np.where(agree, self._p_max[c], -np.inf), zhi[depart])
            self._p_n[c] = np.where(agree, pn + 1, 1)
            self._dep_scan[c] = self.scans
            self._dep_d[c] = d_step
            self._dep_var[c] = v_step
            done = (self._p_n[c] + support) >= self.confirm_scans
            self.points_pending += int(n[depart][~done].sum())
            r = c[done]
            if r.size:
                self._h[r] = self._p_swz[r] / self._p_sw[r]
                self._var[r] = 1.0 / self._p_sw[r]
                self._count[r] = self._p_count[r]
                self._zmin[r] = self._p_min[r]
                self._zmax[r] = self._p_max[r]
                fused += int(n[depart][done].sum())
                self.cells_relearnt += int(r.size)
                self._clear_pending(r)
        self.points_fused += fused
        return fused

    _NB = ((-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1))

    def _neighbour_support(self, c: np.ndarray, d: np.ndarray, v: np.ndarray) -> np.ndarray:
        """1 where a neighbour of cell c departed by the same step (within k σ) in an earlier
        scan of the support window (read before this scan's departures are recorded)."""
        g = self.grid
        nv = g.nv
        iu, iv = np.divmod(c, nv)
        best = np.zeros(c.size, dtype=bool)
        lo = self.scans - self.support_window_scans
        k2 = self.k_sigma ** 2
        for du, dv in self._NB:
            ju, jv = iu + du, iv + dv
            inb = (ju >= 0) & (ju < g.nu) & (jv >= 0) & (jv < nv)
            j = np.where(inb, ju * nv + jv, 0)
            s = self._dep_scan[j]
            ok = inb & (s >= lo) & (s < self.scans)
            if not ok.any():
                continue
            dd = d - self._dep_d[j]
            best |= ok & (dd * dd <= k2 * (v + self._dep_var[j])) & (np.sign(d) == np.sign(self._dep_d[j]))
        return best.astype(np.int16)

    def _clear_pending(self, c: np.ndarray) -> None:
        if c.size:
            self._p_n[c] = 0
            self._p_sw[c] = 0.0
            self._p_swz[c] = 0.0
            self._p_count[c] = 0
            self._p_min[c] = np.inf
            self._p_max[c] = -np.inf

    # ------------------------------------------------------------------ read-out

    def snapshot_arrays(self) -> dict[str, np.ndarray]:
        """Copies of the layers, shaped (nu, nv): height_m, variance_m2, count, min_m, max_m,
        last_seen_ns (0 = never). Height/variance/min/max are NaN where never observed."""
        sh = (self.grid.nu, self.grid.nv)
        return {
            "height_m": self._h.reshape(sh).copy(),
            "variance_m2": self._var.reshape(sh).copy(),
            "count": self._count.reshape(sh).copy(),
            "min_m": self._zmin.reshape(sh).copy(),
            "max_m": self._zmax.reshape(sh).copy(),
            "pending": (self._p_n > 0).reshape(sh).copy(),
            "last_seen_ns": self._last.reshape(sh).copy(),
        }

    def height_at(self, iu: int, iv: int) -> float:
        return float(self._h[iu * self.grid.nv + iv])

    def variance_at(self, iu: int, iv: int) -> float:
        return float(self._var[iu * self.grid.nv + iv])


__all__ = ["ElevationGrid"]
