"""Simulated silo world: ray casts against closed forms, heap volume, compaction law."""

import math

import numpy as np
import pytest

from symeterd.config import Config
from symeterd.geo import SiloGrid
from symeterd.sim.world import HEAP_TOE_U_M, RAMP_SLOPE, SiloWorld


def make_world(heap=0.0, slope_pct=0.0, back_wall=True, **silo):
    cfg = Config().replace(silo={"floor_slope_pct": slope_pct, "back_wall": back_wall, **silo}, sim={"heap_height_m": heap})
    return cfg, SiloWorld.from_config(cfg)


def cast1(w, o, d, max_range=30.0):
    return float(w.cast_rays(np.array([o], float), np.array([d], float), max_range)[0])


@pytest.mark.parametrize("elev_deg", [5.0, 12.0, 30.0, 60.0, 89.0])
@pytest.mark.parametrize("az_deg", [0.0, 20.0, -35.0, 180.0])
def test_flat_floor_range_is_h_over_sin(elev_deg, az_deg):
    _, w = make_world()
    h = 3.1
    e, a = math.radians(elev_deg), math.radians(az_deg)
    d = (math.cos(e) * math.cos(a), math.cos(e) * math.sin(a), -math.sin(e))
    r = cast1(w, (12.0, 0.0, h), d)
    expect = h / math.sin(e)
    # rays that would reach a wall first are not this test's business
    hit = np.array([12.0, 0.0, h]) + expect * np.array(d)
    if abs(hit[1]) < 5.0 and hit[0] < 30 and expect <= 30:  # the floor, or the flat apron past the open end
        assert r == pytest.approx(expect, abs=1e-6)
    else:  # a wall stands before the floor point, or the floor is beyond the sensor's range
        assert math.isnan(r) or r < expect - 1e-3


def test_sloped_floor_closed_form():
    _, w = make_world(slope_pct=2.0)
    s = 0.02
    for e_deg in (10.0, 25.0, 45.0):
        e = math.radians(e_deg)
        u0, z0 = 6.0, 3.0
        r = cast1(w, (u0, 0.5, z0), (math.cos(e), 0.0, -math.sin(e)))
        assert r == pytest.approx((z0 - s * u0) / (math.sin(e) + s * math.cos(e)), abs=1e-6)
    # apron outside the open end is flat at z = 0
    assert cast1(w, (-2.0, 0.0, 2.0), (0, 0, -1)) == pytest.approx(2.0, abs=1e-9)


def test_vertical_side_walls():
    cfg, w = make_world()
    W = cfg.silo.width_m
    assert cast1(w, (10.0, 0.0, 1.0), (0, 1, 0)) == pytest.approx(W / 2)
    assert cast1(w, (10.0, 1.0, 1.0), (0, -1, 0)) == pytest.approx(W / 2 + 1.0)
    a = math.radians(40.0)
    assert cast1(w, (10.0, 0.0, 1.0), (math.cos(a), math.sin(a), 0)) == pytest.approx((W / 2) / math.sin(a))
    # from outside onto the outer face
    T = cfg.silo.wall_thickness_m
    assert cast1(w, (10.0, W / 2 + T + 2.0, 1.0), (0, -1, 0)) == pytest.approx(2.0)
    # over the wall (above its top) nothing is hit within 30 m sideways
    assert math.isnan(cast1(w, (10.0, 0.0, cfg.silo.wall_height_m + 0.2), (0, 1, 0)))


def test_wall_box_tops_and_back_wall():
    cfg, w = make_world(slope_pct=1.0)
    s, W, T, H, L = 0.01, cfg.silo.width_m, cfg.silo.wall_thickness_m, cfg.silo.wall_height_m, cfg.silo.length_m
    u = 12.0
    assert cast1(w, (u, W / 2 + T / 2, 6.0), (0, 0, -1)) == pytest.approx(6.0 - (s * u + H), abs=1e-9)
    assert cast1(w, (u, -W / 2 - T / 2, 6.0), (0, 0, -1)) == pytest.approx(6.0 - (s * u + H), abs=1e-9)
    assert cast1(w, (L - 5.0, 0.0, 1.0), (1, 0, 0)) == pytest.approx(5.0)
    assert cast1(w, (L + T / 2, 0.0, 6.0), (0, 0, -1)) == pytest.approx(6.0 - (s * L + H), abs=1e-9)
    # an oblique ray onto the wall top: z0 - t sin e = s u(t) + H
    e = math.radians(30)
    o = np.array([u, W / 2 + 0.01 - 2.0 * math.cos(e), H + 2.0 * math.sin(e) + s * u])
    r = cast1(w, o, (0.0, math.cos(e), -math.sin(e)))
    assert r == pytest.approx(2.0, abs=1e-6)
    _, w2 = make_world(back_wall=False)
    assert math.isnan(cast1(w2, (L - 5.0, 0.0, 1.0), (1, 0, 0), max_range=4.9 + 5.0 - 1.0))


def test_heap_flat_top_and_ramp():
    cfg, w = make_world(heap=1.5, slope_pct=1.0)
    H, s = 1.5, 0.01
    assert cast1(w, (15.0, 0.0, 5.0), (0, 0, -1)) == pytest.approx(5.0 - (s * 15.0 + H), abs=1e-9)
    u = HEAP_TOE_U_M + 2.0
    assert cast1(w, (u, 1.0, 5.0), (0, 0, -1)) == pytest.approx(5.0 - (s * u + RAMP_SLOPE * 2.0), abs=1e-9)
    # horizontal ray along +u at 0.5 m hits the ramp where its thickness is 0.5 - floor
    z = 0.5
    r = cast1(w, (-2.0, 0.0, z), (1, 0, 0))
    u_hit = -2.0 + r
    assert z == pytest.approx(s * u_hit + RAMP_SLOPE * (u_hit - HEAP_TOE_U_M), abs=1e-6)
    # upward rays hit nothing; beyond max range is NaN
    assert math.isnan(cast1(w, (15.0, 0.0, 5.0), (0, 0, 1)))
    assert math.isnan(cast1(w, (15.0, 0.0, 5.0), (0, 0, -1), max_range=2.0))


def test_vectorised_scan_matches_single_rays_and_lies_on_surfaces():
    cfg, w = make_world(heap=1.5, slope_pct=1.0)
    rng = np.random.default_rng(3)
    n = 400
    o = np.column_stack([rng.uniform(-2, 28, n), rng.uniform(-4, 4, n), rng.uniform(2.5, 5.0, n)])
    d = rng.normal(size=(n, 3))
    d[:, 2] = -np.abs(d[:, 2]) - 0.05
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    r = w.cast_rays(o, d)
    single = np.array([cast1(w, o[i], d[i]) for i in range(20)])
    np.testing.assert_array_equal(np.isnan(single), np.isnan(r[:20]))
    np.testing.assert_allclose(single[~np.isnan(single)], r[:20][~np.isnan(single)], atol=1e-9)
    ok = ~np.isnan(r)
    p = o[ok] + r[ok, None] * d[ok]
    inside = (np.abs(p[:, 1]) < 4.99) & (p[:, 0] < 29.99)
    gap = p[inside, 2] - w.surface_z(p[inside, 0], p[inside, 1])
    assert np.abs(gap).max() < 1e-4


def test_initial_heap_volume_matches_analytic():
    for back_wall in (True, False):
        cfg, w = make_world(heap=1.5, slope_pct=1.0, back_wall=back_wall)
        H, L, W = 1.5, cfg.silo.length_m, cfg.silo.width_m
        R = H / RAMP_SLOPE
        n_ramps = 1 if back_wall else 2
        expect = W * H * (L - HEAP_TOE_U_M - R * n_ramps / 2)
        assert w.true_volume_m3() == pytest.approx(expect, rel=1e-9)
    _, empty = make_world(heap=0.0)
    assert empty.true_volume_m3() == 0.0


def test_layer_and_compaction_conserve_mass():
    cfg, w = make_world(heap=1.0)
    v0, m0 = w.true_volume_m3(), w.true_mass_kg()
    w.lay_layer(10.0, 20.0, 0.3, taper_m=1.0)
    W = cfg.silo.width_m
    assert w.true_volume_m3() - v0 == pytest.approx(W * 0.3 * (10.0 - 1.0), rel=1e-3)
    assert w.true_mass_kg() - m0 == pytest.approx(W * 0.3 * 9.0 * w.rho_0, rel=1e-3)
    m1, h_before = w.true_mass_kg(), float(w.heap_thickness(np.array([15.0]), np.array([0.0]))[0])
    for n in range(1, 6):
        w.compact((15.0, 0.0), 0.0, 0.5, 0.65)
        h = float(w.heap_thickness(np.array([15.0]), np.array([0.0]))[0])
        hf = 1.0 + 0.3 * w.rho_0 / w.rho_f
        assert h == pytest.approx(hf + (1 - w.k_pass) ** n * (h_before - hf), abs=1e-9)
    assert w.true_mass_kg() == pytest.approx(m1, rel=1e-12)
    # the lidar sees the compacted surface
    assert cast1(w, (15.0, 0.0, 5.0), (0, 0, -1)) == pytest.approx(5.0 - h, abs=1e-9)


def test_world_uses_silo_grid_frame():
    cfg = Config().replace(silo={"axis_azimuth_deg": 30.0, "floor_slope_pct": 0.0}, sim={"heap_height_m": 0.0})
    w = SiloWorld.from_config(cfg)
    g = SiloGrid.from_config(cfg.silo)
    # a horizontal ray from the silo axis towards +v (site: along g.v_axis) meets the wall at W/2
    en0 = g.silo_to_site(np.array([10.0, 0.0]))
    v = g.v_axis
    r = w.cast_rays_site(np.array([[en0[0], en0[1], 1.0]]), np.array([[v[0], v[1], 0.0]]))
    assert r[0] == pytest.approx(cfg.silo.width_m / 2)


def test_wall_slabs_equal_the_general_half_space_clipping():
    """The slab form of the wall boxes gives the same distances and incidence as the general
    Cyrus-Beck half-space form, also for rays parallel to faces and with no back wall."""
    from symeterd.config import Config

    rng = np.random.default_rng(7)
    n = 20000
    for back in (True, False):
        w = SiloWorld.from_config(Config().replace(silo={"back_wall": back}))
        O = np.column_stack([rng.uniform(-5, 35, n), rng.uniform(-7, 7, n), rng.uniform(0.2, 5, n)])
        D = rng.normal(size=(n, 3))
        D[:500, 0] = 0.0
        D[500:1000, 1] = 0.0
        D /= np.linalg.norm(D, axis=1, keepdims=True)
        t1, b1, f1 = w._cast_walls(O, D)
        n1 = w._wall_normals(b1, f1)
        t0, n0 = w._cast_walls_planes(O, D)
        hit = np.isfinite(t0)
        assert np.array_equal(np.isfinite(t1), hit) and hit.sum() > 1000
        np.testing.assert_allclose(t1[hit], t0[hit], atol=1e-9)
        np.testing.assert_allclose(np.abs((D * n1).sum(1))[hit], np.abs((D * n0).sum(1))[hit], atol=1e-12)


def test_march_shortcuts_give_the_same_ranges_for_any_guess():
    """The previous-scan guess and the band bound along u only skip samples: the ranges and
    incidence cosines are identical to the full march, whatever the guess."""
    cfg, w = make_world(heap=1.5, slope_pct=1.0)
    w.dump_load(12.0, 1.0, 6000.0)  # a mound raises the band maxima locally
    w.compact(np.array([8.0, 0.0]), 0.3, 0.6, 0.6)
    rng = np.random.default_rng(11)
    n = 3000
    o = np.column_stack([rng.uniform(-3, 29, n), rng.uniform(-4.5, 4.5, n), rng.uniform(0.5, 5.0, n)])
    d = rng.normal(size=(n, 3))
    d[:, 2] = -np.abs(d[:, 2]) * rng.uniform(0.0, 1.0, n)
    d[:100, 2] = np.abs(d[:100, 2])  # some rays climb
    r0, c0 = w.cast_rays(o, d, return_cos=True)
    band_max = w._band_max
    w._band_max = np.full_like(band_max, np.inf)  # no bound: every sample of the slab
    r_full, c_full = w.cast_rays(o, d, return_cos=True)
    w._band_max = band_max
    np.testing.assert_array_equal(r0, r_full)
    np.testing.assert_array_equal(c0, c_full)
    for guess in (r0, 0.5 * r0, np.full(n, 0.1), rng.uniform(0, 40, n), np.full(n, np.nan)):
        r, c = w.cast_rays(o, d, return_cos=True, t_guess=guess)
        np.testing.assert_array_equal(r, r0)
        np.testing.assert_array_equal(c, c0)
    assert np.isfinite(r0).sum() > 2000


def test_terrain_normal_is_the_exact_normal_of_planes():
    cfg, w = make_world(heap=1.5, slope_pct=1.0)
    s = 0.01
    u = HEAP_TOE_U_M + np.array([0.7, 2.33, 4.9])  # on the 1:4 ramp
    n = w.terrain_normal(u, np.array([0.0, 1.3, -2.0]))
    expect = np.array([-(RAMP_SLOPE + s), 0.0, 1.0]) / math.hypot(RAMP_SLOPE + s, 1.0)
    np.testing.assert_allclose(n, np.tile(expect, (3, 1)), atol=1e-9)
    # beyond the grid (outside the walls) the surface is flat in the clamped direction
    np.testing.assert_allclose(w.terrain_normal([12.0], [20.0])[0], np.array([-s, 0, 1]) / math.hypot(s, 1), atol=1e-9)
    # a vertical ray onto the ramp meets it at cos = 1 / |(slope, 0, 1)|
    _, cos = w.cast_rays(np.array([[u[1], 0.0, 4.0]]), np.array([[0.0, 0.0, -1.0]]), return_cos=True)
    assert cos[0] == pytest.approx(1.0 / math.hypot(RAMP_SLOPE + s, 1.0), abs=1e-9)


def test_rectangles_in_one_query_equal_one_by_one():
    from symeterd.sim.world import points_in_rect, points_in_rects

    rng = np.random.default_rng(2)
    c = rng.uniform(-1, 6, (6, 2))
    yaw, ln, wd = rng.uniform(-3, 3, 6), rng.uniform(0.2, 0.9, 6), rng.uniform(0.2, 0.7, 6)
    many = points_in_rects(c, yaw, ln, wd, 0.025, 0.05, 100, -0.5, 0.05, 80)
    for i in range(6):
        one = points_in_rect(c[i], yaw[i], ln[i], wd[i], 0.025, 0.05, 100, -0.5, 0.05, 80)
        np.testing.assert_array_equal(np.sort(many[i]), np.sort(one))
        # the brute force: every grid point tested
        gx, gy = np.meshgrid(0.025 + 0.05 * np.arange(100), -0.5 + 0.05 * np.arange(80), indexing="ij")
        px, py = gx - c[i, 0], gy - c[i, 1]
        inside = (np.abs(px * np.cos(yaw[i]) + py * np.sin(yaw[i])) <= ln[i] / 2) & (np.abs(-px * np.sin(yaw[i]) + py * np.cos(yaw[i])) <= wd[i] / 2)
        np.testing.assert_array_equal(np.sort(many[i]), np.flatnonzero(inside.reshape(-1)))


def test_a_strip_against_the_back_wall_has_no_taper_there_and_holds_its_mass():
    """Forage pushed against the back wall fills up to it (a taper would leave a gully the
    forward lidar cannot see into: docs/simulator.md); the other end and a mid-silo strip taper."""
    cfg, w = make_world(heap=1.0)
    L = cfg.silo.length_m
    prof = w.strip_profile(L - 8.0, L, taper_m=1.0)
    u = w.u_nodes
    inside = (u > L - 7.0) & (u <= L + 1e-9)
    assert np.all(prof[inside] == 1.0)
    ramp = (u > L - 8.0) & (u < L - 7.0)
    assert np.all((prof[ramp] > 0) & (prof[ramp] < 1))
    mid = w.strip_profile(10.0, 18.0, taper_m=1.0)
    assert mid[np.argmin(np.abs(u - 17.75))] == pytest.approx(0.25, abs=0.03)
    m0, h0 = w.true_mass_kg(), float(w.heap_thickness(np.array([L - 0.1]), np.array([0.0]))[0])
    d = w.lay_mass(L - 8.0, L, 6000.0)
    assert w.true_mass_kg() - m0 == pytest.approx(6000.0, rel=1e-6)
    assert float(w.heap_thickness(np.array([L - 0.1]), np.array([0.0]))[0]) - h0 == pytest.approx(d, rel=1e-6)
