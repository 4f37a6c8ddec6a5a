"""Correct installations other than the shipped one: does the appliance measure as well?

The shipped config.toml is one tractor. A real fleet has the IMU upside down or turned on its
plate, the lidar higher or flatter, the antenna off the centre line (by a wall: RTK float from
multipath), receivers at 1, 5 or 20 Hz, an IMU at 50 Hz, silos anywhere on the globe at any
azimuth. Each variant here is a *correct* installation — the config says what is fitted, the
simulator is given the same — run as a headless filling-day session through the real path
(`symeterd demo --headless`: fake devices on ptys/TCP, the daemon's drivers and pipeline).

Per variant: the volume error against the truth, the stored map's RMSE against the true
surface (bench/commissioning.py's ``map_rmse_m``: each cell against the truth nearest to when
it was last seen, inside the walls), the share of scans fused, the fix types, the mount checks,
and whether mapping was paused. A correct installation must never fail a check nor pause the
map (``false_alarms``), and should map about as well as the shipped one.

Usage: ``python bench/installations.py [--duration 90] [--only name,name] [--jobs 1]``; the
last line is one JSON object.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import json
import os
import platform
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from symeterd.config import Config, load_config  # noqa: E402

#: name -> {section: {key: value}} over the shipped config; mounts as {"mounts.imu": {...}}
VARIANTS: dict[str, dict] = {
    "shipped": {},
    "imu_upside_down_turned": {"mounts.imu": {"x_m": 0.4, "y_m": 0.35, "z_m": 1.9, "roll_deg": 180.0, "yaw_deg": 90.0}},
    "lidar_flatter_higher": {"mounts.lidar": {"z_m": 3.4, "pitch_deg": 22.0}},
    "lidar_rolled_offset": {"mounts.lidar": {"x_m": 1.9, "y_m": 0.3, "roll_deg": 2.0}},
    "antenna_right_by_wall": {"mounts.gnss": {"x_m": 0.3, "y_m": -0.4, "z_m": 3.0}},
    "gnss_1hz": {"gnss": {"rate_hz": 1.0}},
    "gnss_5hz": {"gnss": {"rate_hz": 5.0}},
    "gnss_20hz": {"gnss": {"rate_hz": 20.0}},
    "imu_50hz": {"imu": {"rate_hz": 50}},
    "silo_south_azimuth_217": {"silo": {"datum_lat_deg": -37.8, "datum_lon_deg": 145.1, "datum_h_m": 210.0,
                                        "axis_azimuth_deg": 217.0, "length_m": 40.0, "width_m": 14.0,
                                        "floor_slope_pct": 2.0, "back_wall": False}},
}


def variant_config(shipped: Config, changes: dict) -> Config:
    """The shipped config with a variant's changes; the simulator is fitted the same (a correct
    installation: no ``[sim.true_mounts]``)."""
    mounts = shipped.mounts
    plain = {}
    for section, kv in changes.items():
        if section.startswith("mounts."):
            name = section.split(".", 1)[1]
            mounts = dataclasses.replace(mounts, **{name: dataclasses.replace(getattr(mounts, name), **kv)})
        else:
            plain[section] = kv
    return shipped.replace(mounts=mounts, **plain)


def run_variant(name: str, duration_s: float) -> dict:
    """One headless session (in a process of its own) -> the variant's row."""
    from bench.commissioning import _checks_from_db, map_rmse_m
    from symeterd.sim.demo import run_demo

    cfg = variant_config(load_config(ROOT / "config.toml"), VARIANTS[name])
    t0 = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="symeter-installation-") as data:
        s = asyncio.run(run_demo(cfg, headless=True, duration_s=duration_s, data_dir=data))
        db = Path(s["db"])
        checks = _checks_from_db(db, s["session_id"])
        rmse = map_rmse_m(db, s["session_id"], s["truth"], cfg)
    return {
        "name": name, "changes": VARIANTS[name], "volume_error_pct": s["volume_error_pct"],
        "map_rmse_m": None if rmse is None else round(rmse, 4), "coverage": s["coverage"],
        "scans_fused_pct": round(100.0 * s["scans_fused"] / max(1, s["scans"]), 1),
        "scans_refused_pose": s["scans_refused_pose"], "gnss_quality_counts": s["gnss_quality_counts"],
        "selftests": s["selftests"], "failed_checks": checks["failed_checks"],
        "mapping_paused": s["mapping_paused"], "mapping_paused_s": s["mapping_paused_s"],
        "wall_s": round(time.monotonic() - t0, 1),
    }


def score(rows: list[dict]) -> dict:
    base = next((r for r in rows if r["name"] == "shipped"), None)
    worst = max(rows, key=lambda r: abs(r["volume_error_pct"] or 0.0))
    rmses = [r["map_rmse_m"] for r in rows if r["map_rmse_m"] is not None]
    return {
        "variants": len(rows),
        "false_alarms": sorted(r["name"] for r in rows if r["failed_checks"] or r["mapping_paused"]),
        "worst_volume_error_pct": worst["volume_error_pct"], "worst_volume_variant": worst["name"],
        "worst_map_rmse_m": max(rmses) if rmses else None,
        "shipped_map_rmse_m": base["map_rmse_m"] if base else None,
        "shipped_volume_error_pct": base["volume_error_pct"] if base else None,
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration", type=float, default=90.0, help="simulated seconds per session")
    ap.add_argument("--only", default="", help="comma-separated variant names")
    ap.add_argument("--jobs", type=int, default=1)
    a = ap.parse_args(argv)
    names = [n for n in a.only.split(",") if n] or list(VARIANTS)
    unknown = [n for n in names if n not in VARIANTS]
    if unknown:
        ap.error(f"unknown variant(s) {unknown}; known: {', '.join(VARIANTS)}")
    with ProcessPoolExecutor(max_workers=a.jobs, mp_context=get_context("spawn")) as pool:
        rows = list(pool.map(run_variant, names, [a.duration] * len(names)))
    for r in rows:
        print(json.dumps(r), flush=True)
    out = score(rows) | {"sim_seconds": a.duration, "machine": platform.machine(), "cpus": os.cpu_count(),
                         "loadavg": [round(x, 2) for x in os.getloadavg()], "rows": rows}
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
