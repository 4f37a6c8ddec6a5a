"""The issue-5 accuracy targets on a 60 s filling-day segment, scored against the simulator's
truth by the benchmark's own harness (bench/localization.py): a regression fails CI.

The segment: standstill and levelling, the ramp and a tipped load's transient, RTK float near
a wall, a 10 s GNSS outage while reversing at 5 km/h (30–40 s), four 1 m single-epoch jumps.
"""

from __future__ import annotations

import pytest

from bench.localization import run
from symeterd.config import Config

TARGETS = {  # issue 5, "Numbers": RTK fixed, filling-day
    "pos_h_rmse_m": 0.02,
    "pos_v_rmse_m": 0.03,
    "roll_rmse_deg": 0.15,
    "pitch_rmse_deg": 0.15,
    "yaw_rmse_deg": 0.5,
    "outage_10s_end_error_m": 0.5,
    "reconverge_s": 3.0,
}
JUMPS_AT_S = (22.0, 26.0, 50.0, 55.0)


@pytest.fixture(scope="module")
def scores():
    cfg = Config().replace(lidar={"enabled": False})  # the filter reads IMU and GNSS only (see below)
    assert cfg.localization.estimator == "eskf"  # the default is what is scored
    return run(cfg, scenario="filling-day", duration_s=60.0, seed=1, outage_at_s=30.0, outage_s=10.0,
               jumps_at_s=JUMPS_AT_S)


@pytest.mark.parametrize("key", list(TARGETS))
def test_accuracy_target(scores, key):
    assert scores[key] is not None, f"{key} not measured"
    assert scores[key] <= TARGETS[key], f"{key} = {scores[key]} > {TARGETS[key]}"


def test_enough_driving_was_scored_and_nothing_diverged(scores):
    assert scores["scored_samples"] >= 1500  # 100 Hz truth while driving, outside the outage window
    c = scores["counters"]
    assert c["diverged"] == 0 and c["reinit"] == 0 and c["imu_rejected"] == 0
    assert "localization_ready" in scores["events"]


def test_every_injected_jump_rejected(scores):
    assert scores["jumps_injected"] == len(JUMPS_AT_S)
    assert scores["jumps_rejected"] == scores["jumps_injected"]
    assert scores["counters"]["gnss_offsets_accepted"] == 0  # single epochs are not "persistent"


def _tilt_runs(overrides: dict) -> dict:
    from symeterd.pipeline.localization import make_localizer
    from symeterd.sim.scenario import Simulation

    out = {}
    for radius in (0.0, 4.5):
        # no lidar: the filter reads the IMU and GNSS only, and the simulator's streams are
        # seeded apart, so the same samples reach it without ray casting every scan
        cfg = Config().replace(sim={"apron_turn_radius_m": radius, **overrides.get("sim", {})}, lidar={"enabled": False},
                               localization=overrides.get("localization", {}))
        est = make_localizer(cfg)
        run(cfg, scenario="filling-day", duration_s=45.0, seed=1, outage_at_s=None, jumps_at_s=(), estimator=est)
        sim = Simulation(cfg, seed=1, scenario="filling-day")
        sim.step_until(sim.t0_ns + 45_000_000_000)
        out[radius] = (est.tilt_settled(), est.status(), sim.imu.acc_bias)
    return out


def test_tilt_settles_after_a_full_turn_and_not_on_straight_runs():
    """The accelerometer bias (the simulator's MTi-28A: 0.02 m/s² per axis) is learnt only when
    the heading turns, and with the MTi-28A's gyro (0.05 °/s/√Hz) the turn alone is not enough:
    its tilt wanders by 0.05°/√s, as much apparent horizontal acceleration over the 20 s circle
    as the bias. The apron's pitch reference (the rear axle rolls in the body's plane on the
    hard yard) holds the pitch through the circle, and the circle separates the rest
    (docs/localization.md, "Tilt settled"): the filling day's straight runs leave the bias's
    sigma above the threshold, the circle on the apron before them brings it below, with the
    estimate near the truth."""
    out = _tilt_runs({})
    why = {r: (o[0], o[1]["acc_bias_mps2"], o[1]["acc_bias_std_mps2"], [round(float(x), 4) for x in o[2]])
           for r, o in out.items()}
    assert out[0.0][0] is False and out[4.5][0] is True, why
    st, truth = out[4.5][1], out[4.5][2]
    assert max(st["acc_bias_std_mps2"][:2]) <= 0.01 < min(out[0.0][1]["acc_bias_std_mps2"][:2]), why
    for k in (0, 1):  # the estimate within its sigma (measured: 1.8 and 1.2 sigma), straight runs or not
        assert abs(st["acc_bias_mps2"][k] - truth[k]) < 2.5 * st["acc_bias_std_mps2"][k], why
        assert abs(out[0.0][1]["acc_bias_mps2"][k] - out[0.0][2][k]) < 2.5 * out[0.0][1]["acc_bias_std_mps2"][k], why


def test_a_1_hz_receiver_is_followed_without_outages():
    """A receiver left at its factory 1 Hz: the gap between two fixes is no outage (the event
    would fire every second), and the IMU carries the pose between them to a few centimetres.
    Each fix reaches the filter 0.1 s after its time (the driver's hold)."""
    cfg = Config().replace(lidar={"enabled": False}, gnss={"rate_hz": 1.0}, localization={"selftests": False})
    res = run(cfg, scenario="filling-day", duration_s=30.0, seed=1, fix_delay_s=0.1)
    assert res["fix_counts"].get("RTK fixed", 0) >= 25, res["fix_counts"]
    assert "gnss_outage" not in res["events"], res["events"]
    assert res["pos_h_rmse_m"] < 0.05 and res["pos_v_rmse_m"] < 0.05, res
