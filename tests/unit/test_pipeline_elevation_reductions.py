"""ElevationGrid's per-(cell, scan) reductions (bincount / ufunc.at over group ids) against a
straightforward per-point loop, on random batches: many points in few cells, several scans
per batch, cells on the grid's edges, points off the grid and invalid variances."""

from __future__ import annotations

import numpy as np
import pytest

from symeterd import geo
from symeterd.config import SiloConfig
from symeterd.pipeline import elevation
from symeterd.pipeline.elevation import ElevationGrid
from symeterd.pipeline.scan_points import Points

SILO = SiloConfig(length_m=4.0, width_m=2.0, cell_m=0.1, margin_m=0.5, floor_slope_pct=0.0, axis_azimuth_deg=35.0)
GRID = geo.SiloGrid.from_config(SILO)


def test_group_helpers_match_a_loop():
    rng = np.random.default_rng(3)
    for _ in range(20):
        ng = int(rng.integers(1, 40))
        sizes = rng.integers(1, 12, ng)  # groups of 1 to 11 elements (duplicates)
        gid = np.repeat(np.arange(ng), sizes)
        x = rng.normal(0.0, 1.0, gid.size)
        mask = rng.random(gid.size) < 0.3
        s = elevation._gsum(gid, ng, x)[0]
        hi = elevation._gmax(gid, ng, x)[0]
        lo = elevation._gmin(gid, ng, x)[0]
        an = elevation._gany(gid, ng, mask)
        for g in range(ng):
            xs = x[gid == g]
            acc = 0.0
            for v in xs:  # sequential, in element order
                acc += v
            assert s[g] == pytest.approx(acc, rel=1e-13, abs=1e-15)
            assert hi[g] == xs.max() and lo[g] == xs.min()
            assert an[g] == mask[gid == g].any()


def random_batch(rng, n_scans: int):
    """Scans of points in a few random cells (edge cells always among them), each point inside
    its cell (never on a boundary); plus points off the grid and with invalid variance."""
    nu, nv, c = GRID.nu, GRID.nv, GRID.cell_m
    edge = np.array([[0, 0], [nu - 1, nv - 1], [0, nv - 1], [nu - 1, 0], [0, nv // 2], [nu // 2, nv - 1]])
    scans, truth = [], []
    for s in range(n_scans):
        cells = np.vstack([edge, np.column_stack([rng.integers(0, nu, 30), rng.integers(0, nv, 30)])])
        k = rng.integers(0, cells.shape[0], 400)
        iu, iv = cells[k, 0], cells[k, 1]
        u = GRID.u0_m + (iu + rng.uniform(0.02, 0.98, k.size)) * c
        v = GRID.v0_m + (iv + rng.uniform(0.02, 0.98, k.size)) * c
        z = 1.0 + 0.05 * s + rng.normal(0.0, 0.01, k.size)
        var = rng.uniform(0.5, 2.0, k.size) * 1e-4
        vp = np.full(k.size, 2e-5)
        t = 1_000_000_000 + s * 25_000_000 + rng.integers(0, 25_000_000, k.size)
        # off the grid, and invalid variances: dropped before the reductions
        u[:5] = GRID.u0_m - 1.0
        var[5:8] = (0.0, np.inf, -1e-4)
        valid = np.ones(k.size, dtype=bool)
        valid[:8] = False
        xyz = np.column_stack([GRID.silo_to_site(np.column_stack([u, v])), z])
        scans.append(Points(xyz, var, t.astype(np.int64), var_pose=vp))
        truth.append((iu * nv + iv, z, var, vp, t, valid))
    return scans, truth


def reference_groups(truth, sc0: int, keep_cell) -> dict:
    """(cell, scan number) -> (Σw, Σwz, Σw·var_pose, n, min z, max z, max t), point by point."""
    ref: dict = {}
    for s, (flat, z, var, vp, t, valid) in enumerate(truth):
        for i in np.flatnonzero(valid):
            c = int(flat[i])
            if not keep_cell(c):
                continue
            w = 1.0 / var[i]
            r = ref.setdefault((c, sc0 + s), [0.0, 0.0, 0.0, 0, np.inf, -np.inf, -1])
            r[0] += w
            r[1] += w * z[i]
            r[2] += w * vp[i]
            r[3] += 1
            r[4] = min(r[4], z[i])
            r[5] = max(r[5], z[i])
            r[6] = max(r[6], int(t[i]))
    return ref


def spy(e: ElevationGrid) -> list:
    """Record the groups each interior (non-band) reduction hands to the fusion."""
    got, state = [], {}
    red, fuse = e._reduce_and_fuse, e._fuse_groups

    def reduce_and_fuse(*a):
        state["band"] = a[-1]
        return red(*a)

    def fuse_groups(cells, scan_no, sw, swz, swp, n, zlo, zhi, tr, t0):
        if not state["band"]:
            got.append((cells.copy(), scan_no.copy(), sw, swz, swp, n, zlo, zhi, tr, t0))
        return fuse(cells, scan_no, sw, swz, swp, n, zlo, zhi, tr, t0)

    e._reduce_and_fuse, e._fuse_groups = reduce_and_fuse, fuse_groups
    return got


@pytest.mark.parametrize("wall_margin_m", [0.0, 0.2])
@pytest.mark.parametrize("n_scans", [1, 5])
def test_batch_reductions_match_a_point_by_point_reference(wall_margin_m, n_scans):
    rng = np.random.default_rng(10 * n_scans + int(wall_margin_m * 10))
    e = ElevationGrid(GRID, wall_margin_m=wall_margin_m, batch_scans=n_scans)
    band = e._is_band
    assert band.any() == (wall_margin_m > 0)
    got = spy(e)
    for b in range(3):  # later batches meet an existing estimate (fused or departing groups)
        scans, truth = random_batch(rng, n_scans)
        sc0 = e.scans + 1
        got.clear()
        for p in scans:
            e.update(p)
        e.flush()
        ref = reference_groups(truth, sc0, lambda c: not band[c])
        assert len(got) == 1
        cells, scan_no, sw, swz, swp, n, zlo, zhi, tr, t0 = got[0]
        keys = list(zip(cells.tolist(), scan_no.tolist()))
        assert keys == sorted(ref)  # groups sorted by cell, then scan; none missing or extra
        exp = np.array([ref[k] for k in keys], dtype=np.float64)
        np.testing.assert_allclose(sw, exp[:, 0], rtol=1e-13)
        np.testing.assert_allclose(swz, exp[:, 1], rtol=1e-13)
        np.testing.assert_allclose(swp, exp[:, 2], rtol=1e-13)
        np.testing.assert_array_equal(n, exp[:, 3])
        np.testing.assert_array_equal(zlo, exp[:, 4])
        np.testing.assert_array_equal(zhi, exp[:, 5])
        np.testing.assert_array_equal(tr + t0, exp[:, 6])
        # the edge cells were reduced like any other
        nu, nv = GRID.nu, GRID.nv
        for c in (0, nu * nv - 1, nv - 1, (nu - 1) * nv):
            assert band[c] or c in set(cells.tolist())
    assert e.points_outside == 3 * n_scans * 8
