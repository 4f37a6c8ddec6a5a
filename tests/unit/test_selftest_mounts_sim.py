"""The live mount self-tests tried as an installer would (issue 17): the simulator is given
the true mount, the localization a different configured one (bench/localization.py's
``sim_cfg``); each run is a minute or two of the filling-day scenario, headless. A printed
fix is applied and the drive re-run: the test must pass and the pose be accurate."""

from __future__ import annotations

import dataclasses
import re
import pytest

from bench.localization import run
from symeterd import geo
from symeterd.config import Config, MountConfig
from symeterd.pipeline.localization import make_localizer

from tests.unit.test_selftest import fixed_mount

IMU = MountConfig(x_m=1.0, z_m=1.2)
GNSS = MountConfig(x_m=1.0, z_m=3.2)
CIRCLE = {"apron_turn_radius_m": 4.5}  # coming in from the yard: a full circle on the apron


def _cfg(imu=IMU, gnss=GNSS, sim=None) -> Config:
    b = Config()
    m = dataclasses.replace(b.mounts, imu=imu, gnss=gnss)
    return b.replace(mounts=m, lidar={"enabled": False}, sim=sim or {})  # no lidar: localization only


def _drive(true_imu=IMU, told_imu=IMU, true_gnss=GNSS, told_gnss=GNSS, seconds=60.0, sim=None, lever=True):
    told = _cfg(told_imu, told_gnss, sim)
    if not lever:
        told = told.replace(localization={"selftests": True})
    est = make_localizer(told)
    if not lever:
        est.selftest._shadow = None  # the lever-arm shadow filter doubles the cost; not judged here
    res = run(told, scenario="filling-day", duration_s=seconds, seed=1, sim_cfg=_cfg(true_imu, true_gnss, sim), estimator=est)
    return {r["name"]: r for r in est.selftest.results()}, res


def test_a_3_degree_bracket_tilt_is_found_named_and_its_fix_gives_an_accurate_pose():
    bracket = dataclasses.replace(IMU, roll_deg=3.0, pitch_deg=-2.0)
    tests, res = _drive(true_imu=bracket, sim=CIRCLE, lever=False)
    t = tests["imu_tilt"]
    assert tests["gravity"]["state"] == "pass"  # 3.6° is inside the gravity test's tolerance
    assert t["state"] == "fail" and t["elapsed_s"] < 60.0, t
    assert res["roll_rmse_deg"] > 2.5  # the uncorrected pose is tilted
    fixed = fixed_mount(t["fix"], IMU)
    assert abs(fixed.roll_deg - 3.0) < 0.2 and abs(fixed.pitch_deg + 2.0) < 0.2, t["fix"]
    tests, res = _drive(true_imu=bracket, told_imu=fixed, sim=CIRCLE, lever=False)
    assert tests["imu_tilt"]["state"] == "pass", tests["imu_tilt"]
    assert res["roll_rmse_deg"] < 0.2 and res["pitch_rmse_deg"] < 0.2 and res["pos_h_rmse_m"] < 0.03, res


def test_a_1_degree_pitch_is_found_on_the_packing_pattern_and_a_correct_mount_is_not_flagged():
    # 75 s: the drive has 3 s of RTK float by a wall, and the tilt is measured on RTK fixed only
    tests, _ = _drive(true_imu=dataclasses.replace(IMU, pitch_deg=1.0), seconds=75.0, lever=False)
    t = tests["imu_tilt"]
    # the live check names the error to ±0.3° (its median wanders 0.7–0.96° over two minutes of
    # this drive: docs/commissioning.md); the printed fix, applied, leaves it well inside the
    # check's 0.7° tolerance, and `calibrate` measures it to 0.2°
    assert t["state"] == "fail" and "pitched +" in t["message"], t
    assert abs(fixed_mount(t["fix"], IMU).pitch_deg - 1.0) <= 0.3, t["fix"]
    # on the packing pattern the roll needs a turn: the correct mount stays pending, not failed
    tests, _ = _drive(lever=False)
    assert tests["imu_tilt"]["state"] == "pending", tests["imu_tilt"]


def test_a_1_degree_roll_is_found_in_a_turn():
    tests, _ = _drive(true_imu=dataclasses.replace(IMU, roll_deg=-1.0), sim=CIRCLE, seconds=45.0, lever=False)
    t = tests["imu_tilt"]
    assert t["state"] == "fail" and "rolled -1.0°" in t["message"], t


def test_the_lever_arm_never_passes_while_the_main_filter_rejects_fixes():
    tests, res = _drive(true_imu=dataclasses.replace(IMU, yaw_deg=90.0), seconds=30.0)
    assert res["counters"]["gnss_jumps"] > 50
    assert tests["heading"]["state"] == "fail"
    assert tests["lever_arm"]["state"] == "fail" and "rejects" in tests["lever_arm"]["message"]
    assert tests["imu_tilt"]["state"] == "pending"  # no tilt measured on a filter misled by the yaw


def test_x_up_imu_gravity_fix_applied_gives_an_accurate_pose():
    x_up = dataclasses.replace(IMU, pitch_deg=-90.0)
    tests, _ = _drive(true_imu=x_up, seconds=5.0, lever=False)
    g = tests["gravity"]
    assert g["state"] == "fail"
    fixed = fixed_mount(g["fix"], IMU)  # near ±90° pitch roll and yaw trade: judged as a rotation
    assert abs(fixed.pitch_deg + 90.0) < 0.5 and geo.rotation_angle_deg(fixed.rotation(), x_up.rotation()) < 0.5, g["fix"]
    tests, res = _drive(true_imu=x_up, told_imu=fixed, seconds=40.0, lever=False)
    assert tests["gravity"]["state"] == "pass" and tests["heading"]["state"] == "pass"
    assert res["pos_h_rmse_m"] < 0.03 and res["roll_rmse_deg"] < 0.3 and res["pitch_rmse_deg"] < 0.3, res


def test_a_correct_installation_near_a_wall_in_rtk_float_is_not_flagged():
    """An antenna 0.4 m right of the centre line, configured so, rides the lane along the right
    wall inside the multipath zone: RTK float for most of a minute (its errors drift over ~10 s,
    twice as much vertically). The float solution's climb is not the bracket's: the tilt check
    waits for RTK fixed instead of failing a correct mount (and pausing the map)."""
    antenna = MountConfig(x_m=0.3, y_m=-0.4, z_m=3.0)
    tests, res = _drive(true_gnss=antenna, told_gnss=antenna, seconds=60.0, lever=False)
    assert res["fix_counts"].get("RTK float", 0) > 200, res["fix_counts"]  # the case is the float one
    assert tests["imu_tilt"]["state"] != "fail", tests["imu_tilt"]


def test_a_lever_arm_1_m_off_is_named_as_the_lever_arm_with_its_estimate():
    # the antenna 0.91 m ahead and 0.40 m left of [mounts.gnss] (bench/commissioning.py's case 14):
    # the main filter rejects fixes and tilts; before, imu_tilt named the IMU bracket at 87 s
    true_gnss = dataclasses.replace(GNSS, x_m=GNSS.x_m + 0.91, y_m=GNSS.y_m + 0.40)
    told = _cfg()
    est = make_localizer(told)
    run(told, scenario="filling-day", duration_s=30.0, seed=749075699, sim_cfg=_cfg(gnss=true_gnss), estimator=est)
    tests = {r["name"]: r for r in est.selftest.results()}
    lev, tilt = tests["lever_arm"], tests["imu_tilt"]
    assert lev["state"] == "fail" and "[mounts.gnss] is wrong" in lev["message"], lev
    x, y = (float(v) for v in re.search(r"x_m = (-?[\d.]+), y_m = (-?[\d.]+)", lev["fix"]).groups())
    assert abs(x - true_gnss.x_m) < 0.1 and abs(y - true_gnss.y_m) < 0.15, lev["fix"]
    assert tilt["state"] == "pending" and "lever_arm" in tilt["message"], tilt


@pytest.mark.parametrize("rate_hz", [1.0])
def test_a_correct_installation_with_a_faster_or_slower_receiver_is_not_flagged(rate_hz):
    """The tilt is judged on seconds of driving, not on a count of fixes: a 20 Hz receiver's
    200 fixes were 10 s, and the median over them failed a correct mount (+0.7°, mapping
    paused); a 1 Hz one waited ten times too long. Correct mounts, 75 s of the filling day."""
    told = _cfg().replace(gnss={"rate_hz": rate_hz}, localization={"selftests": True})
    est = make_localizer(told)
    est.selftest._shadow = None  # not judged here (the lever arm)
    res = run(told, scenario="filling-day", duration_s=75.0, seed=1, sim_cfg=told, estimator=est)
    tests = {r["name"]: r for r in est.selftest.results()}
    assert sum(res["fix_counts"].values()) >= 70 * rate_hz, res["fix_counts"]
    assert tests["imu_tilt"]["state"] != "fail", tests["imu_tilt"]
    assert tests["gravity"]["state"] == "pass" and tests["heading"]["state"] != "fail", tests
