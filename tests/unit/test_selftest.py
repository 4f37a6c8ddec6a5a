"""Each start-up self-test fails on a deliberately wrong mount, names it, and its fix makes it
pass; closed-form cases (exact IMU readings for a known vehicle motion)."""

from __future__ import annotations

import dataclasses
import math
import re

import numpy as np
import pytest

from symeterd import geo
from symeterd.config import MountConfig
from symeterd.pipeline.eskf import EskfLocalizer, lever_arm_filter
from symeterd.pipeline.selftest import SelfTests, describe_up_axis, level_mount_from_gravity

from tests.unit.test_localization_eskf import G, MS, SITE, fix_at, imu_at, mounts

IMU_AT = {"x_m": 1.0, "z_m": 1.2}


def _gravity_run(true_imu: MountConfig, cfg_imu: MountConfig, R_v=np.eye(3)):
    st = SelfTests(mounts(imu=cfg_imu))
    out: list = []
    for k in range(300):
        st.update(imu_at(k * 10 * MS, R_v, mounts(imu=true_imu)), None, out)
    return st, [e for e in out if e.source == "selftest"]


FIX_RE = re.compile(r"roll_deg = (-?[\d.]+), pitch_deg = (-?[\d.]+), yaw_deg = (-?[\d.]+)")


def fixed_mount(fix: str, base: MountConfig) -> MountConfig:
    """The mount with the printed fix applied (the first candidate it names)."""
    r, p, y = (float(x) for x in FIX_RE.search(fix).groups())
    return dataclasses.replace(base, roll_deg=r, pitch_deg=p, yaw_deg=y)


@pytest.mark.parametrize("roll, pitch, yaw, words, up", [
    (180.0, 0.0, 0.0, "upside down", "-z"),
    (0.0, 180.0, 0.0, "upside down", "-z"),
    (90.0, 0.0, 0.0, "rotated by 90°", "+y"),  # on its side: the sensor's y axis points up
    (-90.0, 0.0, 0.0, "rotated by 90°", "-y"),
    (0.0, -90.0, 0.0, "rotated by 90°", "+x"),  # x axis up (standing on its connector end)
    (0.4, -89.8, 0.3, "rotated by 90°", "+x"),  # x up on a real cab wall: not exactly axis-aligned
    (90.0, 0.0, 180.0, "rotated by 90°", "+y"),  # z sideways, turned round
    (0.0, 40.0, 0.0, "rotated by 40°", "+z"),  # tilted 40°: z still the most upward axis
])
def test_gravity_names_a_wrong_imu_mount_and_its_fix_passes(roll, pitch, yaw, words, up):
    true_imu = MountConfig(**IMU_AT, roll_deg=roll, pitch_deg=pitch, yaw_deg=yaw)
    st, ev = _gravity_run(true_imu, MountConfig(**IMU_AT))
    (e,) = ev
    assert e.kind == "gravity_failed" and words in e.message and e.data["up_axis"] == up
    assert "[mounts.imu]" in e.data["fix"]
    assert {r["name"]: r for r in st.results()}["gravity"]["state"] == "fail"
    # the fix printed is the mount to set: applying it makes the test pass, and it is the true
    # mount but for a turn about the vehicle's up axis (the heading test's business)
    fixed = fixed_mount(e.data["fix"], MountConfig(**IMU_AT))
    _, ev2 = _gravity_run(true_imu, fixed)
    assert [x.kind for x in ev2] == ["gravity_ok"]
    assert ev2[0].data["angle_deg"] < 0.15
    d = fixed.rotation() @ true_imu.rotation().T  # vehicle -> vehicle: must keep z
    assert d[2, 2] == pytest.approx(1.0, abs=1e-5)
    # its Euler angles are not noise: near ±90° pitch the split keeps the configured yaw or
    # puts it all in yaw, never roll 167 / yaw 167
    if abs(pitch) > 80:
        assert abs(fixed.roll_deg) < 1.0 or abs(fixed.yaw_deg) < 1.0, e.data["fix"]


def test_gravity_fix_of_a_flipped_bracket_keeps_its_forward_direction():
    true_imu = MountConfig(**IMU_AT, roll_deg=180.0, yaw_deg=30.0)
    st, (e,) = _gravity_run(true_imu, MountConfig(**IMU_AT, yaw_deg=30.0))
    fixed = fixed_mount(e.data["fix"], MountConfig(**IMU_AT))
    assert geo.rotation_angle_deg(fixed.rotation(), true_imu.rotation()) < 0.1, e.data["fix"]


def test_gravity_accepts_a_tractor_parked_on_a_ramp():
    ramp = geo.quat_to_matrix(geo.euler_to_quat(0.0, math.radians(-14.0), 0.4))  # 1:4 ramp, nose up
    st, ev = _gravity_run(MountConfig(**IMU_AT), MountConfig(**IMU_AT), R_v=ramp)
    assert [e.kind for e in ev] == ["gravity_ok"]


def test_gravity_flags_uncalibrated_output():
    st = SelfTests(mounts())
    out: list = []
    for k in range(300):
        s = imu_at(k * 10 * MS, np.eye(3), mounts())
        st.update(dataclasses.replace(s, acc_mps2=s.acc_mps2 / G), None, out)  # in g, not m/s²
    (e,) = [x for x in out if x.source == "selftest"]
    assert e.kind == "gravity_failed" and "calibrated data" in e.data["fix"]


def test_level_mount_closed_form():
    assert level_mount_from_gravity([0.0, 0.0, G]) == pytest.approx((0.0, 0.0))
    assert level_mount_from_gravity([0.0, G, 0.0]) == pytest.approx((90.0, 0.0))
    assert level_mount_from_gravity([-G, 0.0, 0.0])[1] == pytest.approx(90.0)
    r, p = level_mount_from_gravity([0.0, G * math.sin(math.radians(10)), G * math.cos(math.radians(10))])
    assert r == pytest.approx(10.0) and p == pytest.approx(0.0)
    assert describe_up_axis([0.1, -9.7, 0.3]) == "-y"


def _heading_run(true_yaw_deg: float, cfg_yaw_deg: float, course_offset_deg: float = 0.0):
    true_m = mounts(imu=MountConfig(**IMU_AT, yaw_deg=true_yaw_deg))
    cfg_m = mounts(imu=MountConfig(**IMU_AT, yaw_deg=cfg_yaw_deg))
    st = SelfTests(cfg_m)
    est = EskfLocalizer(cfg_m, SITE)
    yaw = 0.5
    est.update(imu_at(0, geo.quat_to_matrix(geo.euler_to_quat(0.0, 0.0, yaw)), true_m))
    out: list = []
    course = (90.0 - math.degrees(yaw) + course_offset_deg) % 360  # azimuth of the motion
    for k in range(80):
        st.update(fix_at(k * 100 * MS, np.zeros(3), speed=2.0, course=course), est, out)
    return st, [e for e in out if e.source == "selftest" and e.data["test"] == "heading"]


@pytest.mark.parametrize("true_yaw, cfg_yaw", [(90.0, 0.0), (0.0, -25.0), (30.0, 0.0), (-45.0, 0.0)])
def test_heading_names_a_wrong_yaw_mount(true_yaw, cfg_yaw):
    st, ev = _heading_run(true_yaw, cfg_yaw)
    (e,) = ev
    assert e.kind == "heading_failed" and "yaw mount" in e.message
    # reversing is normal driving, so the heading is known modulo 180°: the fix names both
    cands = [float(x) for x in re.findall(r"yaw_deg = (-?[\d.]+)", e.data["fix"])]
    good = [c for c in cands if abs(float(geo.wrap_deg(c - true_yaw))) <= 1.0]
    assert good, e.data["fix"]
    _, ev2 = _heading_run(true_yaw, good[0])  # the fix applied
    assert [x.kind for x in ev2] == ["heading_ok"]


def test_heading_passes_when_reversing_and_within_the_steel_wall_tolerance():
    _, ev = _heading_run(0.0, 0.0, course_offset_deg=180.0)  # reversing: course behind the vehicle
    assert [e.kind for e in ev] == ["heading_ok"]
    _, ev = _heading_run(6.0, 0.0)  # the magnetic heading near a wall face is off by up to ~6°
    assert [e.kind for e in ev] == ["heading_ok"]


@pytest.mark.parametrize("gnss, why", [
    (MountConfig(x_m=1.0, z_m=0.0), "below the cab"),
    (MountConfig(x_m=12.0, z_m=3.0), "far from the rear axle"),
])
def test_lever_arm_config_sanity_names_the_antenna_mount(gnss, why):
    st = SelfTests(mounts(gnss=gnss))
    out: list = []
    st.update(fix_at(0, np.zeros(3)), None, out)
    (e,) = out
    assert e.kind == "lever_arm_failed" and why in e.message and "[mounts.gnss]" in e.data["fix"]


def _s_curve_drive(true_lever, cfg_lever, seconds=32.0, v_max=1.5, yaw_amp_rad=0.8, period_s=8.0):
    """Stand 2 s, speed up over 2 s, then S-curves (heading 0.8·(1 − cos(2πt/8 s)): left and
    right turns between straight stretches): the exact IMU readings of that motion and the
    GNSS fixes of the true antenna; the filter and self-tests are told ``cfg_lever``. (A lever
    arm error is invisible on a steady circle, where it equals a constant body-frame
    acceleration bias; it shows when the turn rate changes.)"""
    true_m = mounts(gnss=MountConfig(x_m=true_lever[0], y_m=true_lever[1], z_m=true_lever[2]))
    cfg_m = mounts(gnss=MountConfig(x_m=cfg_lever[0], y_m=cfg_lever[1], z_m=cfg_lever[2]))
    est = EskfLocalizer(cfg_m, SITE)
    st = SelfTests(cfg_m, lever_arm_filter=lambda: lever_arm_filter(cfg_m, SITE))
    est.selftest = st
    dt = 1e-3
    t = np.arange(0.0, seconds + 0.1, dt)
    speed = v_max * np.clip((t - 2.0) / 2.0, 0.0, 1.0)
    tc = np.clip(t - 4.0, 0.0, None)
    psi = yaw_amp_rad * (1.0 - np.cos(2 * math.pi * tc / period_s))
    vel = np.column_stack([speed * np.cos(psi), speed * np.sin(psi), np.zeros_like(t)])
    pos = np.vstack([np.zeros(3), np.cumsum(0.5 * (vel[1:] + vel[:-1]) * dt, axis=0)])
    rot = geo.quat_to_matrix(geo.euler_to_quat(np.zeros_like(t), np.zeros_like(t), psi))
    r_imu = np.array([true_m.imu.x_m, true_m.imu.y_m, true_m.imu.z_m])
    p_imu = pos + rot @ r_imu
    p_ant = pos + rot @ np.array(true_lever)
    a_imu = np.gradient(np.gradient(p_imu, dt, axis=0), dt, axis=0)
    v_ant = np.gradient(p_ant, dt, axis=0)
    w_z = np.gradient(psi, dt)
    out = []
    for k in range(int(seconds * 100)):
        i = k * 10
        out += est.update(imu_at(int(round(t[i] * 1e9)), rot[i], true_m, w_v=np.array([0.0, 0.0, w_z[i]]), a_imu=a_imu[i]))
        if k % 10 == 5:
            j = i + 5
            v = v_ant[j]
            out += est.update(fix_at(int(round(t[j] * 1e9)), p_ant[j], float(np.hypot(v[0], v[1])),
                                     math.degrees(math.atan2(v[0], v[1])) % 360))
    return st, [e for e in out if getattr(e, "source", "") == "selftest" and e.data.get("test") == "lever_arm"]


@pytest.mark.parametrize("told", [(1.0, 0.3, 3.2), (1.25, 0.0, 3.2), (0.8, -0.15, 3.2)])
def test_lever_arm_names_a_wrong_antenna_mount_and_its_fix_passes(told):
    true_lever = (1.0, 0.0, 3.2)
    st, ev = _s_curve_drive(true_lever, told)
    (e,) = ev
    assert e.kind == "lever_arm_failed" and "[mounts.gnss]" in e.message and "[mounts.gnss]" in e.data["fix"]
    assert e.data["difference_m"] == pytest.approx(math.hypot(told[0] - 1.0, told[1]), abs=0.03)
    m = re.search(r"x_m = (-?[\d.]+), y_m = (-?[\d.]+)", e.data["fix"])
    fixed = (float(m.group(1)), float(m.group(2)), told[2])
    assert math.hypot(fixed[0] - 1.0, fixed[1]) <= 0.03
    _, ok = _s_curve_drive(true_lever, fixed)
    assert [x.kind for x in ok] == ["lever_arm_ok"]
    assert {r["name"]: r["state"] for r in st.results()}["lever_arm"] == "fail"


# ---------------------------------------------------------------------- declination vs yaw mount


def _speed_changes_drive(true_yaw_deg: float, output_error_deg: float, seconds: float = 14.0):
    """Stand 2 s, then a straight lane at 1.6 ± 0.5 m/s (speeding up and braking every 6 s):
    exact IMU readings, the IMU's orientation output turned by ``output_error_deg`` about the
    vertical (a wrong declination), the yaw mount ``true_yaw_deg`` where the config says 0."""
    true_m = mounts(imu=MountConfig(**IMU_AT, yaw_deg=true_yaw_deg))
    cfg_m = mounts(imu=MountConfig(**IMU_AT))
    est = EskfLocalizer(cfg_m, SITE)
    st = SelfTests(cfg_m, declination_deg=2.0)
    est.selftest = st
    yaw = 0.3
    R = geo.quat_to_matrix(geo.euler_to_quat(0.0, 0.0, yaw))
    u = R[:, 0]
    w = 2 * math.pi / 6.0

    def s_of_t(t):  # distance along the lane: speeds up over 2 s, then the speed swings
        tt = max(0.0, t - 2.0)
        return 0.4 * tt ** 2 if tt < 2.0 else 1.6 + 1.6 * (tt - 2.0) - 0.5 / w * (math.cos(w * (tt - 2.0)) - 1.0)

    lev = np.array([cfg_m.gnss.x_m, cfg_m.gnss.y_m, cfg_m.gnss.z_m])
    turn = geo.quat_to_matrix(geo.euler_to_quat(0.0, 0.0, math.radians(output_error_deg)))
    out = []
    for k in range(int(seconds * 100)):
        t = k * 10 * MS
        ts = t * 1e-9
        a = (s_of_t(ts + 1e-3) - 2 * s_of_t(ts) + s_of_t(ts - 1e-3)) / 1e-6 * u
        s = imu_at(t, R, true_m, a_imu=a)
        q = geo.matrix_to_quat(turn @ geo.quat_to_matrix(s.quat_enu_wxyz))
        out += est.update(dataclasses.replace(s, quat_enu_wxyz=q))
        if k % 10 == 5:
            tf = (t + 5 * MS) * 1e-9
            v = (s_of_t(tf + 1e-3) - s_of_t(tf - 1e-3)) / 2e-3
            out += est.update(fix_at(int(tf * 1e9), s_of_t(tf) * u + R @ lev, v, (90.0 - math.degrees(yaw)) % 360))
    return {r["name"]: r for r in st.results()}


def test_a_wrong_declination_is_named_as_such_and_does_not_pause():
    h = _speed_changes_drive(0.0, -9.0)["heading"]
    # the offset is the heading test's 10° tolerance less a wall's: it is the declination, not the mount
    assert h["state"] == "pass" and "declination" in h["message"], h
    m = re.search(r"magnetic_declination_deg = (-?[\d.]+)", h["fix"])
    assert m and abs(float(m.group(1)) - (2.0 - 9.0)) < 0.5, h["fix"]
    assert h["discard_held"]  # the held scans were placed with the wrong first heading


def test_a_yaw_mount_error_is_not_taken_for_a_declination():
    h = _speed_changes_drive(-12.0, 0.0)["heading"]
    assert h["state"] == "fail" and "yaw mount" in h["message"] and "yaw_deg = -12" in h["fix"], h


def test_a_tilt_the_lever_arm_filter_does_not_share_is_the_lever_arm():
    from symeterd.pipeline.selftest import tilt_is_lever_arm

    # the filling day's measurements (docs/localization.md, "Self-tests"): lever arm 1 m wrong
    assert tilt_is_lever_arm(-1.67, 0.20, 0.06, 0.07)
    assert tilt_is_lever_arm(1.21, 0.10, -0.02, 0.07)
    # a bracket tilt tilts both filters
    assert not tilt_is_lever_arm(0.97, 0.12, 0.97, 0.07)
    assert not tilt_is_lever_arm(3.10, 0.12, 3.41, 0.11)
    assert not tilt_is_lever_arm(-2.00, 0.04, -2.09, 0.04, roll_deg=2.96, shadow_roll_deg=2.99)
    # a roll the shadow does not share, its pitch fine
    assert tilt_is_lever_arm(0.1, 0.05, 0.05, 0.05, roll_deg=1.5, shadow_roll_deg=0.1)
    # too uncertain to tell: the bracket (the fix is then checked by the next drive)
    assert not tilt_is_lever_arm(1.2, 0.5, 0.3, 0.5)


def test_heading_offsets_near_90_degrees_do_not_average_to_zero():
    from symeterd.pipeline.selftest import median_mod_180_deg

    turned = [-85.0, -88.0, 85.0, 87.0, -80.0, 89.0, -86.0, 84.0]  # an IMU turned 90°, wrapping at ±90°
    m = median_mod_180_deg(turned)
    assert abs(abs(m) - 90.0) < 6.0, m
    assert median_mod_180_deg([1.0, 2.0, -3.0, 2.5]) == pytest.approx(1.5, abs=0.01)


def test_the_tilt_is_judged_on_seconds_of_driving_whatever_the_receiver_rate():
    """A 20 Hz receiver's 200 epochs are 10 s of driving, not the 20 s the tilt's median needs
    (counted in fixes, a correct mount failed at +0.7° and paused the map); a 1 Hz receiver's
    20 epochs are 20 s. The σ counts one independent error per 0.1 s."""
    from symeterd.messages import FixType, GnssFix
    from symeterd.pipeline.selftest import TILT_NHC_S, TiltCheck
    from tests.unit.test_bounded_memory import _DrivingFilter

    fix = GnssFix(t_ns=0, utc_ns=0, fix=FixType.RTK_FIXED, lat_deg=0.0, lon_deg=0.0, alt_msl_m=0.0, geoid_sep_m=0.0,
                  speed_mps=2.0)
    for rate_hz in (20.0, 10.0, 1.0):
        tc, est = TiltCheck(), _DrivingFilter()
        n = round(TILT_NHC_S * rate_hz)
        for _ in range(n - 1):
            assert tc.add(fix, est, 1.0 / rate_hz)
        assert tc.pitch_error_deg() is None, rate_hz  # a fix short of 20 s
        tc.add(fix, est, 1.0 / rate_hz)
        pitch, _ = tc.pitch_error_deg()
        assert abs(pitch - 1.0) < 1e-9, rate_hz
