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


_NO_SCAN = -(1 << 30)
SPAN_WEIGHT = 0.5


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
        batch_scans: int = 1,
    ):
        self.batch_scans = max(1, int(batch_scans))
        self._queue: list[Points] = []
        self.grid = grid
        self.q = float(process_noise_m2_per_s)
        self.support_window_scans = int(support_window_scans)
        self.k_sigma = float(k_sigma)
        self.confirm_scans = max(1, int(confirm_scans))
        self.wall_margin_m = float(wall_margin_m)
        self.wall_tol_m = float(wall_tol_m)
        self.envelope_tol_m = float(envelope_tol_m)
        self._nc = grid.nu * grid.nv
        self._band_ref = self._make_band_ref().astype(np.int32)
        self._is_band = self._band_ref >= 0
        self._ua, self._va = grid.u_axis, grid.v_axis
        self._inv_c = 1.0 / grid.cell_m
        self.reset()

    def reset(self) -> None:
        self._queue = []
        nc = self._nc
        f32 = np.float32
        self._h = np.full(nc, np.nan, dtype=np.float64)
        self._var = np.full(nc, np.nan, dtype=np.float64)
        self._count = np.zeros(nc, dtype=np.int32)
        self._zmin = np.full(nc, np.nan, dtype=f32)
        self._zmax = np.full(nc, np.nan, dtype=f32)
        self._last = np.zeros(nc, dtype=np.int64)
        # pending accumulator (valid where _p_n > 0; the other fields are restarted, not cleared)
        self._p_sw = np.zeros(nc, dtype=f32)
        self._p_swz = np.zeros(nc, dtype=f32)
        self._p_n = np.zeros(nc, dtype=np.uint8)
        self._p_count = np.zeros(nc, dtype=np.int32)
        self._p_min = np.full(nc, np.inf, dtype=f32)
        self._p_max = np.full(nc, -np.inf, dtype=f32)
        # latest departure seen in each cell (pending or re-learnt): scan number, step, variance
        self._dep_scan = np.full(nc, _NO_SCAN, dtype=np.int32)
        self._dep_d = np.zeros(nc, dtype=f32)
        self._dep_var = np.zeros(nc, dtype=f32)
        self.scans = 0
        self.points_fused = 0
        self.points_outside = 0
        self.points_wall = 0
        self.points_pending = 0
        self.cells_relearnt = 0

    @property
    def nbytes(self) -> int:
        """Bytes held by the per-cell state (the grid's memory)."""
        return sum(a.nbytes for a in (self._h, self._var, self._count, self._zmin, self._zmax, self._last,
                                      self._p_sw, self._p_swz, self._p_n, self._p_count, self._p_min, self._p_max,
                                      self._dep_scan, self._dep_d, self._dep_var, self._band_ref, self._is_band))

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
    #
    # One scan = one pass over its points: the cell of every point (flat index), one stable
    # sort by cell, per-cell sums with one ``reduceat`` over a stacked (3, N) array, then the
    # cell update vectorised over the touched cells only. The departure / pending / support
    # logic runs only when some cell of the scan departs.

    def update(self, points: Points) -> int:
        """Fuse one scan's points; returns how many points were fused into estimates (with
        ``batch_scans`` > 1 the scan is queued and the return counts the batch fused now)."""
        if self.batch_scans <= 1:
            return self._fuse_batch([points])
        self._queue.append(points)
        return self.flush() if len(self._queue) >= self.batch_scans else 0

    def flush(self) -> int:
        """Fuse the queued scans (the read-outs call this first)."""
        if not self._queue:
            return 0
        q, self._queue = self._queue, []
        return self._fuse_batch(q)

    def _fuse_batch(self, batch: list[Points]) -> int:
        sc0 = self.scans + 1
        self.scans += len(batch)
        batch = [p for p in batch if p.xyz_site.shape[0]]
        if not batch:
            return 0
        if len(batch) == 1:
            p = batch[0]
            xyz, var, t = p.xyz_site, np.asarray(p.var_z, dtype=np.float64), np.asarray(p.t_ns, dtype=np.int64)
            vp = np.zeros(var.shape) if p.var_pose is None else np.asarray(p.var_pose, dtype=np.float64)
            sc = None
        else:
            xyz = np.concatenate([p.xyz_site for p in batch])
            var = np.concatenate([p.var_z for p in batch]).astype(np.float64, copy=False)
            t = np.concatenate([p.t_ns for p in batch]).astype(np.int64, copy=False)
            vp = np.concatenate([np.zeros(len(p)) if p.var_pose is None else p.var_pose for p in batch])
            sizes = [len(p) for p in batch]
            sc = np.repeat(np.arange(len(batch), dtype=np.int64), sizes)
        npt = xyz.shape[0]
        x, y, z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
        fu = (x * self._ua[0] + y * self._ua[1] - self.grid.u0_m) * self._inv_c
        fv = (x * self._va[0] + y * self._va[1] - self.grid.v0_m) * self._inv_c
        with np.errstate(invalid="ignore"):
            ok = (fu >= 0) & (fu < self.grid.nu) & (fv >= 0) & (fv < self.grid.nv) & (var > 0) & (var < np.inf)
            ok &= np.isfinite(z)
        n_ok = int(np.count_nonzero(ok))
        self.points_outside += npt - n_ok
        if n_ok == 0:
            return 0
        if n_ok < npt:
            idx = np.flatnonzero(ok)
            fu, fv, z, var, vp, t = fu[idx], fv[idx], z[idx], var[idx], vp[idx], t[idx]
            if sc is not None:
                sc = sc[idx]
        flat = fu.astype(np.int64) * self.grid.nv + fv.astype(np.int64)  # fu, fv >= 0: trunc = floor
        band = self._is_band[flat]
        if not band.any():
            return self._reduce_and_fuse(flat, z, var, vp, t, sc, sc0, len(batch), False)
        # interior cells first, so the wall band below compares with this batch's interior
        fused = 0
        if not band.all():
            inn = ~band
            fused += self._reduce_and_fuse(flat[inn], z[inn], var[inn], vp[inn], t[inn],
                                           None if sc is None else sc[inn], sc0, len(batch), False)
        return fused + self._reduce_and_fuse(flat[band], z[band], var[band], vp[band], t[band],
                                             None if sc is None else sc[band], sc0, len(batch), True)

    @staticmethod
    def _starts(flat: np.ndarray) -> np.ndarray:
        brk = np.flatnonzero(flat[1:] != flat[:-1])
        starts = np.empty(brk.size + 1, dtype=np.intp)
        starts[0] = 0
        np.add(brk, 1, out=starts[1:])
        return starts

    def _band_keep(self, flat: np.ndarray, z: np.ndarray, var: np.ndarray, starts: np.ndarray) -> np.ndarray:
        """Lower-envelope rule for wall-band points (module docstring)."""
        sizes = np.diff(np.append(starts, flat.size))
        zmin_pt = np.repeat(np.minimum.reduceat(z, starts), sizes)
        sig3 = 3.0 * np.sqrt(var)
        lim = zmin_pt + self.envelope_tol_m + sig3
        r = self._band_ref[flat]
        href, vref = self._h[r], self._var[r]
        known = np.isfinite(href)
        lim_ref = href + self.wall_tol_m + 3.0 * np.sqrt(var + np.where(known, vref, 0.0))
        with np.errstate(invalid="ignore"):
            keep = known & (z <= np.minimum(lim, lim_ref))
        self.points_wall += int(keep.size - np.count_nonzero(keep))
        return keep

    def _reduce_and_fuse(self, flat, z, var, vp, t, sc, sc0: int, nb: int, band: bool) -> int:
        """Per-(cell, scan) sums over the points (one sort), then the cell update in rounds:
        round r takes every cell's r-th scan of the batch, so each cell sees its scans in order."""
        key = flat if sc is None else flat * nb + sc
        if key.size > 1:
            order = np.argsort(key, kind="stable")
            key, flat, z, var, vp, t = key[order], flat[order], z[order], var[order], vp[order], t[order]
        starts = self._starts(key)
        if band:
            keep = self._band_keep(flat, z, var, starts)
            if not keep.all():
                key, flat, z, var, vp, t = key[keep], flat[keep], z[keep], var[keep], vp[keep], t[keep]
                if flat.size == 0:
                    return 0
                starts = self._starts(key)
        npt = flat.size
        A = np.empty((3, npt))
        np.divide(1.0, var, out=A[0])
        np.multiply(A[0], z, out=A[1])
        np.multiply(A[0], vp, out=A[2])
        sw, swz, swp = np.add.reduceat(A, starts, axis=1)
        zlo = np.minimum.reduceat(z, starts)
        zhi = np.maximum.reduceat(z, starts)
        tmax = np.maximum.reduceat(t, starts)
        n = np.diff(np.append(starts, npt)).astype(np.int32)
        cells = flat[starts]
        if sc is None:
            return self._fuse_cells(cells, sw, swz, swp, n, zlo, zhi, tmax, sc0)
        scan_no = (key[starts] - cells * nb) + sc0
        return self._fuse_batch_groups(cells, scan_no, sw, swz, swp, n, zlo, zhi, tmax)

    def _fuse_batch_groups(self, cells, scan_no, sw, swz, swp, n, zlo, zhi, tmax) -> int:
        """Several scans per cell (groups sorted by cell, then scan). A cell whose every scan of
        the batch is consistent with its estimate at the start of the batch (for a new cell:
        with its first scan) is updated once with the summed weights, which equals the
        sequential inverse-variance updates (up to the random walk between the scans of the
        batch, q·Δt over < 1 s). Cells with a departing scan are replayed scan by scan (rounds)."""
        k2 = self.k_sigma * self.k_sigma
        ng = cells.size
        first = np.empty(ng, dtype=bool)
        first[0] = True
        np.not_equal(cells[1:], cells[:-1], out=first[1:])
        fidx = np.flatnonzero(first)
        cid = np.cumsum(first) - 1
        uc = cells[fidx]
        m = swz / sw
        vs = (1.0 + swp) / sw
        wm = sw / (1.0 + swp)
        h0c = self._h[uc]
        P0c = self._var[uc]
        last0c = self._last[uc]
        newc = np.isnan(h0c)
        new = newc[cid]
        href = np.where(new, m[fidx][cid], h0c[cid])
        last0 = last0c[cid]
        if self.q > 0:
            Pref = P0c[cid] + (self.q * 1e-9) * (np.maximum(tmax - last0, 0) * (last0 > 0))
        else:
            Pref = P0c[cid]
        Pref = np.where(new, vs[fidx][cid], Pref)
        dm = m - href
        with np.errstate(invalid="ignore"):
            bad = ~(dm * dm <= k2 * (Pref + vs))
        badc = np.logical_or.reduceat(bad, fidx)
        fused = 0
        simple = ~badc
        if simple.any():
            # per-cell sums; a new cell's first scan is its starting estimate, not an update
            wx = np.where(first & new, 0.0, wm)
            W = np.add.reduceat(wx, fidx)
            S = np.add.reduceat(wx * dm, fidx)  # Σ w_j (m_j − h_ref)
            N = np.add.reduceat(n, fidx)
            ZL = np.minimum.reduceat(zlo, fidx)
            ZH = np.maximum.reduceat(zhi, fidx)
            TM = np.maximum.reduceat(tmax, fidx)
            i = np.flatnonzero(simple)
            c = uc[i]
            W, S, N, ZL, ZH, TM = W[i], S[i], N[i], ZL[i], ZH[i], TM[i]
            nw = newc[i]
            fi = fidx[i]
            P0 = P0c[i]
            span = 0.0
            if self.q > 0:
                # random walk up to the cell's first scan of the batch before the update; the
                # walk between its scans of the batch (span) after it, at half weight (the
                # sequential filter shrinks the early part of it, not the late part)
                l0 = last0c[i]
                TF = np.minimum.reduceat(tmax, fidx)[i]
                P0 = P0 + (self.q * 1e-9) * (np.maximum(TF - l0, 0) * (l0 > 0))
                span = (self.q * 1e-9 * SPAN_WEIGHT) * np.maximum(TM - TF, 0)
            Pstart = np.where(nw, vs[fi], P0)
            hstart = np.where(nw, m[fi], h0c[i])
            with np.errstate(invalid="ignore", divide="ignore"):
                Pn = np.where(W > 0, 1.0 / (1.0 / Pstart + W), Pstart)
                self._h[c] = hstart + Pn * S
            Pn = Pn + span
            self._var[c] = Pn
            self._count[c] = np.where(nw, N, self._count[c] + N)
            self._zmin[c] = np.fmin(self._zmin[c], ZL)
            self._zmax[c] = np.fmax(self._zmax[c], ZH)
            self._last[c] = np.maximum(last0c[i], TM)
            self._p_n[c] = 0
            self._dep_scan[c] = _NO_SCAN
            fused = int(N.sum())
            self.points_fused += fused
        if badc.any():
            g = np.flatnonzero(badc[cid])
            gf = first[g]
            ar = np.arange(g.size)
            rank = ar - np.maximum.accumulate(np.where(gf, ar, 0))
            order = np.argsort(rank, kind="stable")
            lo = 0
            for hi in np.cumsum(np.bincount(rank)):
                i = g[order[lo:hi]]
                fused += self._fuse_cells(cells[i], sw[i], swz[i], swp[i], n[i], zlo[i], zhi[i], tmax[i], scan_no[i])
                lo = hi
        return fused

    def _fuse_cells(self, cells, sw, swz, swp, n, zlo, zhi, tmax, scan_no) -> int:
        k2 = self.k_sigma * self.k_sigma
        m = swz / sw
        vs = (1.0 + swp) / sw  # 1/S + the (shared) pose variance
        wm = sw / (1.0 + swp)  # weight of this scan's mean
        h = self._h[cells]
        P = self._var[cells]
        last = self._last[cells]
        if self.q > 0:
            P = P + (self.q * 1e-9) * (np.maximum(tmax - last, 0) * (last > 0))
        self._last[cells] = np.maximum(last, tmax)
        dm = m - h
        new = np.isnan(h)
        with np.errstate(invalid="ignore"):
            fus = new | (dm * dm <= k2 * (P + vs))  # first observation or consistent (|d| <= k)
        all_fus = bool(fus.all())
        if all_fus:
            c, nf, mf, vsf, wmf, hf, Pf, newf, zlof, zhif = cells, n, m, vs, wm, h, P, new, zlo, zhi
        else:
            i = np.flatnonzero(fus)
            c, nf, mf, vsf, wmf, hf, Pf, newf, zlof, zhif = (a[i] for a in (cells, n, m, vs, wm, h, P, new, zlo, zhi))
        fused = 0
        if c.size:
            # first observation: the scan is the estimate; consistent: inverse-variance update
            with np.errstate(invalid="ignore", divide="ignore"):
                Pn = np.where(newf, vsf, 1.0 / (1.0 / Pf + wmf))
                self._h[c] = np.where(newf, mf, Pn * (hf / Pf + mf * wmf))
            self._var[c] = Pn
            self._count[c] = np.where(newf, nf, self._count[c] + nf)
            self._zmin[c] = np.fmin(self._zmin[c], zlof)
            self._zmax[c] = np.fmax(self._zmax[c], zhif)
            self._p_n[c] = 0
            self._dep_scan[c] = _NO_SCAN
            fused = int(nf.sum())
        if not all_fus:
            i = np.flatnonzero(~fus)
            sn = scan_no if np.isscalar(scan_no) else scan_no[i]
            fused += self._depart(cells[i], m[i], vs[i], wm[i], h[i], P[i], n[i], zlo[i], zhi[i], sn)
        self.points_fused += fused
        return fused

    def _depart(self, c, md, vsd, wmd, hd, Pd, nd, zlod, zhid, scan_no) -> int:
        """Departing scans: pending accumulator, re-learn after ``confirm_scans`` agreeing pieces."""
        k2 = self.k_sigma * self.k_sigma
        d_step = md - hd
        v_step = vsd + Pd
        # record this scan's departures first: the support test counts earlier scans only
        self._dep_scan[c] = scan_no
        self._dep_d[c] = d_step
        self._dep_var[c] = v_step
        support = self._neighbour_support(c, d_step, v_step, scan_no)
        pn = self._p_n[c]
        psw = self._p_sw[c].astype(np.float64)
        pswz = self._p_swz[c].astype(np.float64)
        with np.errstate(invalid="ignore", divide="ignore"):
            dp = md - pswz / psw
            agree = (pn > 0) & (dp * dp <= k2 * (1.0 / psw + vsd))
        psw = np.where(agree, psw, 0.0) + wmd
        pswz = np.where(agree, pswz, 0.0) + md * wmd
        pcnt = np.where(agree, self._p_count[c], 0) + nd
        pmin = np.minimum(np.where(agree, self._p_min[c], np.inf), zlod)
        pmax = np.maximum(np.where(agree, self._p_max[c], -np.inf), zhid)
        pn = np.where(agree, np.minimum(pn.astype(np.int32) + 1, 255), 1)
        done = (pn + support) >= self.confirm_scans
        fused = 0
        if done.all():
            r = c
            self._p_n[c] = 0
        else:
            w = ~done
            cw = c[w]
            self._p_sw[cw] = psw[w]
            self._p_swz[cw] = pswz[w]
            self._p_count[cw] = pcnt[w]
            self._p_min[cw] = pmin[w]
            self._p_max[cw] = pmax[w]
            self._p_n[cw] = pn[w]
            self.points_pending += int(nd[w].sum())
            r = c[done]
            self._p_n[r] = 0
        if r.size:
            self._h[r] = (pswz / psw)[done]
            self._var[r] = (1.0 / psw)[done]
            self._count[r] = pcnt[done]
            self._zmin[r] = pmin[done]
            self._zmax[r] = pmax[done]
            fused = int(nd[done].sum())
            self.cells_relearnt += int(r.size)
        return fused

    _NB_DU = np.array([-1, -1, -1, 0, 0, 1, 1, 1])[:, None]
    _NB_DV = np.array([-1, 0, 1, -1, 1, -1, 0, 1])[:, None]

    def _neighbour_support(self, c: np.ndarray, d: np.ndarray, v: np.ndarray, scan_no) -> np.ndarray:
        """1 where a neighbour of cell c departed by the same step (within k σ) in an earlier
        scan of the support window (read before this scan's departures are recorded); the
        8-neighbourhood as one (8, n) gather."""
        g = self.grid
        iu, iv = np.divmod(c, g.nv)
        ju = iu[None, :] + self._NB_DU
        jv = iv[None, :] + self._NB_DV
        inb = (ju >= 0) & (ju < g.nu) & (jv >= 0) & (jv < g.nv)
        j = np.where(inb, ju * g.nv + jv, 0)
        s = self._dep_scan[j]
        ok = inb & (s >= scan_no - self.support_window_scans) & (s < scan_no)
        if not ok.any():
            return np.zeros(c.size, dtype=np.int16)
        dj = self._dep_d[j]
        dd = d[None, :] - dj
        ok &= (dd * dd <= (self.k_sigma ** 2) * (v[None, :] + self._dep_var[j])) & (d[None, :] * dj > 0)
        return ok.any(axis=0).astype(np.int16)

    # ------------------------------------------------------------------ read-out

    def snapshot_arrays(self) -> dict[str, np.ndarray]:
        """Copies of the layers, shaped (nu, nv): height_m, variance_m2, count, min_m, max_m,
        last_seen_ns (0 = never). Height/variance/min/max are NaN where never observed.
        Height/variance float64, min/max float32 (their storage)."""
        self.flush()
        sh = (self.grid.nu, self.grid.nv)
        return {
            "height_m": self._h.reshape(sh).copy(),
            "variance_m2": self._var.reshape(sh).copy(),
            "count": self._count.reshape(sh).copy(),
            "min_m": self._zmin.reshape(sh).copy(),  # float32 (as stored)
            "max_m": self._zmax.reshape(sh).copy(),
            "pending": (self._p_n > 0).reshape(sh).copy(),
            "last_seen_ns": self._last.reshape(sh).copy(),
        }

    def height_at(self, iu: int, iv: int) -> float:
        self.flush()
        return float(self._h[iu * self.grid.nv + iv])

    def variance_at(self, iu: int, iv: int) -> float:
        self.flush()
        return float(self._var[iu * self.grid.nv + iv])


__all__ = ["ElevationGrid"]
