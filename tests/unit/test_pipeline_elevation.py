"""ElevationGrid: inverse-variance fusion, change acceptance, wall faces."""

from __future__ import annotations

import numpy as np

from symeterd import geo
from symeterd.config import SiloConfig
from symeterd.pipeline.elevation import ElevationGrid
from symeterd.pipeline.scan_points import Points

SILO = SiloConfig(length_m=6.0, width_m=3.0, cell_m=0.1, margin_m=1.0, floor_slope_pct=0.0, axis_azimuth_deg=60.0)
GRID = geo.SiloGrid.from_config(SILO)


def patch_points(u0, u1, v0, v1, z, sigma, per_cell=4, rng=None, noise=None, t_ns=0) -> Points:
    """``per_cell`` points in every cell of the silo-frame rectangle, at height z(u, v)."""
    c = GRID.cell_m
    u = np.arange(u0 + c / 2, u1, c)
    v = np.arange(v0 + c / 2, v1, c)
    U, V = np.meshgrid(u, v, indexing="ij")
    offs = np.linspace(-0.3, 0.3, per_cell) * c
    uu = (U[..., None] + offs).ravel()
    vv = (V[..., None] + offs[::-1]).ravel()
    zz = np.broadcast_to(z(uu, vv) if callable(z) else z, uu.shape).astype(float).copy()
    if noise is not None:
        zz += noise(zz.shape)
    elif rng is not None:
        zz += rng.normal(0.0, sigma, zz.shape)
    en = GRID.silo_to_site(np.stack([uu, vv], axis=-1))
    xyz = np.column_stack([en, zz])
    return Points(xyz, np.full(zz.size, sigma**2), np.full(zz.size, t_ns, dtype=np.int64))


def cells(u0, u1, v0, v1):
    c = GRID.cell_m
    iu = np.arange(int(round((u0 - GRID.u0_m) / c)), int(round((u1 - GRID.u0_m) / c)))
    iv = np.arange(int(round((v0 - GRID.v0_m) / c)), int(round((v1 - GRID.v0_m) / c)))
    return np.ix_(iu, iv)


def test_unobserved_is_nan_and_snapshots_are_copies():
    e = ElevationGrid(GRID)
    a = e.snapshot_arrays()
    assert np.all(np.isnan(a["height_m"])) and np.all(a["count"] == 0) and np.all(a["last_seen_ns"] == 0)
    e.update(patch_points(1.0, 1.5, -0.5, 0.0, 0.7, 0.01, per_cell=1, t_ns=123))
    a = e.snapshot_arrays()
    sel = cells(1.0, 1.5, -0.5, 0.0)
    np.testing.assert_allclose(a["height_m"][sel], 0.7)
    assert np.all(a["last_seen_ns"][sel] == 123)
    assert np.isnan(a["height_m"]).sum() == GRID.nu * GRID.nv - 25
    a["height_m"][:] = 99.0
    assert np.nanmax(e.snapshot_arrays()["height_m"]) == 0.7


def test_variance_shrinks_as_one_over_n_on_a_static_surface():
    e = ElevationGrid(GRID)
    sigma = 0.02
    rng = np.random.default_rng(1)
    sel = cells(2.0, 3.0, -1.0, 1.0)
    for n in range(1, 31):
        # bounded noise (±1σ) so no scan departs by chance: the closed form is then exact
        e.update(patch_points(2.0, 3.0, -1.0, 1.0, 1.2, sigma, per_cell=1,
                              noise=lambda s: rng.uniform(-sigma, sigma, s)))
        a = e.snapshot_arrays()
        np.testing.assert_allclose(a["variance_m2"][sel], sigma**2 / n, rtol=1e-6)  # float32 storage
        assert np.all(a["count"][sel] == n)
    assert abs(np.mean(a["height_m"][sel]) - 1.2) < 1e-3
    assert np.max(np.abs(a["height_m"][sel] - 1.2)) < 3 * sigma / np.sqrt(30)
    assert e.cells_relearnt == 0


def test_change_accepted_within_a_few_scans_outliers_are_not():
    e = ElevationGrid(GRID)
    rng = np.random.default_rng(7)
    sigma = 0.01
    area = (0.5, 4.5, -1.0, 1.0)
    sel = cells(*area)

    def scan(z):
        return e.update(patch_points(*area, z, sigma, per_cell=4, rng=rng))

    for _ in range(20):
        scan(1.0)
    h = e.snapshot_arrays()["height_m"][sel]
    assert np.max(np.abs(h - 1.0)) < 0.01

    # a new 10 cm layer: held for one scan, learnt on the second (a cell whose two departing
    # scan means happen to disagree beyond 3σ restarts its confirmation: all within four scans)
    scan(1.10)
    assert np.max(np.abs(e.snapshot_arrays()["height_m"][sel] - 1.0)) < 0.01
    scan(1.10)
    h = e.snapshot_arrays()["height_m"][sel]
    assert np.mean(np.abs(h - 1.10) < 0.015) > 0.98
    scan(1.10)
    scan(1.10)
    assert np.max(np.abs(e.snapshot_arrays()["height_m"][sel] - 1.10)) < 0.015
    for _ in range(3):
        scan(1.10)
    a = e.snapshot_arrays()
    assert np.max(np.abs(a["height_m"][sel] - 1.10)) < 0.01
    assert np.max(a["count"][sel]) <= 4 * 7  # re-learnt from the new data only
    assert np.mean(a["count"][sel] == 4 * 7) > 0.95  # a scan beyond 3σ by chance is held, not fused

    # compaction: 5 cm down, learnt within three scans
    for _ in range(3):
        scan(1.05)
    assert np.max(np.abs(e.snapshot_arrays()["height_m"][sel] - 1.05)) < 0.015

    # one outlier scan (+30 cm everywhere) changes nothing, before or after the next good scan
    before = e.snapshot_arrays()
    scan(1.35)
    mid = e.snapshot_arrays()
    np.testing.assert_array_equal(mid["height_m"], before["height_m"])
    np.testing.assert_array_equal(mid["variance_m2"], before["variance_m2"])
    scan(1.05)
    after = e.snapshot_arrays()
    assert np.max(np.abs(after["height_m"][sel] - 1.05)) < 0.01
    # and an outlier followed by an unrelated departure does not combine into a re-learn
    scan(1.35)
    scan(0.80)
    assert np.max(np.abs(e.snapshot_arrays()["height_m"][sel] - 1.05)) < 0.01


def test_single_outlier_point_does_not_move_the_cell():
    e = ElevationGrid(GRID)
    rng = np.random.default_rng(2)
    area = (1.0, 2.0, 0.0, 1.0)
    sel = cells(*area)
    for _ in range(10):
        e.update(patch_points(*area, 0.5, 0.01, rng=rng))
    h0 = e.snapshot_arrays()["height_m"][sel].copy()
    p = patch_points(*area, 0.5, 0.01, rng=rng)
    z = p.xyz_site[:, 2].copy()
    z[::4] += 0.4  # one point in every cell is wild
    e.update(Points(np.column_stack([p.xyz_site[:, :2], z]), p.var_z, p.t_ns))
    np.testing.assert_array_equal(e.snapshot_arrays()["height_m"][sel], h0)


def test_points_outside_the_grid_are_dropped():
    e = ElevationGrid(GRID)
    far = Points(np.array([[1e3, 1e3, 1.0], [np.nan, 0.0, 1.0]]), np.array([1e-4, 1e-4]), np.zeros(2, dtype=np.int64))
    assert e.update(far) == 0
    assert e.points_outside == 2
    assert np.all(np.isnan(e.snapshot_arrays()["height_m"]))


def wall_face_points(z_lo, z_hi, rng, n=4000, side=+1) -> Points:
    """Returns from the inner face of the side wall at v = side·w/2, with up to 8 cm of
    horizontal noise into the silo (what the range noise of grazing beams does)."""
    half = SILO.width_m / 2
    u = rng.uniform(0.5, 4.5, n)
    v = side * (half - np.abs(rng.normal(0.0, 0.03, n)).clip(max=0.08))
    z = rng.uniform(z_lo, z_hi, n)
    en = GRID.silo_to_site(np.stack([u, v], axis=-1))
    return Points(np.column_stack([en, z]), np.full(n, 0.01**2), np.zeros(n, dtype=np.int64))


def merge(a: Points, b: Points) -> Points:
    return Points(np.vstack([a.xyz_site, b.xyz_site]), np.r_[a.var_z, b.var_z], np.r_[a.t_ns, b.t_ns])


def test_wall_faces_do_not_smear_into_the_interior():
    half = SILO.width_m / 2
    area = (0.5, 4.5, -half, half)
    band = cells(0.5, 4.5, half - 0.2, half)
    results = {}
    for margin in (0.0, 0.2):
        rng = np.random.default_rng(5)
        e = ElevationGrid(GRID, wall_margin_m=margin)
        for _ in range(5):  # scans seeing the silage and the face together
            e.update(merge(patch_points(*area, 1.0, 0.01, rng=rng), wall_face_points(1.0, 3.0, rng)))
        for _ in range(5):  # scans that see only the face near the wall (a tilted scan line)
            e.update(wall_face_points(1.3, 3.0, rng))
        results[margin] = e.snapshot_arrays()["height_m"][band]
    assert np.nanmax(results[0.0]) > 1.5  # without the rule the wall smears in
    assert np.max(np.abs(results[0.2] - 1.0)) < 0.05  # with it the band keeps the silage height


def test_rising_surface_is_still_learnt_next_to_the_wall():
    half = SILO.width_m / 2
    area = (0.5, 4.5, -half, half)
    band = cells(0.5, 4.5, half - 0.2, half)
    rng = np.random.default_rng(9)
    e = ElevationGrid(GRID)
    for z in [1.0] * 5 + [1.3] * 4:  # a new 30 cm layer, wall visible all along
        e.update(merge(patch_points(*area, z, 0.01, rng=rng), wall_face_points(z, 3.0, rng)))
    # the band follows its interior reference cell, which is updated first in each scan
    assert np.max(np.abs(e.snapshot_arrays()["height_m"][band] - 1.3)) < 0.05


def test_process_noise_lets_a_long_observed_cell_follow_a_small_drop():
    """A 3 cm settlement stays under a 3σ gate of a cell seen 40 times; with the random walk
    P += q·Δt the cell follows it within a few scans anyway."""
    area = (1.0, 2.0, -0.5, 0.5)
    sel = cells(*area)
    res = {}
    for q in (0.0, 1e-4):
        rng = np.random.default_rng(4)
        e = ElevationGrid(GRID, process_noise_m2_per_s=q)
        t = 1
        for _ in range(40):
            e.update(patch_points(*area, 1.0, 0.02, per_cell=2, rng=rng, t_ns=t))
            t += 1_000_000_000  # one scan per second over the cell
        for _ in range(4):
            e.update(patch_points(*area, 0.97, 0.02, per_cell=2, rng=rng, t_ns=t))
            t += 1_000_000_000
        res[q] = e.snapshot_arrays()["height_m"][sel]
    # scan by scan, chance departures find support in neighbours that departed in the previous
    # scan, so part of the drop is learnt without process noise too: most cells, not the mean, lag
    assert np.mean(np.abs(res[0.0] - 0.97) < 0.01) < 0.5  # without process noise most cells miss it
    assert abs(np.mean(res[1e-4]) - 0.97) < 0.01


def test_neighbour_support_learns_a_moving_front_at_first_sight():
    """Scans that each see a new row (a moving lidar line): after the first row, a 10 cm rise
    is learnt at each cell's first departing scan because the previous row departed alike; the
    first row, seen in one scan only, is learnt when the second row (another scan) confirms it."""
    e = ElevationGrid(GRID)
    rng = np.random.default_rng(8)
    for _ in range(5):
        e.update(patch_points(0.5, 4.5, -1.0, 1.0, 1.0, 0.01, rng=rng))
    c = GRID.cell_m
    for k in range(10):
        u0 = 1.0 + k * c
        e.update(patch_points(u0, u0 + c, -1.0, 1.0, 1.10, 0.01, rng=rng))
    h = e.snapshot_arrays()["height_m"][cells(1.0 + c, 2.0, -1.0, 1.0)]
    assert np.mean(np.abs(h - 1.10) < 0.02) > 0.95
    first = e.snapshot_arrays()["height_m"][cells(1.0, 1.0 + c, -1.0, 1.0)]
    assert np.mean(np.abs(first - 1.10) < 0.02) > 0.95


def test_pose_variance_is_not_averaged_down_within_a_scan():
    p = patch_points(1.0, 1.5, 0.0, 0.5, 0.5, 0.01, per_cell=16)
    pts = Points(p.xyz_site, p.var_z + 0.02**2, p.t_ns, var_pose=np.full(len(p), 0.02**2))
    e = ElevationGrid(GRID)
    e.update(pts)
    var = e.snapshot_arrays()["variance_m2"][cells(1.0, 1.5, 0.0, 0.5)]
    expect = (0.01**2 + 0.02**2) / 16 + 0.02**2
    np.testing.assert_allclose(var, expect, rtol=1e-6)  # float32 storage


def test_batched_fusion_matches_scan_by_scan():
    """grid_batch_scans > 1: the batch is fused in one call, scan by scan; a static surface, a new
    layer, a settlement and an outlier scan give exactly the map of fusing scan by scan."""
    area = (0.5, 4.5, -1.0, 1.0)
    sel = cells(*area)
    seq = [1.0] * 12 + [1.10] * 8 + [1.05] * 6 + [1.35] + [1.05] * 5
    maps, counters = {}, {}
    for batch in (1, 8):
        rng = np.random.default_rng(11)
        e = ElevationGrid(GRID, batch_scans=batch, process_noise_m2_per_s=1e-5)
        states = []
        for k, z in enumerate(seq):
            e.update(patch_points(*area, z, 0.01, per_cell=4, rng=rng, t_ns=1 + k * 25_000_000))
            if k in (11, 19, 25, 26, len(seq) - 1):
                states.append(e.snapshot_arrays())  # read-outs flush the batch
        maps[batch] = states
        counters[batch] = (e.points_fused, e.points_pending, e.cells_relearnt, e.scans)
    # (the earlier numpy batches emulated the rule and were bounded against it: 5 mm, 10 % variance)
    for a, b in zip(maps[1], maps[8]):
        for k in a:
            np.testing.assert_array_equal(a[k], b[k])
    assert counters[1] == counters[8]
    last = maps[8][-1]
    assert np.max(np.abs(last["height_m"][sel] - 1.05)) < 0.01  # the outlier scan left no trace
    assert e.scans == len(seq) and e.nbytes < 80 * GRID.nu * GRID.nv


def test_soft_step_inside_the_gate_is_learnt_not_absorbed():
    """A cell unseen for a minute carries a wide random-walk variance; a 9 cm rise seen by one
    noisy scan then sits inside the 3σ gate (at 2.7σ). Fused, it would move the cell only by
    the Kalman gain (≈ 0.6: 3–4 cm short); a step that two neighbours took alike in earlier
    scans is a change and is learnt from the new scan."""
    sigma, q, step = 0.02, 1e-5, 0.09
    area = (1.0, 2.0, -1.0, 1.0)
    c = GRID.cell_m
    res = {}
    for soft in (2.5, 3.0):  # 3.0 = k: no soft departures
        e = ElevationGrid(GRID, process_noise_m2_per_s=q, soft_k_sigma=soft)
        rng = np.random.default_rng(3)
        bounded = lambda s: rng.uniform(-0.3 * sigma, 0.3 * sigma, s)  # noqa: E731 - no chance departures
        for k in range(5):
            e.update(patch_points(*area, 1.0, sigma, per_cell=1, noise=bounded, t_ns=1 + k * 25_000_000))
        t = 60_000_000_000
        for k in range(10):  # the lidar line moves over the new layer, one row per scan
            u0 = area[0] + k * c
            e.update(patch_points(u0, u0 + c, -1.0, 1.0, 1.0 + step, sigma, per_cell=1, noise=bounded,
                                  t_ns=t + k * 25_000_000))
        res[soft] = e.snapshot_arrays()["height_m"][cells(area[0] + 2 * c, area[1], -0.9, 0.9)]
    assert np.max(np.abs(res[2.5] - (1.0 + step))) < 0.01  # learnt from the new scan
    assert np.min(np.abs(res[3.0] - (1.0 + step))) > 0.02  # absorbed: stuck part-way


def test_a_cell_seen_after_its_neighbours_learnt_a_step_takes_it_at_first_sight():
    """A row the lidar misses while its neighbours learn a 10 cm layer (and are then seen calm
    again, which clears their step records) is seen once afterwards: its one departing scan is
    supported by the neighbours' estimates, which stand off its old height by the same step.
    The same single scan with the neighbours still at the old height is an outlier: held."""
    c = GRID.cell_m
    area, row = (1.0, 3.0, -1.0, 1.0), (2.0, 2.0 + c, -1.0, 1.0)
    res = {}
    for layer in (True, False):
        e = ElevationGrid(GRID)
        rng = np.random.default_rng(5)
        t = 1
        for _ in range(5):
            e.update(patch_points(*area, 1.0, 0.01, rng=rng, t_ns=t))
            t += 25_000_000
        for _ in range(4):  # the neighbours: the layer (or the old surface again), the row unseen
            for a in ((1.0, 2.0, -1.0, 1.0), (2.0 + c, 3.0, -1.0, 1.0)):
                e.update(patch_points(*a, 1.10 if layer else 1.0, 0.01, rng=rng, t_ns=t))
            t += 25_000_000
        seen0 = e.snapshot_arrays()["last_seen_ns"][cells(*row)].copy()
        e.update(patch_points(*row, 1.10, 0.01, rng=rng, t_ns=t))  # the row, once
        a = e.snapshot_arrays()
        assert np.all(a["last_seen_ns"][cells(*row)] > seen0)
        res[layer] = a["height_m"][cells(*row)]
    assert np.max(np.abs(res[True] - 1.10)) < 0.015  # taken at first sight
    assert np.max(np.abs(res[False] - 1.0)) < 0.01  # a single departing scan alone: not taken


def test_an_outlier_scan_over_the_edge_of_the_known_area_does_not_support_itself():
    """A scan +30 cm everywhere that also covers never-seen cells next to the known area: those
    start at its height, but a neighbour first seen in that scan is no support for the known
    cells' departure from it."""
    e = ElevationGrid(GRID)
    rng = np.random.default_rng(6)
    known, wide = (1.0, 2.0, -1.0, 1.0), (1.0, 3.0, -1.0, 1.0)
    for k in range(5):
        e.update(patch_points(*known, 1.0, 0.01, rng=rng, t_ns=1 + k * 25_000_000))
    e.update(patch_points(*wide, 1.30, 0.01, rng=rng, t_ns=200_000_000))
    a = e.snapshot_arrays()
    assert np.max(np.abs(a["height_m"][cells(*known)] - 1.0)) < 0.01
    assert np.all(np.abs(a["height_m"][cells(2.0, 3.0, -1.0, 1.0)] - 1.30) < 0.03)  # new cells: first sight


def _pose_scan(z, t_ns, area=(1.0, 3.0, -1.0, 1.0), var_range=1e-4, var_pose=4e-4) -> Points:
    """One scan of a flat patch at height z, its variance dominated by the (shared) pose part."""
    p = patch_points(*area, z, 0.0, per_cell=4, t_ns=t_ns)
    n = len(p)
    return Points(p.xyz_site, np.full(n, var_range + var_pose), p.t_ns, var_pose=np.full(n, var_pose))


def test_a_disturbed_cell_relearns_a_sink_an_undisturbed_one_ignores_an_outlier():
    # a well-seen surface (40 scans, P ~ 1e-5): a 3 cm step is inside the 3-sigma gate (the
    # scan's sigma ~2.1 cm is the pose's) and, fused as consistent, would move the estimate by
    # only ~2 %. A tyre pass is a known disturbance: disturb() inflates the variance of the
    # cells it swept, so the next scans re-learn the sunk surface; the others keep their precision.
    e = ElevationGrid(GRID, process_noise_m2_per_s=0.0)
    for k in range(40):
        e.update(_pose_scan(1.0, 10 + k))
    a = e.snapshot_arrays()
    sel_d, sel_u = cells(1.0, 2.0, -1.0, 1.0), cells(2.0, 3.0, -1.0, 1.0)
    assert np.all(a["variance_m2"][sel_d] < 2e-5)
    d_flat = np.ravel_multi_index(np.meshgrid(*[np.ravel(x) for x in sel_d], indexing="ij"), (GRID.nu, GRID.nv)).ravel()
    e.disturb(d_flat, 4e-3)
    a = e.snapshot_arrays()
    np.testing.assert_allclose(a["variance_m2"][sel_d], a["variance_m2"][sel_u] + 4e-3, rtol=1e-5)
    # the tyres sank the disturbed half by 3 cm; the other half sees a +3 cm outlier scan (a
    # pose error inside the gate), then the surface as before
    e.update(_pose_scan(0.97, 100, area=(1.0, 2.0, -1.0, 1.0)))
    e.update(_pose_scan(1.03, 100, area=(2.0, 3.0, -1.0, 1.0)))
    e.update(_pose_scan(0.97, 101, area=(1.0, 2.0, -1.0, 1.0)))
    e.update(_pose_scan(1.0, 101, area=(2.0, 3.0, -1.0, 1.0)))
    a = e.snapshot_arrays()
    assert np.all(np.abs(a["height_m"][sel_d] - 0.97) < 0.004)  # re-learnt within two scans
    assert np.all(np.abs(a["height_m"][sel_u] - 1.0) < 0.002)  # the outlier barely moved it
    assert e.cells_relearnt == 0  # both were consistent scans: the gain did it, not a re-learn
    # without the disturbance the same sink is followed by a few millimetres only
    f = ElevationGrid(GRID, process_noise_m2_per_s=0.0)
    for k in range(40):
        f.update(_pose_scan(1.0, 10 + k))
    f.update(_pose_scan(0.97, 100))
    f.update(_pose_scan(0.97, 101))
    assert np.all(f.snapshot_arrays()["height_m"][sel_d] > 0.995)


def test_disturb_leaves_unobserved_cells_unobserved_and_ignores_zero():
    e = ElevationGrid(GRID)
    e.update(_pose_scan(1.0, 10))
    v0 = e.snapshot_arrays()["variance_m2"].copy()
    e.disturb(np.arange(GRID.nu * GRID.nv), 0.0)
    np.testing.assert_array_equal(e.snapshot_arrays()["variance_m2"], v0)
    e.disturb(np.arange(GRID.nu * GRID.nv), 1e-3)
    a = e.snapshot_arrays()
    seen = np.isfinite(v0)
    np.testing.assert_allclose(a["variance_m2"][seen], v0[seen] + 1e-3, rtol=1e-5)
    assert np.all(np.isnan(a["variance_m2"][~seen])) and np.all(np.isnan(a["height_m"][~seen]))
