"""A day-long session in bounded memory (issue 18): what the demo's process keeps per pose,
surface, load and RTCM frame stays bounded however long it runs (sizes, not RSS timings).

Before these bounds the demo grew by about 130 MB per hour of session: the simulator's truth
kept every surface (0.56 MB every 30 s) and every 100 Hz pose, each spread load kept its
mound's nodes, and the fake receiver kept every RTCM byte and frame it was sent (4 kB/s).
"""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np

from symeterd.config import Config
from symeterd.drivers.rtcm import encode_frame
from symeterd.sim.devices.fake_gnss import RTCM_KEPT_BYTES, RTCM_KEPT_FRAMES, FakeGnss
from symeterd.sim.scenario import Simulation
from symeterd.timebase import VirtualClock
from tests.conftest import ROOT

S = 1_000_000_000


def _feed_truth(truth, t0_ns: int, seconds: int, pose_hz: int = 100) -> None:
    """``seconds`` of poses (one batch a second) and the periodic records, without simulating."""
    for k in range(seconds):
        t = t0_ns + k * S + np.arange(pose_hz, dtype=np.int64) * (S // pose_hz)
        z3 = np.zeros((pose_hz, 3))
        truth.record_poses(t, z3, np.tile([1.0, 0.0, 0.0, 0.0], (pose_hz, 1)), z3, np.zeros(pose_hz), np.zeros(pose_hz))
        truth.tick(int(t[0]))


def test_the_truth_keeps_its_history_window_only_after_an_hour():
    history_s = 300
    cfg = Config().replace(sim={"truth_history_s": float(history_s)})
    sim = Simulation(cfg, 1)
    truth, t0 = sim.truth, sim.t0_ns
    _feed_truth(truth, t0, 3600)
    t_end = t0 + (3600 - 1) * S
    poses = truth.pose_history()["t_ns"]
    # the last history_s are all there, in order, at 100 Hz
    assert poses[0] <= t_end - history_s * S and poses[-1] == t_end + 99 * (S // 100)
    assert np.all(np.diff(poses) == S // 100)
    # ... and not much more (the buffer drops the old poses when it is full): an hour of
    # session would be 360 000 poses (24 MB) and 120 surfaces (67 MB)
    assert len(truth._pose_buf[0]) <= 4 * 100 * history_s
    assert len(poses) <= 2.05 * 100 * history_s
    surf = truth.surfaces()
    assert surf["t_ns"][0] <= t_end - history_s * S
    assert len(surf["t_ns"]) <= history_s / cfg.sim.truth_surface_interval_s * 1.1 + 2
    assert surf["surface_z"].shape[0] == len(surf["t_ns"])
    series = truth.series()["t_ns"]
    assert series[0] <= t_end - history_s * S and len(series) <= 1.1 * history_s + 2
    # a truth.npz written now holds the window (and the final surface)
    assert truth.surface_at(t_end)[0] == surf["t_ns"][-1]


def test_a_truth_of_a_short_run_keeps_everything():
    sim = Simulation(Config(), 1)  # sim.truth_history_s: an hour
    _feed_truth(sim.truth, sim.t0_ns, 300)
    assert len(sim.truth.pose_history()["t_ns"]) == 300 * 100
    assert len(sim.truth.surfaces()["t_ns"]) == 10 and len(sim.truth.series()["t_ns"]) == 300


def test_the_fake_receiver_keeps_the_first_rtcm_only_and_counts_it_all():
    fake = FakeGnss(VirtualClock())
    frame = encode_frame(bytes(range(200)))
    chunk = frame * 50  # ~10 kB, as the relay writes it
    n_chunks = 3 * RTCM_KEPT_BYTES // len(chunk)
    for _ in range(n_chunks):
        fake._on_bytes(chunk)
    assert fake.rtcm_frames_received == 50 * n_chunks
    assert len(fake.rtcm_bytes) < RTCM_KEPT_BYTES + len(chunk)
    assert len(fake.rtcm_frames) <= RTCM_KEPT_FRAMES
    assert bytes(fake.rtcm_bytes).startswith(b"".join(fake.rtcm_frames))


def test_freed_arrays_held_by_the_c_allocator_are_given_back_to_the_system():
    """glibc keeps freed heap memory resident (docs/architecture.md, "Memory"): 64 MiB of
    arrays freed under a live one stay in the process until ``memory.Releaser`` trims; a fresh
    process, so that nothing else of the suite's heap counts."""
    code = """
import json
import numpy as np
from symeterd.memory import Releaser, rss_bytes
big = np.ones((4 << 20) // 8); del big  # a freed mapping: glibc's mmap threshold rises to 4 MiB
r0 = rss_bytes()
held = [np.ones((1 << 20) // 8) for _ in range(64)]  # so 64 MiB now come from the heap
keep = np.ones((1 << 20) // 8)  # and the heap's top stays in use
del held
r1 = rss_bytes()
rel = Releaser()
got = rel.release()
print(json.dumps({"held": r1 - r0, "released": got, "after": rss_bytes() - r0, "status": rel.status()}))
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    r = json.loads(out.stdout)
    assert r["held"] > 60e6  # freed, and still resident
    assert r["released"] > 60e6 and r["after"] < 10e6  # given back
    assert r["status"]["trims"] == 1 and r["status"]["released_mb"] > 60


class _DrivingFilter:
    """The three estimator outputs the tilt check reads: driving straight at 2 m/s on a bracket
    pitched 1° more than configured (so v_z / v_x = tan 1°), level, no pitching."""

    body_rate_radps = np.zeros(3)
    vehicle_attitude = np.array([1.0, 0.0, 0.0, 0.0])

    def body_velocity_mps(self) -> np.ndarray:
        return np.array([2.0, 0.0, 2.0 * np.tan(np.radians(1.0))])


def test_the_imu_tilt_check_left_pending_keeps_its_newest_epochs_only():
    # a test the driving never decides (no turn for the roll) runs all day: it kept every 10 Hz
    # epoch (36 000 floats an hour), and its caller takes their median at every fix
    from symeterd.messages import FixType, GnssFix
    from symeterd.pipeline.selftest import TILT_NHC_KEPT, TILT_NHC_S, TiltCheck

    tc, est = TiltCheck(), _DrivingFilter()
    fix = GnssFix(t_ns=0, utc_ns=0, fix=FixType.RTK_FIXED, lat_deg=0.0, lon_deg=0.0, alt_msl_m=0.0, geoid_sep_m=0.0,
                  speed_mps=2.0)
    for _ in range(8000):  # 13 min of driving
        assert tc.add(fix, est)
    assert TILT_NHC_S / 0.1 <= len(tc._nhc) <= TILT_NHC_KEPT <= 6000
    pitch, sd = tc.pitch_error_deg()
    assert abs(pitch - 1.0) < 1e-9 and sd == 0.0
