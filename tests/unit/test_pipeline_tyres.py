"""The tyres as height probes: contact cells and heights (PassCounter) and their fusion into
the elevation grid (ElevationGrid.observe_contacts, the mapper)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from symeterd import geo
from symeterd.config import Config
from symeterd.messages import FixType, Pose
from symeterd.pipeline.compaction import PassCounter
from symeterd.pipeline.elevation import TILE_CELLS, ElevationGrid

CFG = Config().replace(silo={"length_m": 20.0, "width_m": 8.0, "axis_azimuth_deg": 90.0, "floor_slope_pct": 0.0,
                             "margin_m": 2.0, "cell_m": 0.05})
GRID = geo.SiloGrid.from_config(CFG.silo)


def _pose(t_ns, u, v=0.0, z=0.5, roll=0.0, pitch=0.0, speed=1.0) -> Pose:
    en = GRID.silo_to_site(np.array([u, v]))
    q = geo.euler_to_quat(roll, pitch, GRID.yaw_rad)
    vel = np.array([*GRID.silo_to_site(np.array([speed, 0.0])), 0.0])
    return Pose(int(t_ns), np.array([en[0], en[1], z]), q, vel, np.full(3, 0.01), np.full(3, 1e-3), FixType.RTK_FIXED)


def _drive(pc: PassCounter, u0: float, u1: float, **kw) -> tuple[list, list, list]:
    cells, z, front = [], [], []
    n = int(round((u1 - u0) / 0.014))
    for k in range(n + 1):
        pc.update(_pose(k * 10_000_000, u0 + (u1 - u0) * k / n, **kw))
        cells.append(pc.last_contact_cells)
        z.append(pc.last_contact_z)
        front.append(pc.last_contact_front)
    return cells, z, front


def test_rear_contact_line_crosses_each_cell_once_and_reads_the_ground_plane():
    pc = PassCounter(GRID, CFG.tractor, contacts=True)
    roll = math.radians(2.0)
    cells, z, front = _drive(pc, 4.0, 9.0, z=0.5, roll=roll)
    c = np.concatenate(cells)
    f = np.concatenate(front)
    zz = np.concatenate(z)
    rear = c[~f]
    u, cnt = np.unique(rear, return_counts=True)
    assert u.size > 1000
    # a cell is crossed once
    assert np.all(cnt == 1)
    # the rear tyres' band: |v| within the track +- half the tyre width
    iu, iv = np.divmod(u, GRID.nv)
    v = GRID.v0_m + (iv + 0.5) * GRID.cell_m
    tc = CFG.tractor
    assert np.all(np.abs(np.abs(v) - tc.rear_track_m / 2) <= tc.rear_tyre_width_m / 2 + 1e-9)
    # heights on the plane through the origin (z = 0.5) rolled by 2 deg: left side up
    iu_all, iv_all = np.divmod(rear, GRID.nv)
    v_all = GRID.v0_m + (iv_all + 0.5) * GRID.cell_m
    np.testing.assert_allclose(zz[~f], 0.5 + v_all * math.tan(roll), atol=1e-9)
    # the front tyres' cells are marked as such
    assert f.any()


def test_standing_tractor_reports_no_contacts():
    pc = PassCounter(GRID, CFG.tractor, contacts=True)
    for k in range(50):
        pc.update(_pose(k * 10_000_000, 5.0, speed=0.0))
        assert pc.last_contact_cells.size == 0


def _grid():
    return ElevationGrid(GRID, k_sigma=3.0)


def test_contacts_fill_unseen_cells_fuse_consistent_ones_and_take_a_step():
    g = _grid()
    nv = GRID.nv
    c = np.array([10 * nv + 20, 10 * nv + 21, 11 * nv + 20])
    g._h[c[1:]] = 1.0
    g._var[c[1:]] = [1e-4, 1e-4]
    g._p_n[c[2]] = 1  # a pending change: the tyre's word replaces it
    g.dirty_tiles[:] = False
    n = g.observe_contacts(c, np.array([0.7, 1.005, 0.8]), 1e-4, 123)
    assert n == 3
    snap = g.snapshot_arrays()
    h, P = snap["height_m"].reshape(-1), snap["variance_m2"].reshape(-1)
    assert h[c[0]] == pytest.approx(0.7) and P[c[0]] == pytest.approx(1e-4)  # never seen: taken
    assert h[c[1]] == pytest.approx(1.0025, abs=1e-6) and P[c[1]] == pytest.approx(5e-5)  # fused
    assert h[c[2]] == pytest.approx(0.8) and P[c[2]] == pytest.approx(1e-4)  # 20 cm off: a step
    assert not snap["pending"].reshape(-1)[c].any()
    assert np.all(snap["last_seen_ns"].reshape(-1)[c] == 123)
    assert g.dirty_tiles[10 // TILE_CELLS, 20 // TILE_CELLS] and g.dirty_tiles.sum() == 1
    assert g.contact_cells == 3 and g.contact_steps == 1
    # NaN heights and non-positive variances are not used
    assert g.observe_contacts(c, np.array([np.nan, 1.0, 1.0]), np.array([1e-4, 0.0, np.inf]), 124) == 0


def test_mapper_takes_the_sinking_under_the_tyres_from_the_pose():
    """A loose surface 5 cm above the ground the tractor drives on: the cells its tyres crossed
    read the ground (rear tyres: their variance; front tyres: a larger one), the others keep
    their height, and the area packed since seen is only where no tyre measured it."""
    from tests.unit.test_pipeline_mapper import CFG as MCFG, pose

    from symeterd.pipeline.mapper import Mapper

    from dataclasses import replace

    m = Mapper(replace(MCFG, mapping=replace(MCFG.mapping, tyre_contact=True)))
    m.elevation._h[:] = 0.05
    m.elevation._var[:] = 1e-5
    m.elevation._last[:] = 1
    for k in range(300):
        m.update(pose(k * 10_000_000, u=1.0 + 0.014 * k, speed=1.4))
    snap = m.snapshot()
    h = snap.height_m
    passed = snap.passes > 0
    assert m.counters["contact_cells"] > 100
    up, mc = 0.01, MCFG.mapping
    P = 1e-5 + mc.tyre_pass_var_m2
    R_rear, R_front = up ** 2 + mc.tyre_contact_std_m ** 2, up ** 2 + mc.tyre_contact_front_std_m ** 2
    # one tyre's measurement after the pass's variance: the Kalman gain's share of the old 5 cm;
    # a front, then a rear crossing: less
    touched = snap.last_seen_ns > 1  # crossed by a contact line (the patches reach 0.2 m further)
    assert touched.sum() > 0.8 * passed.sum() and not np.any(touched & ~passed)
    assert np.all(h[touched] <= 0.05 * R_front / (P + R_front) + 1e-6)
    assert np.any(np.isclose(h[touched], 0.05 * R_front / (P + R_front), rtol=1e-3))
    assert np.any(np.isclose(h[touched], 0.05 * R_rear / (P + R_rear), rtol=1e-3))
    np.testing.assert_allclose(h[~passed], 0.05)
    assert snap.compaction["packed_unseen_m2"] < 0.5 * passed.sum() * m.grid.cell_area_m2
