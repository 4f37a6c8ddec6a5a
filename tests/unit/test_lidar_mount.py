"""The lidar mount check (pipeline/lidar_mount.py) on simulated drives: scans simulated with the
true mount, processed with the configured one (the installer's mistake), poses from the
simulator's truth. A wrong pitch, height or roll fails with its fix; the fix, applied, no longer
fails; a correct mount never fails."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from symeterd import geo
from symeterd.config import Config
from symeterd.messages import FixType, LidarScan, Pose
from symeterd.pipeline.mapper import Mapper
from symeterd.pipeline.lidar_mount import LidarMountCheck, estimate_lidar_mount, mount_jacobian
from symeterd.pipeline.lidar_overlap import off_the_walls
from symeterd.sim.measurements import SimLidarScan
from symeterd.sim.scenario import Simulation
from symeterd.sim.sensors import LidarModel

ANGLE0 = -135.0 * math.pi / 180.0
STEP = 2 * math.pi / LidarModel.STEPS_PER_REV
BEAM_DT = LidarModel.SCAN_PERIOD_NS / LidarModel.STEPS_PER_REV


def drive(scenario: str, seconds: float, **true_mount) -> tuple[list, Config]:
    """Poses (100 Hz, the simulator's truth, RTK fixed) and scans of a drive with the lidar
    mounted as ``true_mount`` says (the rest as shipped), in time order."""
    cfg = Config()
    true = dataclasses.replace(cfg.mounts.lidar, **true_mount)
    sim = Simulation(cfg.replace(mounts={"lidar": true}), 1, scenario=scenario)
    msgs: list = []
    t, next_pose = sim.t0_ns, sim.t0_ns
    while t < sim.t0_ns + seconds * 1e9:
        t += 50_000_000
        ms = sim.step_until(t)
        ts = np.arange(next_pose, t + 1, 10_000_000)
        next_pose = int(ts[-1]) + 10_000_000
        k = sim.tractor.kinematics(sim.sim_s(ts))
        for i, tp in enumerate(ts):
            msgs.append(Pose(int(tp), k["pos_enu"][i].copy(), geo.matrix_to_quat(k["rot"][i]), k["vel_enu"][i].copy(),
                             np.array((0.005, 0.005, 0.005)), np.full(3, 1e-3), FixType.RTK_FIXED))  # exact: the truth
        for m in ms:
            if isinstance(m, SimLidarScan):
                r = m.range_mm.astype(np.float32) * np.float32(1e-3)
                r[(m.range_mm < LidarModel.DMIN_MM) | (m.range_mm > 30000)] = np.nan
                msgs.append(LidarScan(int(m.t_ns), "lidar", 0, r, ANGLE0, STEP, BEAM_DT))
    msgs.sort(key=lambda m: m.t_ns)
    return msgs, sim.cfg


def check(msgs, cfg: Config, events=None, **configured) -> dict:
    g = geo.SiloGrid.from_config(cfg.silo)
    mount = dataclasses.replace(Config().mounts.lidar, **configured)
    return estimate_lidar_mount(msgs, mount, cfg.tractor, floor_z=lambda en: g.floor_z(g.site_to_silo(en)[..., 0]),
                                events=events, inner=off_the_walls(g))  # as the mapper


@pytest.fixture(scope="module")
def pitched_27():
    return drive("filling-day", 75.0, pitch_deg=27.0)


def test_pitch_27_where_the_config_says_30_fails_with_its_fix_and_the_fix_applied_does_not(pitched_27):
    msgs, cfg = pitched_27
    events: list = []
    est = check(msgs, cfg, events)
    assert est["state"] == "fail"
    assert [e.kind for e in events] == ["lidar_mount_failed"] and events[0].source == "selftest"
    assert est["pitch_deg"] == pytest.approx(27.0, abs=0.3)
    # the printed fix (on forage the overlap of passes' pitch: no rut offset)
    fixed = dict(kv.split(" = ") for kv in est["fix"].split("] ", 1)[1].split(" (")[0].split(", "))
    assert float(fixed["pitch_deg"]) == pytest.approx(27.0, abs=0.3)
    again = check(msgs, cfg, **{k: float(v) for k, v in fixed.items()})
    assert again["state"] != "fail", again["message"]
    # the tyre reference reads within its forage bias (the ruts) of the applied fix
    assert again["pitch_deg"] == pytest.approx(float(fixed["pitch_deg"]), abs=0.5)
    assert abs(again["level_error_m"]) < abs(est["level_error_m"]) / 5


def test_the_same_mount_as_the_simulators_does_not_fail(pitched_27):
    msgs, cfg = pitched_27
    est = check(msgs, cfg, pitch_deg=27.0)
    assert est["state"] != "fail", est["message"]
    assert est["pitch_deg"] == pytest.approx(27.0, abs=0.3)


def test_the_mapper_runs_the_check_and_lists_it_beside_the_imu_tests(pitched_27):
    msgs, _ = pitched_27
    mapper = Mapper(Config())
    t_end = msgs[0].t_ns + 50_000_000_000  # the check fails about 40 s into the drive
    kinds = [e.kind for m in msgs if m.t_ns < t_end for e in mapper.update(m)]
    assert "lidar_mount_failed" in kinds
    (r,) = mapper.selftests()
    assert r["name"] == "lidar_mount" and r["state"] == "fail" and "[mounts.lidar] pitch_deg = " in r["fix"]
    assert r["estimate"]["pitch_deg"] < 29.0


@pytest.fixture(scope="module")
def empty_floor():
    return drive("empty-silo-survey", 55.0)


def test_a_height_20_cm_off_is_detected(pitched_27, empty_floor):
    for (msgs, cfg), pitch in ((pitched_27, 27.0), (empty_floor, 30.0)):
        est = check(msgs, cfg, z_m=2.9, pitch_deg=pitch)  # the lidar is 0.2 m higher than configured
        assert est["state"] == "fail", est["message"]


def test_one_degree_of_pitch_is_detected_on_the_floor(empty_floor):
    """On hard ground 1° reads 9 cm at the track 5.4 m ahead (on forage the floor is about 1.2°:
    the tracks' bridging biases the pitch by up to 0.7°, docs/mapping.md)."""
    msgs, cfg = empty_floor
    for pitch in (29.0, 31.0):
        est = check(msgs, cfg, pitch_deg=pitch)
        assert est["state"] == "fail", (pitch, est["message"])
        assert "[mounts.lidar] pitch_deg = " in est["fix"]


def test_a_correct_mount_passes_on_the_empty_floor(empty_floor):
    est = check(*empty_floor)
    assert est["state"] == "pass", est["message"]


def test_two_degrees_of_roll_are_detected_and_named(empty_floor):
    """On hard ground (the tracks on forage sink unequally: the roll is judged on hard ground)."""
    msgs, cfg = empty_floor
    est = check(msgs, cfg, roll_deg=2.0)
    assert est["state"] == "fail" and "roll" in est["message"].split("(")[1]
    assert est["roll_deg"] == pytest.approx(0.0, abs=1.0)


def test_mount_jacobian_matches_finite_differences():
    m = Config().mounts.lidar
    pL = np.array([[6.0, 0.9, 0.0], [5.0, -1.0, 0.0]])
    pV = lambda mm: mm.position_m() + pL @ mm.rotation().T
    J = mount_jacobian(m, pV(m))
    h = 1e-4
    for k, field in enumerate(("pitch_deg", "roll_deg")):
        d = (pV(dataclasses.replace(m, **{field: getattr(m, field) + math.degrees(h)})) - pV(m)) / h
        assert np.allclose(J[:, :, k], d, atol=1e-3)


def test_no_tracks_no_verdict():
    """Scans of ground the tyres never stood on give no sample: pending, saying what it waits for."""
    c = LidarMountCheck(Config().mounts.lidar)
    assert c.results()[0]["state"] == "pending" and "Waiting" in c.results()[0]["message"]
    assert c.estimate() is None


def test_sampling_every_4th_scan_fails_27_degrees_as_soon_and_as_sure_as_every_scan(pitched_27):
    """The live check samples every SCAN_EVERY-th scan (neighbouring scans see the same ground):
    the same verdict, fix and σ, at about the same moment of the drive."""
    from symeterd.pipeline.lidar_mount import SCAN_EVERY

    msgs, cfg = pitched_27
    got = {}
    for every in (1, SCAN_EVERY):
        events: list = []
        g = geo.SiloGrid.from_config(cfg.silo)
        est = estimate_lidar_mount(msgs, Config().mounts.lidar, cfg.tractor, events=events, scan_every=every,
                                   floor_z=lambda en: g.floor_z(g.site_to_silo(en)[..., 0]))
        (ev,) = [e for e in events if e.kind == "lidar_mount_failed"]
        got[every] = (est, ev.t_ns)
    (all_est, all_t), (sub_est, sub_t) = got[1], got[SCAN_EVERY]
    assert SCAN_EVERY > 1 and sub_est["state"] == "fail" and "[mounts.lidar] pitch_deg = 2" in sub_est["fix"]
    assert sub_est["pitch_deg"] == pytest.approx(all_est["pitch_deg"], abs=0.2)
    assert sub_est["pitch_std_deg"] == pytest.approx(all_est["pitch_std_deg"], rel=0.5)
    assert abs(sub_t - all_t) <= 3e9  # the verdict within 3 s of the one on every scan


def test_calibrate_prints_the_lidar_parameters_the_drive_determined_and_says_what_it_left():
    import tomllib

    from symeterd.pipeline.calibrate import lidar_lines
    from symeterd.pipeline.lidar_mount import calibrate_lines

    mount = Config().mounts.lidar
    est = {"pitch_deg": 28.04, "pitch_std_deg": 0.05, "roll_deg": 0.3, "roll_std_deg": 0.4, "z_m": 3.1, "z_std_m": 0.02,
           "level_error_m": -0.18, "level_error_std_m": 0.002, "level_dz_dpitch_m": -5.4,
           "determined": {"pitch": True, "roll": False, "height": True, "level": True}}
    lines = calibrate_lines(est, mount)
    out = tomllib.loads("\n".join(lidar_lines({"lines": lines})))["mounts"]["lidar"]
    assert out == {"pitch_deg": 28.04}  # roll too uncertain, the height not to 1 cm: left as configured, said so
    assert any("roll_deg, z_m: not determined" in x for x in lines)
    # level ground: pitch and height not told apart; the pitch that cancels the level error, said so
    est["determined"] = {"pitch": False, "roll": True, "height": False, "level": True}
    est["roll_std_deg"] = 0.05
    lines = calibrate_lines(est, mount)
    out = tomllib.loads("\n".join(lidar_lines({"lines": lines})))["mounts"]["lidar"]
    assert out["pitch_deg"] == pytest.approx(mount.pitch_deg - math.degrees(0.18 / 5.4), abs=0.005)
    assert out["roll_deg"] == 0.3 and "z_m" not in out and any("not told apart" in x for x in lines)
    # nothing determined: no value, only the comment
    est["determined"] = {"pitch": False, "roll": False, "height": False, "level": False}
    assert tomllib.loads("\n".join(lidar_lines({"lines": calibrate_lines(est, mount)}))).get("mounts") is None


def _fix_of(est: dict) -> dict:
    return {k: float(v) for k, v in (kv.split(" = ") for kv in est["fix"].split("] ", 1)[1].split(" (")[0].split(", "))}


def test_one_degree_of_pitch_on_forage_is_found_by_the_overlap_of_passes(pitched_27, configured=28.0):
    """On forage the tyre reference tolerates 1.6° (the ruts); the lidar's own readings of the
    same cells from two lanes and from the ramp do not carry the ruts' offset (lidar_overlap.py)."""
    msgs, cfg = pitched_27
    est = check(msgs, cfg, pitch_deg=configured)
    assert est["samples_hard"] < 0.8 * est["samples"]  # forage: the tyre check's wide tolerances
    assert est["state"] == "fail", est["message"]
    assert est["overlap"]["pitch_deg"] == pytest.approx(27.0, abs=0.3)
    fixed = _fix_of(est)
    assert fixed["pitch_deg"] == pytest.approx(27.0, abs=0.3)
    assert check(msgs, cfg, **fixed)["state"] != "fail"  # the printed fix, applied


def test_a_roll_on_forage_is_found_by_the_overlap_of_passes(pitched_27, roll=-1.5):
    """A roll error ε reads ε·y across the tractor: a cell seen from two lanes d apart differs by ε·d.
    This drive makes one lane change (1.4 m): the roll to ±0.26° (the poses' height error between
    the passes does not average down, lidar_overlap.POSE_BLOCK_S), so 1.5° is named, 1° waits for
    the next lane."""
    msgs, cfg = pitched_27
    est = check(msgs, cfg, pitch_deg=27.0, roll_deg=roll)
    assert est["state"] == "fail", est["message"]
    assert "roll" in est["message"].split("(")[1]
    fixed = _fix_of(est)
    assert fixed["roll_deg"] == pytest.approx(0.0, abs=0.3)
    assert est["overlap"]["roll_deg"] == pytest.approx(0.0, abs=0.3)
