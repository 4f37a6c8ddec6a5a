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
  or was re-learnt, by the same step (within k σ, same sign) in *another* scan (an earlier
  one no more than ``support_window_scans`` ago, or one of the same batch) — not the same
  single scan as the cell's own — or whose estimate, updated since the cell was last seen,
  already stands off the cell's estimate by that step (beyond k σ; a neighbour first seen in
  the same batch does not count). A moving lidar line sees each 5 cm cell in only one or two
  scans per pass; with neighbour support a new layer is learnt as a front at each cell's first
  sight (scan by scan the very first row needs two scans). A single outlier scan (all its
  cells depart together, in the same scan) and isolated outlier points never touch the
  estimate; a real change is consistent across points, scans and neighbouring cells.
* soft departure: k_soft < |d| ≤ k (``soft_k_sigma``, 2.5) with at least ``SOFT_SUPPORT`` (2)
  neighbours that took the same step in other scans is treated as a departure (learnt): fused,
  a step just inside a gate widened by the random walk would move the cell only by the Kalman
  gain and leave it centimetres short until it is seen again.

Scans are fused per batch (``batch_scans``) without replaying them one by one: see
``_fuse_groups`` and docs/mapping.md ("Batches") for how the rule above is applied to a batch.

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
#: neighbours that must have taken the same step for a soft departure (inside the gate) to count
SOFT_SUPPORT = 2
#: side of the square tiles (cells) whose changes are tracked for incremental read-outs
TILE_CELLS = 32


# Group reductions over points/groups already sorted by group, given each element's group id
# (0..ng-1). ``ufunc.reduceat`` walks the groups one by one (most hold a few points) and costs
# several times more than ``np.bincount`` for sums and ``ufunc.at`` for min/max, which take one
# pass over the elements; both add in element order as the sequential sum does. docs/mapping.md
# ("Batches", reductions) has the measured figures.
def _gsum(gid: np.ndarray, ng: int, *rows: np.ndarray) -> list[np.ndarray]:
    """Per-group sums of each row (float64)."""
    return [np.bincount(gid, weights=r, minlength=ng) for r in rows]


def _gmax(gid: np.ndarray, ng: int, *rows: np.ndarray) -> list[np.ndarray]:
    """Per-group maxima of each row (every group non-empty: the −inf start never shows)."""
    out = []
    for r in rows:
        o = np.full(ng, -np.inf)
        np.maximum.at(o, gid, r)
        out.append(o)
    return out


def _gmin(gid: np.ndarray, ng: int, *rows: np.ndarray) -> list[np.ndarray]:
    out = []
    for r in rows:
        o = np.full(ng, np.inf)
        np.minimum.at(o, gid, r)
        out.append(o)
    return out


def _gany(gid: np.ndarray, ng: int, mask: np.ndarray) -> np.ndarray:
    out = np.zeros(ng, dtype=bool)
    out[gid[mask]] = True
    return out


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
        soft_k_sigma: float = 2.5,
        support_window_scans: int = 40,
        batch_scans: int = 1,
    ):
        self.batch_scans = max(1, int(batch_scans))
        self._queue: list[Points] = []
        self.grid = grid
        self.q = float(process_noise_m2_per_s)
        self.soft_k = min(float(soft_k_sigma), float(k_sigma))
        self.support_window_scans = int(support_window_scans)
        self.k_sigma = float(k_sigma)
        self.confirm_scans = max(1, int(confirm_scans))
        self.wall_margin_m = float(wall_margin_m)
        self.wall_tol_m = float(wall_tol_m)
        self.envelope_tol_m = float(envelope_tol_m)
        self._nc = grid.nu * grid.nv
        ref = self._make_band_ref()
        self._is_band = ref >= 0
        self._band_cells = np.flatnonzero(self._is_band)  # sorted: looked up by searchsorted
        self._band_ref_c = ref[self._band_cells].astype(np.int32)
        self.dirty_halo_cells = 0  # see _mark_dirty (the mapper sets its gap-fill reach)
        self._ua, self._va = grid.u_axis, grid.v_axis
        self._inv_c = 1.0 / grid.cell_m
        self.reset()

    def reset(self) -> None:
        self._queue = []
        nc = self._nc
        f32 = np.float32
        # float32 layers: heights in the silo are metres above the floor (< 10 m), where float32
        # resolves 1 µm; variances need only relative precision. The arithmetic is float64.
        self._h = np.full(nc, np.nan, dtype=f32)
        self._var = np.full(nc, np.nan, dtype=f32)
        self._count = np.zeros(nc, dtype=np.int32)
        self._zmin = np.full(nc, np.nan, dtype=f32)
        self._zmax = np.full(nc, np.nan, dtype=f32)
        self._last = np.zeros(nc, dtype=np.int64)
        # pending accumulator (valid where _p_n > 0; the other fields are restarted, not cleared)
        self._p_sw = np.zeros(nc, dtype=f32)
        self._p_swz = np.zeros(nc, dtype=f32)
        self._p_n = np.zeros(nc, dtype=np.uint8)
        self._p_count = np.zeros(nc, dtype=np.uint16)  # points held (saturates at 65535)
        # (no pending min/max: a re-learnt cell's min/max are those of the batch that re-learnt it)
        # latest departure of each cell (pending or re-learnt): its last scan number, how many
        # scans before that it began (capped at 255), step and variance
        self._dep_hi = np.full(nc, _NO_SCAN, dtype=np.int32)
        self._dep_span = np.zeros(nc, dtype=np.uint8)
        # float16: a step is resolved to 1/1000 of itself and its sigma likewise, plenty for the
        # "same step within k sigma" test
        self._dep_d = np.zeros(nc, dtype=np.float16)
        self._dep_std = np.zeros(nc, dtype=np.float16)
        g = self.grid
        self.dirty_tiles = np.ones((-(-g.nu // TILE_CELLS), -(-g.nv // TILE_CELLS)), dtype=bool)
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
                                      self._p_sw, self._p_swz, self._p_n, self._p_count,
                                      self._dep_hi, self._dep_span, self._dep_d, self._dep_std, self._band_cells,
                                      self._band_ref_c, self._is_band, self.dirty_tiles))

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
        return self._is_band.reshape(self.grid.nu, self.grid.nv)

    # ------------------------------------------------------------------ fusion
    #
    # One batch of scans = one pass over its points: the cell of every point (flat index), one
    # stable sort by (cell, scan), per-(cell, scan) sums/min/max over group ids (_gsum, _gmax),
    # then the per-cell decision vectorised over the touched cells (no per-scan replay):
    # each (cell, scan) mean is tested against the cell's estimate at the start of the batch;
    # consistent scans are fused with their summed weights; the *trailing* departing scans (after
    # the cell's last consistent scan of the batch) are the change evidence; departing scans
    # followed by a consistent one are dropped (what the scan-by-scan rule did with them).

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
        nb = len(batch)
        self.scans += nb
        used = [(i, p) for i, p in enumerate(batch) if p.xyz_site.shape[0]]
        if not used:
            return 0
        if len(used) == 1:
            i, p = used[0]
            xyz, var, t = p.xyz_site, p.var_z, p.t_ns
            vp = p.var_pose
            sc = None
            sc0 += i
            nb = 1
        else:
            xyz = np.concatenate([p.xyz_site for _, p in used])
            var = np.concatenate([p.var_z for _, p in used])
            t = np.concatenate([p.t_ns for _, p in used])
            vp = (None if all(p.var_pose is None for _, p in used) else
                  np.concatenate([np.zeros(len(p)) if p.var_pose is None else p.var_pose for _, p in used]))
            sc = np.repeat(np.array([i for i, _ in used], dtype=np.int64), [len(p) for _, p in used])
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
        if vp is None:
            vp = np.zeros(npt)
        # the per-point arrays (z, var, vp, t) are gathered once, in group order, by the index
        # of each kept point (sel) composed with the sort (_reduce_and_fuse)
        sel = None
        if n_ok < npt:
            sel = np.flatnonzero(ok)
            fu, fv = fu[sel], fv[sel]
            if sc is not None:
                sc = sc[sel]
        flat = fu.astype(np.int64) * self.grid.nv + fv.astype(np.int64)  # fu, fv >= 0: trunc = floor
        band = self._is_band[flat]
        pts = (z, var, vp, t)
        if not band.any():
            return self._reduce_and_fuse(flat, sel, pts, sc, sc0, nb, False)
        # interior cells first, so the wall band below compares with this batch's interior
        fused = 0
        inn = ~band
        if inn.any():
            ii = np.flatnonzero(inn)
            fused += self._reduce_and_fuse(flat[ii], ii if sel is None else sel[ii], pts,
                                           None if sc is None else sc[ii], sc0, nb, False)
        ib = np.flatnonzero(band)
        return fused + self._reduce_and_fuse(flat[ib], ib if sel is None else sel[ib], pts,
                                             None if sc is None else sc[ib], sc0, nb, True)

    @staticmethod
    def _starts(key: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(first index of each run of equal keys, run number of each element)."""
        first = np.empty(key.size, dtype=bool)
        first[0] = True
        np.not_equal(key[1:], key[:-1], out=first[1:])
        gid = np.cumsum(first, dtype=np.intp)
        gid -= 1
        return np.flatnonzero(first), gid

    def _band_ref(self, flat: np.ndarray) -> np.ndarray:
        return self._band_ref_c[np.searchsorted(self._band_cells, flat)]

    def _band_keep(self, flat: np.ndarray, z: np.ndarray, var: np.ndarray, starts: np.ndarray,
                   gid: np.ndarray) -> np.ndarray:
        """Lower-envelope rule for wall-band points (module docstring)."""
        zmin_pt = _gmin(gid, starts.size, z)[0][gid]
        sig3 = 3.0 * np.sqrt(var)
        lim = zmin_pt + self.envelope_tol_m + sig3
        r = self._band_ref(flat)
        href, vref = self._h[r].astype(np.float64), self._var[r].astype(np.float64)
        known = np.isfinite(href)
        lim_ref = href + self.wall_tol_m + 3.0 * np.sqrt(var + np.where(known, vref, 0.0))
        with np.errstate(invalid="ignore"):
            keep = known & (z <= np.minimum(lim, lim_ref))
        self.points_wall += int(keep.size - np.count_nonzero(keep))
        return keep

    def _reduce_and_fuse(self, flat, sel, pts, sc, sc0: int, nb: int, band: bool) -> int:
        """Per-(cell, scan) sums over the points (one sort), then the per-cell update. ``pts`` =
        the batch's (z, var, vp, t); ``sel`` = which of them (index; None: all) belong to ``flat``."""
        key = flat if sc is None else flat * nb + sc
        if key.size > 1:
            order = np.argsort(key, kind="stable")
            key, flat = key[order], flat[order]
            sel = order if sel is None else sel[order]
        if sel is None:
            z, var, vp, t = pts
        else:
            z, var, vp, t = (a[sel] for a in pts)
        starts, gid = self._starts(key)
        if band:
            keep = self._band_keep(flat, z, var, starts, gid)
            if not keep.all():
                key, flat, z, var, vp, t = key[keep], flat[keep], z[keep], var[keep], vp[keep], t[keep]
                if flat.size == 0:
                    return 0
                starts, gid = self._starts(key)
        ng = starts.size
        t0 = int(t.min())  # times relative to the batch: exact in float64
        w = np.divide(1.0, var).astype(np.float64, copy=False)
        sw, swz, swp = _gsum(gid, ng, w, w * z, w * vp)
        n = np.bincount(gid, minlength=ng).astype(np.float64)
        zhi, tr = _gmax(gid, ng, z, (t - t0).astype(np.float64))
        zlo = _gmin(gid, ng, z)[0]
        cells = flat[starts]
        scan_no = np.full(cells.size, sc0, dtype=np.int64) if sc is None else (key[starts] - cells * nb) + sc0
        return self._fuse_groups(cells, scan_no, sw, swz, swp, n, zlo, zhi, tr, t0)

    def _fuse_groups(self, cells, scan_no, sw, swz, swp, n, zlo, zhi, tr, t0: int) -> int:
        """Groups = (cell, scan) sums, sorted by cell then scan (module docstring, "Batches");
        ``tr`` = the group's last point time − t0 (float64 ns). The common case (every scan of
        the cell consistent) is reduced over all groups at once; the few cells with a departing
        scan are redone from their own groups."""
        k2 = self.k_sigma * self.k_sigma
        ng = cells.size
        first = np.empty(ng, dtype=bool)
        first[0] = True
        np.not_equal(cells[1:], cells[:-1], out=first[1:])
        fidx = np.flatnonzero(first)
        uc = cells[fidx]
        self._mark_dirty(uc)
        single = fidx.size == ng  # one scan per cell (a batch of one scan, or no overlap)
        cid = None if single else np.cumsum(first) - 1
        m = swz / sw
        vs = (1.0 + swp) / sw  # 1/S + the (shared) pose variance
        wm = sw / (1.0 + swp)  # weight of this scan's mean
        h0c = self._h[uc].astype(np.float64)
        P0c = self._var[uc].astype(np.float64)
        l0c = self._last[uc]
        self._batch_uc, self._batch_l0 = uc, l0c  # last seen before this batch (estimate support)
        seen = l0c > 0
        lr = np.where(seen, l0c - t0, 0).astype(np.float64)  # last seen, relative to t0
        newc = np.isnan(h0c)
        # reference: the estimate at the start of the batch (a new cell: its first scan), with
        # the random walk up to each scan's time
        hrc = np.where(newc, m[fidx], h0c)
        Prc = np.where(newc, vs[fidx], P0c)
        if single:
            href, Pref, new = hrc, Prc, newc
        else:
            href, Pref, new = hrc[cid], Prc[cid], newc[cid]
        qn = self.q * 1e-9
        if self.q > 0:
            Pref = Pref + qn * (np.maximum(tr - (lr if single else lr[cid]), 0.0) * (seen if single else seen[cid]))
        dm = m - href
        start = first & new  # a new cell's first scan is its starting estimate, not an update
        pv = Pref + vs
        d2 = dm * dm
        upd = ~start
        with np.errstate(invalid="ignore"):
            dep = ~(d2 <= k2 * pv) & upd
            cand = (d2 > self.soft_k ** 2 * pv) & upd  # departures and soft ones
        soft = cand & ~dep
        if single:
            last_cand = cand
        else:
            last_g = np.empty(fidx.size, dtype=np.intp)
            last_g[:-1] = fidx[1:] - 1
            last_g[-1] = ng - 1
            last_cand = cand[last_g]
        if soft.any():
            # a step inside the k-sigma gate that a neighbour saw alike in another scan is a change
            # (learnt), not noise (fused, which would absorb only part of it)
            dep = dep | self._soft_supported(cells, fidx, cid, single, cand, soft, dm, pv, scan_no,
                                             None if single else last_g, href, Pref,
                                             l0c if single else l0c[cid])
        wx = np.where(start, 0.0, wm)
        if single:
            W = np.where(dep, 0.0, wx)
            S, N = W * dm, np.where(dep, 0.0, n)
            ZL, ZH, TF, TL = zlo, zhi, tr, tr
            self._last[uc] = np.maximum(l0c, tr.astype(np.int64) + t0)
            depc = dep
            sub = None
        else:
            nu = fidx.size
            W, S, N = _gsum(cid, nu, wx, wx * dm, n)  # S = Σ w_j (m_j − h_ref)
            ZH, TL = _gmax(cid, nu, zhi, tr)
            ZL, TF = _gmin(cid, nu, zlo, tr)
            self._last[uc] = np.maximum(l0c, TL.astype(np.int64) + t0)
            depc = _gany(cid, nu, dep)
            sub = None
            if depc.any():
                # cells with a departing scan: redo their sums over their consistent scans only,
                # and find their trailing departures (after the last consistent scan)
                ci = np.flatnonzero(depc)
                gi = np.flatnonzero(depc[cid])
                sfirst = first[gi]
                sf = np.flatnonzero(sfirst)
                scid = np.cumsum(sfirst) - 1
                sdep = dep[gi]
                scons = ~sdep
                rank = (gi - fidx[cid[gi]]).astype(np.float64)
                # reductions over the consistent groups alone (a cell without one: sums 0,
                # last consistent rank −1, min/max ±1e300 as no data)
                nsf, big = sf.size, 1e300
                gc = gi[scons]
                kc = scid[scons]
                last_cons = np.full(nsf, -1.0)
                np.maximum.at(last_cons, kc, rank[scons])
                ZH2, TL2 = np.full(nsf, -big), np.full(nsf, -big)
                ZL2, TF2 = np.full(nsf, big), np.full(nsf, big)
                np.maximum.at(ZH2, kc, zhi[gc])
                np.maximum.at(TL2, kc, tr[gc])
                np.minimum.at(ZL2, kc, zlo[gc])
                np.minimum.at(TF2, kc, tr[gc])
                wxs = wx[gc]
                W2, S2, N2 = _gsum(kc, nsf, wxs, wxs * dm[gc], n[gc])
                W[ci], S[ci], N[ci], ZL[ci], ZH[ci], TF[ci], TL[ci] = W2, S2, N2, ZL2, ZH2, TF2, TL2
                strail = sdep & (rank > last_cons[scid])
                sub = (ci, gi, sf, scid, strail, sdep)
        fused = 0
        # ---- consistent scans: one inverse-variance update with the summed weights
        i = np.flatnonzero(N > 0)
        if i.size:
            c = uc[i]
            W, S, Ni, ZL, ZH = W[i], S[i], N[i], ZL[i], ZH[i]
            nw = newc[i]
            P0 = Prc[i]
            span = 0.0
            if self.q > 0:
                # random walk up to the cell's first consistent scan before the update; the walk
                # between its scans of the batch (span) after it, at half weight (the sequential
                # filter shrinks the early part of it, not the late part)
                TFi = TF[i]
                P0 = P0 + np.where(nw | ~seen[i], 0.0, qn * np.maximum(TFi - lr[i], 0.0))
                span = (qn * SPAN_WEIGHT) * np.maximum(TL[i] - TFi, 0.0)
            with np.errstate(invalid="ignore", divide="ignore"):
                Pn = np.where(W > 0, 1.0 / (1.0 / P0 + W), P0)
            self._h[c] = hrc[i] + Pn * S
            self._var[c] = Pn + span
            Nc = Ni.astype(np.int32)
            self._count[c] = np.where(nw, Nc, self._count[c] + Nc)
            self._zmin[c] = np.fmin(self._zmin[c], ZL)
            self._zmax[c] = np.fmax(self._zmax[c], ZH)
            self._p_n[c] = 0  # a consistent scan clears the pending evidence ...
            calm = c[~last_cand[i]]
            self._dep_hi[calm] = _NO_SCAN  # ... and, ending calm, the step record
            fused = int(Ni.sum())
        if single:
            if dep.any():
                i = np.flatnonzero(dep)
                fused += self._trailing(uc[i], wm[i], wm[i] * m[i], n[i], zlo[i], zhi[i], scan_no[i], scan_no[i],
                                        np.ones(i.size), Pref[i], 0.0, np.zeros(i.size, dtype=bool))
        elif sub is not None:
            ci, gi, sf, scid, strail, sdep = sub
            early = sdep & ~strail  # departing scans followed by a consistent one: held, dropped
            if early.any():
                self.points_pending += int(n[gi][early].sum())
            if strail.any():
                fused += self._trail_groups(uc[ci], sf, scid, strail, cells[gi], scan_no[gi], m[gi], vs[gi],
                                            wm[gi], (Pref if np.ndim(Pref) else np.full(ng, Pref))[gi], n[gi],
                                            zlo[gi], zhi[gi], tr[gi], N[ci] > 0)
        self.points_fused += fused
        return fused

    def _trail_groups(self, uc, fidx, cid, trail, cells, scan_no, m, vs, wm, Pref, n, zlo, zhi, tr, had_cons) -> int:
        """Per cell, its trailing departing scans of the batch (groups of the departing cells only):
        an outlier among them (disagreeing with the others' mean) is dropped; where none agree,
        only the cell's last scan counts (a restart). Then :meth:`_trailing`."""
        k2 = self.k_sigma * self.k_sigma

        nu = fidx.size

        def sums(mask):
            wt = wm[mask]
            return _gsum(cid[mask], nu, wt, wt * m[mask])

        WT, SZ = sums(trail)
        with np.errstate(invalid="ignore", divide="ignore"):
            D = SZ / WT
            dd = m - D[cid]
            agree = ~trail | (dd * dd <= k2 * (vs + 1.0 / WT[cid]))
        if not agree.all():
            t2 = trail & agree
            any2 = _gany(cid, nu, t2)
            is_last = np.empty(trail.size, dtype=bool)
            is_last[-1] = True
            is_last[:-1] = cells[1:] != cells[:-1]
            trail = np.where(any2[cid], t2, trail & is_last)
            WT, SZ = sums(trail)
        i = np.flatnonzero(WT > 0)  # the cells with trailing groups
        g = np.flatnonzero(trail)
        kg = cid[g]
        ZL, TF, Pr = _gmin(kg, nu, zlo[g], tr[g], np.broadcast_to(Pref, trail.shape)[g])
        ZH, TL = _gmax(kg, nu, zhi[g], tr[g])
        sg = scan_no[g]
        lo = np.full(nu, np.iinfo(np.int64).max, dtype=np.int64)
        hi = np.full(nu, np.iinfo(np.int64).min, dtype=np.int64)
        np.minimum.at(lo, kg, sg)
        np.maximum.at(hi, kg, sg)
        NT = _gsum(kg, nu, n[g])[0][i]
        ntr = np.bincount(kg, minlength=nu)[i].astype(np.float64)
        return self._trailing(uc[i], WT[i], SZ[i], NT, ZL[i], ZH[i], lo[i], hi[i],
                              ntr, Pr[i], np.maximum(TL[i] - TF[i], 0.0), had_cons[i])

    def _trailing(self, c, WT, SZ, NT, ZL, ZH, lo, hi, ntr, Pr, tspan, had_cons) -> int:
        """Change evidence of cells c (weight, weighted sum, points, min, max, first and last scan,
        number of scans, reference variance, time span): merged with the cell's pending evidence
        from earlier batches when that agrees and no consistent scan came between; re-learn once
        ``confirm_scans`` agreeing pieces are in (own scans + neighbour support)."""
        k2 = self.k_sigma * self.k_sigma
        D = SZ / WT
        h = self._h[c].astype(np.float64)  # after this batch's consistent scans
        d_step = D - h
        v_step = 1.0 / WT + Pr
        # record the departures first: support is read from the neighbours' records
        self._dep_hi[c] = hi
        self._dep_span[c] = np.minimum(hi - lo, 255)
        self._dep_d[c] = d_step
        self._dep_std[c] = np.sqrt(v_step)
        l0 = self._batch_l0[np.searchsorted(self._batch_uc, c)]
        support = np.minimum(self._neighbour_support(c, d_step, v_step, lo, hi, h, Pr, l0), 1)
        pn = self._p_n[c].astype(np.int64)
        psw = self._p_sw[c].astype(np.float64)
        pswz = self._p_swz[c].astype(np.float64)
        with np.errstate(invalid="ignore", divide="ignore"):
            dp = D - pswz / psw
            merge = (pn > 0) & ~had_cons & (dp * dp <= k2 * (1.0 / psw + 1.0 / WT))
        psw = np.where(merge, psw, 0.0) + WT
        pswz = np.where(merge, pswz, 0.0) + SZ
        NTi = NT.astype(np.int32)
        pcnt = np.where(merge, self._p_count[c], 0) + NTi
        pn = np.where(merge, pn, 0) + ntr.astype(np.int64)
        done = (pn + support) >= self.confirm_scans
        w = ~done
        if w.any():
            cw = c[w]
            self._p_sw[cw] = psw[w]
            self._p_swz[cw] = pswz[w]
            self._p_count[cw] = np.minimum(pcnt[w], 65535)
            self._p_n[cw] = np.minimum(pn[w], 255)
            self.points_pending += int(NT[w].sum())
        fused = 0
        if done.any():
            r = c[done]
            self._p_n[r] = 0
            self._h[r] = (pswz / psw)[done]
            # the random walk between the re-learning scans, at half weight (as for fused scans)
            walk = (self.q * 1e-9 * SPAN_WEIGHT) * (tspan[done] if np.ndim(tspan) else tspan)
            self._var[r] = (1.0 / psw)[done] + walk
            self._count[r] = pcnt[done]
            self._zmin[r] = ZL[done]
            self._zmax[r] = ZH[done]
            fused = int(NT[done].sum())
            self.cells_relearnt += int(r.size)
        return fused

    def _soft_supported(self, cells, fidx, cid, single, cand, soft, dm, var, scan_no, last_g, href, Pref, l0) -> np.ndarray:
        """Groups of ``soft`` (k_soft σ < |step| ≤ k σ) whose step a neighbour took alike (support
        rule of :meth:`_neighbour_support`). First every cell with a candidate scan records its
        latest one (its step record, read by its neighbours; departures re-record it later)."""
        if single:
            g = np.flatnonzero(cand)
            lo = scan_no[g]
        else:
            ng = cells.size
            nu = fidx.size
            rank_c = np.full(nu, -1, dtype=np.intp)
            np.maximum.at(rank_c, cid, np.where(cand, np.arange(ng), -1))
            has = rank_c >= 0
            g = rank_c[has]
            first_c = np.full(nu, np.iinfo(np.int64).max, dtype=np.int64)
            np.minimum.at(first_c, cid, np.where(cand, scan_no, np.iinfo(np.int64).max))
            lo = first_c[has]
        c = cells[g]
        hi = scan_no[g]
        self._dep_hi[c] = hi
        self._dep_span[c] = np.minimum(hi - lo, 255)
        self._dep_d[c] = dm[g]
        self._dep_std[c] = np.sqrt(var[g])
        s = np.flatnonzero(soft)
        # two neighbours, not one: chance 2-3 sigma steps of the same sign next to each other are
        # common on a static surface, two of them around one cell are not
        Pr = np.broadcast_to(Pref, dm.shape)[s]
        sup = self._neighbour_support(cells[s], dm[s], var[s], scan_no[s], scan_no[s], href[s], Pr, l0[s]) >= SOFT_SUPPORT
        out = np.zeros(soft.size, dtype=bool)
        out[s[sup]] = True
        return out

    _NB_DU = np.array([-1, -1, -1, 0, 0, 1, 1, 1])[:, None]
    _NB_DV = np.array([-1, 0, 1, -1, 1, -1, 0, 1])[:, None]

    def _neighbour_support(self, c, d, v, lo, hi, h=None, Pr=None, l0=None) -> np.ndarray:
        """How many neighbours of cell c (8-neighbourhood, one (8, n) gather) support its step d
        (variance v) from at least one scan other than the cell's own (a single outlier scan
        moves all its cells together: it must not support itself):

        * its step record: it departed by the same step (within k σ, same sign) no more than
          ``support_window_scans`` before the cell's departing scans;
        * its estimate (given the cell's estimate h, variance Pr and last-seen time l0 before
          this batch): observed after the cell was last seen, it stands clearly (beyond k σ)
          off the cell's estimate by the same step — the neighbour has already taken the change
          (its record is cleared once it is seen calm again, so a cell reached by the lidar
          after its neighbours learnt a layer, e.g. on a later pass, had no support left)."""
        g = self.grid
        k2 = self.k_sigma ** 2
        iu, iv = np.divmod(c, g.nv)
        ju = iu[None, :] + self._NB_DU
        jv = iv[None, :] + self._NB_DV
        inb = (ju >= 0) & (ju < g.nu) & (jv >= 0) & (jv < g.nv)
        j = np.where(inb, ju * g.nv + jv, 0)
        s = self._dep_hi[j]
        # the same single scan as the cell's own single departing scan is no second piece
        same = (self._dep_span[j] == 0) & (s == hi[None, :]) & (lo == hi)[None, :]
        ok = inb & (s >= lo[None, :] - self.support_window_scans) & ~same
        if ok.any():
            dj = self._dep_d[j].astype(np.float64)
            dd = d[None, :] - dj
            ok &= (dd * dd <= k2 * (v[None, :] + np.square(self._dep_std[j].astype(np.float64)))) & (d[None, :] * dj > 0)
        if h is not None:
            est = inb & ~same & (self._last[j] > l0[None, :])
            # a neighbour first seen in this batch holds only this batch's scans (maybe the very
            # scan the cell departs in: an outlier scan would support itself across the edge
            # of the known area)
            bu, bl = self._batch_uc, self._batch_l0
            jb = np.minimum(np.searchsorted(bu, j), bu.size - 1)
            est &= ~((bu[jb] == j) & (bl[jb] == 0))
            if est.any():
                hj = self._h[j].astype(np.float64)
                Pj = self._var[j].astype(np.float64)
                sj = hj - h[None, :]
                dd = d[None, :] - sj
                with np.errstate(invalid="ignore"):
                    est &= (sj * d[None, :] > 0) & (sj * sj > k2 * (Pr[None, :] + Pj)) & (dd * dd <= k2 * (v[None, :] + Pj))
                ok |= est
        return ok.sum(axis=0)

    def _mark_dirty(self, uc: np.ndarray) -> None:
        """Tiles whose cells (or cells within ``dirty_halo_cells`` of them) changed: the
        incremental read-outs (volume per tile) recompute only these."""
        g, T, r = self.grid, TILE_CELLS, self.dirty_halo_cells
        iu, iv = np.divmod(uc, g.nv)
        tu0 = np.maximum(iu - r, 0) // T
        tu1 = np.minimum(iu + r, g.nu - 1) // T
        tv0 = np.maximum(iv - r, 0) // T
        tv1 = np.minimum(iv + r, g.nv - 1) // T
        ntv = self.dirty_tiles.shape[1]
        d = self.dirty_tiles.reshape(-1)
        d[tu0 * ntv + tv0] = True
        d[tu0 * ntv + tv1] = True
        d[tu1 * ntv + tv0] = True
        d[tu1 * ntv + tv1] = True

    # ------------------------------------------------------------------ read-out

    LAYERS = ("height_m", "variance_m2", "count", "min_m", "max_m", "pending", "last_seen_ns")

    def snapshot_arrays(self, layers: tuple[str, ...] = LAYERS) -> dict[str, np.ndarray]:
        """Copies of the layers, shaped (nu, nv): height_m, variance_m2, count, min_m, max_m,
        pending (a change is being confirmed), last_seen_ns (0 = never). Height/variance/min/max
        are NaN where never observed. All float layers float32 (their storage)."""
        self.flush()
        sh = (self.grid.nu, self.grid.nv)
        src = {"height_m": self._h, "variance_m2": self._var, "count": self._count, "min_m": self._zmin,
               "max_m": self._zmax, "last_seen_ns": self._last}
        out = {}
        for k in layers:
            out[k] = (self._p_n > 0).reshape(sh) if k == "pending" else src[k].reshape(sh).copy()
        return out

    def height_at(self, iu: int, iv: int) -> float:
        self.flush()
        return float(self._h[iu * self.grid.nv + iv])

    def variance_at(self, iu: int, iv: int) -> float:
        self.flush()
        return float(self._var[iu * self.grid.nv + iv])

    # ------------------------------------------------------------------ known disturbances

    def disturb(self, cells: np.ndarray, var_add_m2: float) -> None:
        """A known disturbance of cells (flat indices): a tyre has just passed over them and the
        surface sank by an unknown amount. Their height variance grows by ``var_add_m2``, so the
        next scans are fused with a large gain and the estimate re-learns the sunk surface
        within a scan or two, where the long history of a well-seen cell would hold it near the
        old height. Unobserved cells (NaN) stay unobserved; only the variance is touched.
        Scans still queued for the batch were taken before the pass (they wait for the poses
        that cover them); they rarely see a cell under a tyre (the tractor's body hides it), and
        one that does fuses its pre-pass height with the larger gain too."""
        if var_add_m2 <= 0:
            return
        c = np.asarray(cells, dtype=np.int64).reshape(-1)
        if c.size == 0:
            return
        v = self._var[c]
        self._var[c] = np.where(np.isfinite(v), v + np.float32(var_add_m2), v)


__all__ = ["ElevationGrid", "TILE_CELLS"]
