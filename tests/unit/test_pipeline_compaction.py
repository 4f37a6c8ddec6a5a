"""PassCounter: one pass per traversal of the tractor; stopping adds nothing."""

from __future__ import annotations

import math

import numpy as np
import pytest

from symeterd import geo
from symeterd.config import SiloConfig, TractorConfig
from symeterd.messages import FixType, Pose
from symeterd.pipeline.compaction import PassCounter

SILO = SiloConfig(length_m=30.0, width_m=10.0, cell_m=0.1, margin_m=3.0, axis_azimuth_deg=90.0)  # u = east
GRID = geo.SiloGrid.from_config(SILO)
TRACTOR = TractorConfig()  # wheelbase 2.9, tracks 1.9, tyres 0.54 / 0.65


DT = 0.01  # poses at 100 Hz


def pose_uv(u, v, heading_u_rad=0.0, vel_uv=(0.0, 0.0)) -> Pose:
    """Pose with the rear-axle centre at silo (u, v), heading measured from the u axis (CCW)."""
    en = GRID.silo_to_site(np.array([u, v]))
    ven = GRID.silo_to_site(np.asarray(vel_uv, dtype=float))
    q = geo.euler_to_quat(0.0, 0.0, GRID.yaw_rad + heading_u_rad)
    return Pose(0, np.array([en[0], en[1], 0.0]), q, np.array([ven[0], ven[1], 0.0]), np.full(3, 0.01),
                np.full(3, 1e-3), FixType.RTK_FIXED)


def drive(pc: PassCounter, us, v=0.0, heading=0.0):
    us = np.asarray(us, dtype=float)
    du = np.gradient(us) if us.size > 1 else np.zeros(1)
    for u, d in zip(us, du):
        pc.update(pose_uv(u, v, heading, (d / DT, 0.0)))


def cell(u, v):
    iu, iv, ok = GRID.cell_of(np.array([u, v]))
    assert ok
    return int(iu), int(iv)


def test_straight_run_counts_one_pass_under_both_tyres_of_a_side():
    pc = PassCounter(GRID, TRACTOR)
    drive(pc, np.arange(2.0, 15.0, 0.014))  # 5 km/h at 100 Hz
    p = pc.passes
    assert p.dtype == np.int16 and p.max() == 1
    # left track (v = +0.95, rear tyre 0.65 wide covers the 0.54 front track) from the start
    # of the front tyre path to the end of the rear tyre path
    for u in (3.05, 6.05, 10.05, 14.85):
        assert p[cell(u, 0.95)] == 1 and p[cell(u, -0.95)] == 1
    assert p[cell(8.05, 0.05)] == 0  # between the tracks
    assert p[cell(8.05, 1.45)] == 0  # outside the tyres
    assert p[cell(1.55, 0.95)] == 0  # behind where the rear tyre started
    # both tracks, 12.9 m + 2.9 m of front-only (+ patch) path: area of the lane
    lane = np.count_nonzero(p[:, GRID.nv // 2:])
    cells_per_m = 1.0 / GRID.cell_m
    assert 0.9 * 7 * cells_per_m * (13 + 2.9) < lane < 1.1 * 7 * cells_per_m * (13 + 2.9)


def test_reversing_back_over_the_lane_is_a_second_pass():
    pc = PassCounter(GRID, TRACTOR)
    drive(pc, np.arange(2.0, 15.0, 0.014))
    drive(pc, np.arange(15.0, 2.0, -0.014))  # reverse, same heading
    p = pc.passes
    assert p.max() == 2
    assert p[cell(8.05, 0.95)] == 2 and p[cell(8.05, -0.95)] == 2
    # forward again, half way: a new traversal from the turnaround on (the cell under the front
    # tyre at the turnaround, u ≈ 4.9, is rolled over again too)
    drive(pc, np.arange(2.0, 9.0, 0.014))
    assert p[cell(4.95, 0.95)] == 3 and p[cell(8.05, 0.95)] == 3 and p[cell(13.05, 0.95)] == 2


def test_stopped_tractor_adds_no_passes_despite_gnss_jitter():
    pc = PassCounter(GRID, TRACTOR)
    drive(pc, np.arange(2.0, 8.0, 0.014))
    before = pc.passes.copy()
    rng = np.random.default_rng(4)
    for _ in range(3000):  # 30 s standing, 1 cm / 0.3° jitter
        pc.update(pose_uv(8.0 + rng.normal(0, 0.01), rng.normal(0, 0.01), rng.normal(0, math.radians(0.3)),
                          rng.normal(0, 0.06, 2)))  # the localizer's smoothed velocity jitters too
    np.testing.assert_array_equal(pc.passes, before)
    drive(pc, np.arange(8.0, 12.0, 0.014))  # drives on: the cells under it are still the same pass
    assert pc.passes.max() == 1


def test_turning_counts_each_cell_once():
    pc = PassCounter(GRID, TRACTOR)
    r = 6.0  # rear-axle centre on a circle of 6 m about (u, v) = (8, 6): 90° left turn
    for a in np.arange(0.0, math.pi / 2, 0.0025):
        u = 8.0 + r * math.sin(a)
        v = 6.0 - r * math.cos(a)
        speed = r * 0.0025 / DT
        pc.update(pose_uv(u, v, a, (speed * math.cos(a), speed * math.sin(a))))
    p = pc.passes
    assert p.max() == 1
    # the outer rear tyre's path (radius 6 + 0.95) crosses u = 8 + 6.95 sin 45°
    a = math.pi / 4
    assert p[cell(8.0 + 6.95 * math.sin(a), 6.0 - 6.95 * math.cos(a))] == 1
    assert p[cell(8.0 + 5.05 * math.sin(a), 6.0 - 5.05 * math.cos(a))] == 1  # inner rear
    # the inner front tyre runs outside the inner rear one (radius hypot(5.05, 2.9) = 5.82 m,
    # ±0.27): between it and the outer rear tyre (6.95 − 0.325 m) nothing rolls
    assert p[cell(8.0 + 5.82 * math.sin(a), 6.0 - 5.82 * math.cos(a))] == 1
    assert p[cell(8.0 + 6.35 * math.sin(a), 6.0 - 6.35 * math.cos(a))] == 0


def test_full_circle_comes_back_as_a_new_pass():
    pc = PassCounter(GRID, TRACTOR)
    r = 4.0
    for a in np.arange(0.0, 2 * math.pi + 0.6, 0.004):
        speed = r * 0.004 / DT
        pc.update(pose_uv(12.0 + r * math.sin(a), -r * math.cos(a) + 1.0, a, (speed * math.cos(a), speed * math.sin(a))))
    assert pc.passes.max() == 2  # the start of the circle is driven over again 25 m later


def test_reset_and_big_jump():
    pc = PassCounter(GRID, TRACTOR)
    drive(pc, [2.0, 2.1, 20.0])  # an 18 m jump is not swept
    assert pc.jumps == 1 and pc.passes[cell(10.05, 0.95)] == 0
    pc.reset()
    assert pc.passes.sum() == 0 and pc.odometer_m == 0.0


LEVER = (1.0, 0.0, 3.2)  # GNSS antenna in the vehicle frame (mounts.gnss default)


def biased_pose(u, v, heading, bias, vel_uv) -> Pose:
    """What a localizer with an IMU heading off by ``bias`` reports: the heading + bias and
    the rear axle at antenna - R(heading + bias)·l (the antenna itself is measured right)."""
    true = pose_uv(u, v, heading, vel_uv)
    ant = true.position_m + geo.quat_to_matrix(true.quat_wxyz) @ np.array(LEVER)
    q = geo.euler_to_quat(0.0, 0.0, GRID.yaw_rad + heading + bias)
    return Pose(0, ant - geo.quat_to_matrix(q) @ np.array(LEVER), q, true.velocity_mps, true.pos_std_m,
                true.att_std_rad, FixType.RTK_FIXED)


def test_heading_bias_is_rebased_on_the_course_so_the_tracks_land_right():
    bias = math.radians(3.0)  # magnetic heading turned by a steel wall
    us = np.arange(2.0, 25.0, 0.014)
    ref = PassCounter(GRID, TRACTOR)
    drive(ref, us, v=-1.0)
    raw = PassCounter(GRID, TRACTOR)
    fixed = PassCounter(GRID, TRACTOR, gnss_lever_m=LEVER)
    for pc in (raw, fixed):
        for u in us:
            pc.update(biased_pose(u, -1.0, 0.0, bias, (1.4, 0.0)))
    assert math.degrees(fixed.heading_bias_rad) == pytest.approx(-3.0, abs=0.1)
    U, _ = GRID.cell_centres()
    past = U > 8.0  # after the first chords
    wrong_raw = np.count_nonzero((raw.passes != ref.passes) & past)
    wrong_fixed = np.count_nonzero((fixed.passes != ref.passes) & past)
    assert wrong_raw > 100 and wrong_fixed <= 0.1 * wrong_raw


def test_a_reversal_needs_the_signed_speed_to_change_sign():
    pc = PassCounter(GRID, TRACTOR)
    drive(pc, np.arange(2.0, 10.0, 0.014))
    t0 = pc.traversal
    # standing at 10 m: position noise of 2 cm with a speed reading near zero is not a reversal
    rng = np.random.default_rng(1)
    for _ in range(300):
        pc.update(pose_uv(10.0 + rng.normal(0, 0.02), rng.normal(0, 0.02), 0.0, (rng.normal(0, 0.05), 0.0)))
    assert pc.traversal == t0
    drive(pc, np.arange(10.0, 5.0, -0.014))  # really reversing
    assert pc.traversal == t0 + 1
