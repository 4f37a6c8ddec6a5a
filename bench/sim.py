"""Simulator speed: simulated seconds per wall second generating all sensors (no wire
encoding), lidar rays cast per second, peak RSS. Last line of output: one JSON object."""

from __future__ import annotations

import argparse
import json
import resource
import time

import numpy as np

from symeterd.config import Config
from symeterd.sim.scenario import Simulation
from symeterd.sim.measurements import SimLidarScan


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seconds", type=float, default=60.0, help="simulated seconds")
    ap.add_argument("--scenario", default="filling-day")
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()

    sim = Simulation(Config(), args.seed, scenario=args.scenario)
    n = {"lidar": 0, "imu": 0, "gnss": 0}
    t_wall = time.perf_counter()
    step_ns = 100_000_000
    t = sim.t0_ns
    end = sim.t0_ns + int(args.seconds * 1e9)
    while t < end:
        t = min(t + step_ns, end)
        for m in sim.step_until(t):
            key = "lidar" if isinstance(m, SimLidarScan) else ("imu" if type(m).__name__ == "SimImuSample" else "gnss")
            n[key] += 1
    wall = time.perf_counter() - t_wall

    # ray casting alone: the beams of one scan from the current pose, repeated
    st = sim.tractor
    k = st.kinematics(sim.lidar.beam_times_s(sim.sim_s(end) - 0.03))
    o, d = sim.lidar.rays_site(k["pos_enu"], k["rot"])
    reps = 200
    t0 = time.perf_counter()
    for _ in range(reps):
        sim.world.cast_rays_site(o, d, 30.0)
    cast_s = (time.perf_counter() - t0) / reps

    out = {
        "bench": "sim",
        "scenario": args.scenario,
        "sim_seconds": args.seconds,
        "wall_seconds": round(wall, 3),
        "realtime_factor": round(args.seconds / wall, 2),
        "lidar_rays_per_s": round(len(o) / cast_s),
        "cast_ms_per_scan": round(cast_s * 1e3, 3),
        "measurements": n,
        "true_volume_m3": round(sim.truth.volume_m3(), 3),
        "max_passes": int(np.max(sim.truth.passes)),
        "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, 1),
    }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
