"""Mapper: poses and scans in any order -> grid, passes, volume snapshot, counters."""

from __future__ import annotations

import math

import numpy as np
import pytest

from symeterd import geo
from symeterd.config import Config
from symeterd.messages import FixType, LidarScan, MapSnapshot, Pose
from symeterd.pipeline.mapper import Mapper

MS = 1_000_000
CFG = Config().replace(silo={"length_m": 20.0, "width_m": 8.0, "axis_azimuth_deg": 90.0, "floor_slope_pct": 0.0,
                             "margin_m": 2.0, "cell_m": 0.1})
N = 1081
STEP = math.radians(0.25)
A0 = -math.radians(135.0)
BEAM_DT = 25e6 / 1440
SURFACE_Z = 0.8


def pose(t_ns, u=5.0, v=0.0, fix=FixType.RTK_FIXED, speed=0.0) -> Pose:
    grid = geo.SiloGrid.from_config(CFG.silo)
    en = grid.silo_to_site(np.array([u, v]))
    q = geo.euler_to_quat(0.0, 0.0, grid.yaw_rad)  # heading along u
    vel = np.array([*grid.silo_to_site(np.array([speed, 0.0])), 0.0])
    return Pose(t_ns, np.array([en[0], en[1], 0.0]), q, vel, np.full(3, 0.01), np.full(3, 1e-3), fix)


def scan_of_plane(t_ns, p: Pose, z0=SURFACE_Z, lidar="lidar") -> LidarScan:
    """Closed-form ranges to the horizontal plane z = z0 from a static pose."""
    m = CFG.mounts.lidar
    R = geo.quat_to_matrix(p.quat_wxyz)
    R_VL = geo.quat_to_matrix(geo.mount_quat(m.roll_deg, m.pitch_deg, m.yaw_deg))
    th = A0 + STEP * np.arange(N)
    d = np.stack([np.cos(th), np.sin(th), np.zeros(N)], axis=-1) @ (R @ R_VL).T
    o = p.position_m + R @ np.array([m.x_m, m.y_m, m.z_m])
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.where(d[:, 2] < -1e-3, (z0 - o[2]) / d[:, 2], np.nan)
    r = np.where(r < 30.0, r, np.nan)
    return LidarScan(t_ns, lidar, 0, r.astype(np.float32), A0, STEP, BEAM_DT)


def test_scan_waits_for_poses_then_lands_on_the_surface():
    m = Mapper(CFG)
    m.update(scan_of_plane(10 * MS, pose(0)))
    assert m.counters["scans_fused"] == 0  # no poses yet: buffered
    for k in range(0, 5):
        m.update(pose(k * 10 * MS))
    assert m.counters["scans_fused"] == 0 and m.status()["ready_scans"] == 1  # covered: waits for its batch
    assert m.flush() == []
    assert m.counters["scans_fused"] == 1
    snap = m.snapshot()
    assert isinstance(snap, MapSnapshot)
    seen = np.isfinite(snap.height_m)
    assert seen.sum() > 50
    np.testing.assert_allclose(snap.height_m[seen], SURFACE_Z, atol=1e-4)
    assert snap.height_m.dtype == np.float32 and snap.passes.dtype == np.int16 and snap.count.dtype == np.int32
    assert not snap.height_m.flags.writeable
    assert snap.scans == 1 and snap.points == int(snap.count.sum())
    assert snap.pose is not None and snap.pose.t_ns == 40 * MS
    assert snap.volume.observed_area_m2 > 0 and snap.volume.volume_m3 > 0
    # the snapshot is a copy: more data does not change it
    h0 = snap.height_m.copy()
    m.update(scan_of_plane(41 * MS, pose(0), z0=1.5))
    for k in range(5, 12):
        m.update(pose(k * 10 * MS))
    np.testing.assert_array_equal(snap.height_m, h0)
    assert m.snapshot().seq == snap.seq + 1


def test_scans_without_poses_time_out_and_are_counted():
    m = Mapper(CFG, scan_timeout_s=0.5)
    out = m.update(scan_of_plane(0, pose(0)))
    assert out == []
    out = m.update(scan_of_plane(800 * MS, pose(0)))  # the first one is now 0.8 s old
    assert m.counters["scans_dropped_no_pose"] == 1
    assert [e.kind for e in out] == ["scan_dropped"]
    # poses that start after a buffered scan cannot cover it: dropped, not extrapolated
    for k in range(81, 90):
        m.update(pose(k * 10 * MS))
    assert m.counters["scans_dropped_no_pose"] == 2 and m.counters["scans_fused"] == 0


def test_low_fix_poses_are_not_used():
    m = Mapper(CFG)
    for k in range(5):
        m.update(pose(k * 10 * MS, fix=FixType.SINGLE))
    assert m.counters["poses_low_fix"] == 5 and m.counters["poses"] == 0
    assert m.snapshot().pose is None


def test_passes_from_poses_and_reset():
    m = Mapper(CFG)
    for k in range(600):  # 6 s at 1.4 m/s along u from u = 1
        m.update(pose(k * 10 * MS, u=1.0 + 0.014 * k, speed=1.4))
    snap = m.snapshot()
    assert snap.passes.max() == 1
    assert np.count_nonzero(snap.passes) > 500
    m.reset_passes()
    assert m.snapshot().passes.max() == 0


def test_unknown_lidar_counted():
    m = Mapper(CFG)
    for k in range(5):
        m.update(pose(k * 10 * MS))
    out = m.update(scan_of_plane(5 * MS, pose(0), lidar="rear_lidar"))
    assert m.counters["scans_unknown_lidar"] == 1 and out[0].kind == "unknown_lidar"


def test_out_of_order_pose_counted():
    m = Mapper(CFG)
    m.update(pose(20 * MS))
    m.update(pose(10 * MS))
    assert m.counters["poses_out_of_order"] == 1


def test_scans_with_a_poor_pose_are_refused_and_reported():
    m = Mapper(CFG)
    grid = geo.SiloGrid.from_config(CFG.silo)
    for k in range(5):
        p = pose(k * 10 * MS)
        m.update(Pose(p.t_ns, p.position_m, p.quat_wxyz, p.velocity_mps, np.array([0.02, 0.02, 0.5]), p.att_std_rad, p.fix))
    out = m.update(scan_of_plane(5 * MS, pose(0))) + m.flush()
    assert m.counters["scans_refused_pose"] == 1 and m.counters["scans_fused"] == 0
    assert [e.kind for e in out] == ["scan_refused_pose"]
    snap = m.snapshot()
    assert snap.scans_refused == 1 and np.all(np.isnan(snap.height_m)) and grid.nu == snap.height_m.shape[0]


def test_snapshot_carries_floor_session_volume_and_common_std():
    m = Mapper(CFG)
    for k in range(5):
        m.update(pose(k * 10 * MS))
    m.update(scan_of_plane(5 * MS, pose(0)))
    m.reset_passes()  # a session starts: the surface now is its base
    base = m.snapshot().height_m.copy()
    for k in range(5, 10):
        m.update(pose(k * 10 * MS))
    m.update(scan_of_plane(55 * MS, pose(0), z0=SURFACE_Z + 0.2))
    m.update(scan_of_plane(80 * MS, pose(0), z0=SURFACE_Z + 0.2))
    for k in range(10, 14):
        m.update(pose(k * 10 * MS))
    snap = m.snapshot()
    assert snap.floor_source == "plane" and snap.floor_m.shape == snap.height_m.shape
    assert snap.min_m is not None and snap.max_m is not None
    assert snap.volume_session is not None and snap.volume_session.volume_m3 > 0
    from symeterd.pipeline.volume import volume_between

    want = volume_between(snap.height_m, snap.variance_m2, base, m.grid, floor=m.floor)  # per tile = whole grid
    assert snap.volume_session.volume_m3 == pytest.approx(want.volume_m3, rel=1e-6)
    assert snap.volume_session.std_m3 == pytest.approx(want.std_m3, rel=1e-6)
    assert snap.volume.std_common_m3 > snap.volume.std_independent_m3 > 0


def test_rtk_float_scans_within_the_thresholds_are_fused_down_weighted():
    var = {}
    for fix in (FixType.RTK_FIXED, FixType.RTK_FLOAT):
        m = Mapper(CFG)
        for k in range(5):
            m.update(pose(k * 10 * MS, fix=fix))
        out = m.update(scan_of_plane(5 * MS, pose(0))) + m.flush()
        assert out == [] and m.counters["scans_fused"] == 1 and m.counters["scans_refused_pose"] == 0
        assert m.counters["scans_fused_float"] == (1 if fix == FixType.RTK_FLOAT else 0)
        snap = m.snapshot()
        seen = np.isfinite(snap.height_m)
        np.testing.assert_allclose(snap.height_m[seen], SURFACE_Z, atol=1e-4)
        var[fix] = float(np.median(snap.variance_m2[seen]))
    assert var[FixType.RTK_FLOAT] > 2 * var[FixType.RTK_FIXED]  # down-weighted, not refused
