"""`symeterd calibrate` on the simulated calibration drive (issue 5; docs/localization.md).

    .venv/bin/python bench/calibration.py [--duration 240] [--seed 3]

The simulator carries the IMU rotated by (roll, pitch, yaw) = (1.5°, −1.2°, 2.3°) (3.0° in
all) and the antenna where the default config says; the drive is recorded as the daemon
records it (decoded messages, gzip JSONL) and calibrated through the real command line with a
config whose IMU mount is zero and whose antenna is 20 cm off. Scores: the rotation error of
the recovered mount (°), the lever-arm error (m), the printed 1-sigma. The last line is one
JSON object. (tests/unit/test_calibrate_drive.py runs the first 100 s of the same drive.)
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import platform
import subprocess
import sys
import tempfile
import time
import tomllib
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from bench.localization import gnss_message, imu_message  # noqa: E402
from symeterd import geo  # noqa: E402
from symeterd.config import Config  # noqa: E402
from symeterd.sim.measurements import SimGnssEpoch, SimImuSample  # noqa: E402
from symeterd.sim.scenario import Simulation  # noqa: E402
from symeterd.store.recorder import Recorder  # noqa: E402

TRUE_IMU = {"roll_deg": 1.5, "pitch_deg": -1.2, "yaw_deg": 2.3}
LEVER_ERROR_M = (0.16, -0.12, 0.0)


def angle_deg(m1: dict, m2: dict) -> float:
    d = geo.quat_to_matrix(geo.mount_quat(**m1)).T @ geo.quat_to_matrix(geo.mount_quat(**m2))
    return math.degrees(math.acos(max(-1.0, min(1.0, (float(np.trace(d)) - 1.0) / 2.0))))


def config_text(gnss_xy) -> str:
    import re

    text = (ROOT / "config.toml").read_text()
    head, sep, rest = text.partition("[mounts.gnss]\n")
    body, nxt, tail = rest.partition("\n[")
    body = re.sub(r"^x_m = \S+", f"x_m = {gnss_xy[0]:.3f}", body, flags=re.M)
    body = re.sub(r"^y_m = \S+", f"y_m = {gnss_xy[1]:.3f}", body, flags=re.M)
    return head + sep + body + nxt + tail


def run(duration_s: float, seed: int, workdir: Path) -> dict:
    base = Config()
    sim_cfg = base.replace(mounts=dataclasses.replace(base.mounts, imu=dataclasses.replace(base.mounts.imu, **TRUE_IMU)))
    g = base.mounts.gnss
    true_lever = np.array([g.x_m, g.y_m, g.z_m])
    told = true_lever + np.array(LEVER_ERROR_M)
    cfg_path = workdir / "config.toml"
    cfg_path.write_text(config_text(told))
    sim = Simulation(sim_cfg, seed=seed, scenario="calibration-drive")
    rec_path = workdir / "drive.jsonl.gz"
    rec = Recorder(rec_path)
    n = 0
    for t in range(1, int(duration_s) + 1):
        for m in sim.step_until(sim.t0_ns + t * 1_000_000_000):
            if isinstance(m, SimImuSample):
                n += 1
                rec.add(imu_message(m, n, base.imu.magnetic_declination_deg))
            elif isinstance(m, SimGnssEpoch):
                rec.add(gnss_message(m))
    rec.close()
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    w0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "symeterd", "calibrate", str(rec_path), "--config", str(cfg_path)],
                       capture_output=True, text=True, env=env, timeout=900)
    wall = time.perf_counter() - w0
    if r.returncode != 0:
        return {"error": r.stderr[-1000:]}
    out = tomllib.loads(r.stdout)
    imu, gnss = out["mounts"]["imu"], out["mounts"]["gnss"]
    got = {k: imu[k] for k in TRUE_IMU}
    lever = np.array([gnss["x_m"], gnss["y_m"], gnss["z_m"]])
    sig = {}
    for line in r.stdout.splitlines():
        if "# ±" in line and "=" in line:
            k = line.split("=")[0].strip()
            sig.setdefault(k, []).append(float(line.split("# ±")[1]))
    return {
        "sim_seconds": duration_s, "seed": seed, "records": rec.count,
        "rotation_error_deg": round(angle_deg(got, TRUE_IMU), 3),
        "roll_pitch_yaw_error_deg": [round(got[k] - TRUE_IMU[k], 3) for k in TRUE_IMU],
        "roll_pitch_yaw_std_deg": [sig.get(k, [None])[0] for k in TRUE_IMU],
        "lever_error_m": round(float(np.linalg.norm(lever - true_lever)), 4),
        "lever_error_xyz_m": [round(float(x), 4) for x in lever - true_lever],
        "lever_std_m": [sig.get(k, [None])[-1] for k in ("x_m", "y_m", "z_m")],
        "calibrate_wall_s": round(wall, 2),
        "targets": {"rotation_error_deg": 0.2, "lever_error_m": 0.03},
        "output": r.stdout,
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=240.0, help="simulated seconds of the drive")
    ap.add_argument("--seed", type=int, default=3)
    a = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as d:
        res = run(a.duration, a.seed, Path(d))
    res["machine"] = f"{platform.machine()} {platform.python_version()}"
    print(res.pop("output", ""))
    print(json.dumps(res, sort_keys=True))
    return 0


if __name__ == "__main__":
    sys.exit(main())
