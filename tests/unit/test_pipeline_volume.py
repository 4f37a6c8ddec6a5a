"""compute_volume: boxes and wedges on a sloped floor, unobserved area never filled."""

from __future__ import annotations

import math

import numpy as np
import pytest

from symeterd import geo
from symeterd.config import SiloConfig
from symeterd.pipeline.volume import compute_volume

SILO = SiloConfig(length_m=20.0, width_m=8.0, cell_m=0.1, margin_m=2.0, floor_slope_pct=1.5)
GRID = geo.SiloGrid.from_config(SILO)
U, V = GRID.cell_centres()
FLOOR = GRID.floor_z(U)
INSIDE = GRID.inside_mask()
A = GRID.cell_area_m2


def test_footprint_matches_the_silo():
    v = compute_volume(np.full((GRID.nu, GRID.nv), np.nan), np.full((GRID.nu, GRID.nv), np.nan), GRID)
    assert math.isclose(v.footprint_area_m2, 20.0 * 8.0, rel_tol=1e-9)
    assert v.volume_m3 == 0.0 and v.observed_area_m2 == 0.0 and v.unobserved_area_m2 == v.footprint_area_m2
    assert v.coverage == 0.0


def test_box_on_a_sloped_floor():
    box = (U > 5.0) & (U < 9.0) & (V > -1.0) & (V < 1.0)
    h = np.where(box, FLOOR + 1.25, np.nan)
    P = np.where(box, 1e-4, np.nan)
    v = compute_volume(h, P, GRID)
    assert math.isclose(v.volume_m3, 4.0 * 2.0 * 1.25, rel_tol=1e-9)
    assert math.isclose(v.observed_area_m2, 8.0, rel_tol=1e-9)
    assert math.isclose(v.unobserved_area_m2, 160.0 - 8.0, rel_tol=1e-9)
    n = int(box.sum())
    assert math.isclose(v.std_m3, A * math.sqrt(n * 1e-4), rel_tol=1e-9)  # independent cells


def test_wedge_over_the_whole_footprint():
    """h − floor = 0.1·u over 0 ≤ u ≤ 20, |v| ≤ 4: V = 0.1 · L²/2 · W = 160 m³ (midpoint rule exact)."""
    h = FLOOR + 0.1 * U
    v = compute_volume(h, np.full_like(h, 4e-4), GRID)
    assert math.isclose(v.volume_m3, 0.1 * 20.0**2 / 2 * 8.0, rel_tol=1e-9)
    assert v.unobserved_area_m2 < 1e-9 and math.isclose(v.coverage, 1.0)


def test_outside_cells_and_below_floor_do_not_count():
    h = np.where(INSIDE, FLOOR - 0.2, FLOOR + 3.0)  # walls and apron high, inside below the floor
    v = compute_volume(h, np.full_like(h, 1e-4), GRID)
    assert v.volume_m3 == 0.0 and v.std_m3 == 0.0
    assert math.isclose(v.observed_area_m2, 160.0, rel_tol=1e-9)


def test_unobserved_cells_are_not_filled():
    h = FLOOR + 2.0
    hole = (U > 10.0) & (U < 12.0) & (V > 0.0) & (V < 4.0)
    h = np.where(hole, np.nan, h)
    v = compute_volume(h, np.full_like(h, 1e-4), GRID)
    assert math.isclose(v.volume_m3, 2.0 * (160.0 - 8.0), rel_tol=1e-9)
    assert math.isclose(v.unobserved_area_m2, 8.0, rel_tol=1e-9)


def test_common_mode_std_and_survey_floor():
    from symeterd.pipeline.volume import FloorModel, volume_between

    h = np.where(INSIDE, FLOOR + 1.0, np.nan)
    P = np.full_like(h, 1e-4)
    v = compute_volume(h, P, GRID, common_std_m=0.01)
    n = int(INSIDE.sum())
    assert math.isclose(v.std_common_m3, A * n * 0.01, rel_tol=1e-9)
    assert math.isclose(v.std_independent_m3, A * math.sqrt(n * 1e-4), rel_tol=1e-9)
    assert math.isclose(v.std_m3, math.hypot(v.std_common_m3, v.std_independent_m3), rel_tol=1e-9)
    # a survey that found the floor 10 cm higher than the plane over half the silo
    survey = np.where(INSIDE & (U < 10.0), FLOOR + 0.1, FLOOR)
    survey[(U > 15.0) & (U < 16.0)] = np.nan  # unseen by the survey: the fitted plane is used
    fm = FloorModel.from_survey(GRID, survey)
    assert fm.source == "survey" and np.all(np.isfinite(fm.z))
    v2 = compute_volume(h, P, GRID, floor=fm)
    assert v.volume_m3 - v2.volume_m3 == pytest.approx(10.0 * 8.0 * 0.1, rel=0.02)
    assert FloorModel.from_survey(GRID, np.full_like(h, np.nan)).source == "plane"
    # a layer: the volume between the surface and the surface below
    lower = np.where(INSIDE, FLOOR + 0.7, np.nan)
    lay = volume_between(h, P, lower, GRID)
    assert math.isclose(lay.volume_m3, 0.3 * 160.0, rel_tol=1e-9)


def test_noise_over_a_bare_floor_does_not_read_as_volume():
    """max(h − f, 0) of noise has a positive mean; within 3σ of the floor the signed sum is used."""
    rng = np.random.default_rng(3)
    sigma = 0.015
    h = np.where(INSIDE, FLOOR + rng.normal(0.0, sigma, FLOOR.shape), np.nan)
    P = np.where(INSIDE, sigma**2, np.nan)
    v = compute_volume(h, P, GRID)
    n = int(INSIDE.sum())
    clamped_bias = A * n * sigma / math.sqrt(2 * math.pi)  # what the plain clamp would read (≈ 1 m³ here)
    assert abs(v.volume_m3) < 0.1 * clamped_bias
    assert abs(v.volume_m3) < 4 * A * math.sqrt(n) * sigma  # within the noise of the sum
    # a cell well below the floor (a dip, a floor model error) is still clamped
    h2 = h.copy()
    h2[INSIDE] = FLOOR[INSIDE] - 0.5
    assert compute_volume(h2, P, GRID).volume_m3 == 0.0


def test_gap_filling_uses_only_cells_inside_the_walls():
    """An unhit floor cell next to the wall must not take the wall top (outside the footprint)."""
    h = np.where(INSIDE, FLOOR, 3.0)  # wall tops and the margin observed at 3 m
    P = np.full(h.shape, 1e-4)
    edge = INSIDE & ~np.roll(INSIDE, 1, axis=1)  # the first inside column at one side wall
    holes = edge & (np.arange(GRID.nu)[:, None] % 2 == 0)  # every other cell of it unhit,
    holes &= np.roll(INSIDE, 1, axis=0) & np.roll(INSIDE, -1, axis=0)  # between two seen cells
    h[holes] = np.nan
    v = compute_volume(h, P, GRID, gap_fill_cells=3)
    assert v.interpolated_area_m2 == pytest.approx(int(holes.sum()) * A)
    assert abs(v.interpolated_volume_m3) < 1e-9 and abs(v.volume_m3) < 1e-9



def test_gap_filling_bridges_gaps_but_does_not_grow_the_edges():
    """Reach 3 cells: a gap between observed cells on opposite sides (row or column)
    up to 5 cells wide is bridged by linear interpolation; the cells beyond a straight edge of
    the observed area are not (they have observed cells on one side only)."""
    from symeterd.pipeline.volume import fill_gaps

    seen = INSIDE & (U > 2.0) & (U < 12.0)  # the observed area, straight edges at u = 2 and 12
    h = np.where(seen, FLOOR + 0.02 * U, np.nan)  # a wedge: linear interpolation is exact
    P = np.where(seen, 1e-4, np.nan)
    iu0 = int(np.argmax(U[:, 0] > 5.0))
    h[iu0:iu0 + 5, :] = np.nan  # a 5-row stripe unhit (bridged along u)
    iu1 = int(np.argmax(U[:, 0] > 9.0))
    h[iu1:iu1 + 7, :] = np.nan  # a 7-row stripe: too wide
    hf, pf, filled = fill_gaps(h, P, INSIDE, 3)
    assert np.all(filled[iu0:iu0 + 5][INSIDE[iu0:iu0 + 5]])
    np.testing.assert_allclose(hf[iu0:iu0 + 5][INSIDE[iu0:iu0 + 5]], (FLOOR + 0.02 * U)[iu0:iu0 + 5][INSIDE[iu0:iu0 + 5]],
                               atol=1e-9)
    assert not filled[iu1:iu1 + 7].any()
    assert not filled[~seen & ((U < 2.0) | (U > 12.0))].any()  # no growth beyond the edges
    assert np.all(pf[filled] >= 1e-4 + 0.02**2 - 1e-12)


def test_tiled_volume_equals_the_full_computation():
    """The mapper's per-tile volume, updated only on dirty tiles, equals compute_volume."""
    from symeterd.pipeline.volume import TiledVolume

    rng = np.random.default_rng(5)
    tiles = TiledVolume(GRID, 3, 16)
    h = np.full(FLOOR.shape, np.nan)
    P = np.full(FLOOR.shape, np.nan)
    dirty = np.ones((tiles.ntu, tiles.ntv), dtype=bool)
    for k in range(6):
        # a patch of the surface changes, with unhit cells in it; only its tiles (and those
        # within the gap reach) are dirty
        u0, v0 = rng.uniform(0, 15), rng.uniform(-4, 2)
        patch = (U > u0) & (U < u0 + 4) & (V > v0) & (V < v0 + 2) & (rng.random(U.shape) > 0.2)
        h = np.where(patch, FLOOR + rng.uniform(0.5, 2.0), h)
        P = np.where(patch, rng.uniform(1e-5, 1e-3, U.shape), P)
        iu, iv = np.nonzero(patch)
        for du in (-5, 5):  # gap_halo(3)
            for dv in (-5, 5):
                dirty[np.clip(iu + du, 0, GRID.nu - 1) // 16, np.clip(iv + dv, 0, GRID.nv - 1) // 16] = True
        got = tiles.update(h, P, FLOOR, dirty, common_std_m=0.005)
        dirty[:] = False
        want = compute_volume(h, P, GRID, common_std_m=0.005, gap_fill_cells=3)
        for f in ("volume_m3", "std_m3", "observed_area_m2", "unobserved_area_m2", "interpolated_area_m2",
                  "interpolated_volume_m3", "std_common_m3"):
            assert getattr(got, f) == pytest.approx(getattr(want, f), rel=1e-9, abs=1e-9), f
    assert want.interpolated_area_m2 > 0
