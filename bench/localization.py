"""Localization accuracy against the simulator's truth (issue 5; docs/localization.md).

    .venv/bin/python bench/localization.py --scenario filling-day [--duration 300] [--seed 1]

The filter is driven directly by the simulation's IMU and GNSS measurements converted to
messages as the drivers would (the orientation through the real Xsens adapter
``nwu_quat_to_enu``, the GNSS epoch with its GST sigmas), without the wire, for speed. A
10 s GNSS outage and 1 m single-epoch jumps are injected; the scores are taken against
``Simulation.truth`` while the tractor drives. The last line is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from symeterd import geo  # noqa: E402
from symeterd.config import Config  # noqa: E402
from symeterd.drivers.xsens import nwu_quat_to_enu  # noqa: E402
from symeterd.messages import FixType, GnssFix, ImuSample, Pose  # noqa: E402
from symeterd.pipeline.localization import make_localizer  # noqa: E402
from symeterd.pipeline.pose_history import PoseHistory  # noqa: E402
from symeterd.sim.measurements import SimGnssEpoch, SimImuSample  # noqa: E402
from symeterd.sim.scenario import Simulation  # noqa: E402


RECONVERGED_HOLD_S = 2.0


def imu_message(m: SimImuSample, counter: int, declination_deg: float) -> ImuSample:
    return ImuSample(t_ns=m.t_ns, counter=counter, acc_mps2=np.asarray(m.acc_mps2, float),
                     gyro_radps=np.asarray(m.gyro_radps, float), mag=m.mag,
                     quat_enu_wxyz=nwu_quat_to_enu(m.quat_nwu_wxyz, declination_deg))


def gnss_message(e: SimGnssEpoch, offset_enu=None, site: geo.SiteFrame | None = None) -> GnssFix:
    lat, lon, alt = e.lat_deg, e.lon_deg, e.alt_msl_m
    if offset_enu is not None:
        p = site.geodetic_to_enu(lat, lon, alt + e.geoid_sep_m) + np.asarray(offset_enu)
        la, lo, h = site.enu_to_geodetic(p)
        lat, lon, alt = float(la), float(lo), float(h) - e.geoid_sep_m
    return GnssFix(t_ns=e.t_ns, utc_ns=e.utc_ns, fix=FixType.from_gga_quality(e.gga_quality), lat_deg=lat, lon_deg=lon,
                   alt_msl_m=alt, geoid_sep_m=e.geoid_sep_m, num_sats=e.num_sats, hdop=e.hdop, age_s=e.age_s,
                   station_id=e.station_id, std_east_m=e.std_lon_m, std_north_m=e.std_lat_m, std_up_m=e.std_alt_m,
                   speed_mps=e.speed_mps, course_deg=e.course_deg, gga_quality=e.gga_quality)


def run(cfg: Config, *, scenario: str, duration_s: float, seed: int = 1, outage_at_s: float | None = None,
        outage_s: float = 10.0, jumps_at_s: tuple[float, ...] = (), jump_m: float = 1.0, sim_cfg: Config | None = None,
        estimator=None, keep_truth: bool = False, fix_delay_s: float = 0.0) -> dict:
    """Run the filter on a simulated drive and score it. ``sim_cfg`` is the truth's config
    (mounts as really fitted); ``cfg`` is what the filter is told. ``keep_truth``: the
    result's ``truth`` holds the simulation's pose history (for scores of the caller's own).
    ``fix_delay_s``: each fix reaches the filter this long after its time of validity (behind
    the IMU samples up to then), as the receiver's output and the driver's epoch hold make it."""
    sim = Simulation(sim_cfg or cfg, seed=seed, scenario=scenario)
    site = geo.SiteFrame.from_config(cfg.silo)
    est = estimator or make_localizer(cfg)
    hist = PoseHistory(capacity=int(duration_s * 110) + 10, max_gap_ns=200_000_000)
    t0 = sim.t0_ns
    jump_epochs = set()
    injected = 0
    checks: list[tuple[int, int]] = []  # (jump epoch, rejection counter before it)
    jumps_rejected = 0
    jumps_fixed = [0, 0]  # (injected, rejected) into RTK-fixed epochs
    events = []
    fix_counts: dict[str, int] = {}
    delayed: list = []  # fixes on their way to the filter (fix_delay_s)
    delay_ns = int(fix_delay_s * 1e9)
    counter = 0
    wall = 0.0
    cpu = 0.0
    step = 1_000_000_000
    t = t0
    dec = cfg.imu.magnetic_declination_deg
    rng = np.random.default_rng(seed + 1000)
    while t < t0 + int(duration_s * 1e9):
        t += step
        ms = sim.step_until(t)
        msgs = []
        for m in ms:
            if isinstance(m, SimImuSample):
                counter += 1
                msgs.append(imu_message(m, counter, dec))
            elif isinstance(m, SimGnssEpoch):
                ts = (m.t_ns - t0) * 1e-9
                if outage_at_s is not None and outage_at_s <= ts < outage_at_s + outage_s:
                    continue
                off = None
                if any(a <= ts < a + 0.1 - 1e-9 for a in jumps_at_s):
                    ang = rng.uniform(0, 2 * math.pi)
                    off = jump_m * np.array([math.cos(ang), math.sin(ang), 0.0])
                    jump_epochs.add(m.t_ns)
                msgs.append(gnss_message(m, off, site))
        if delay_ns:
            held, msgs = msgs, []
            for msg in held:
                if isinstance(msg, GnssFix):
                    delayed.append(msg)
                    continue
                while delayed and delayed[0].t_ns + delay_ns <= msg.t_ns:
                    msgs.append(delayed.pop(0))
                msgs.append(msg)
        w0 = time.perf_counter()
        c0 = time.process_time()
        for msg in msgs:
            if isinstance(msg, GnssFix):
                fix_counts[msg.fix.label] = fix_counts.get(msg.fix.label, 0) + 1
            if isinstance(msg, GnssFix) and msg.t_ns in jump_epochs:
                injected += 1
                checks.append((msg.t_ns, est.counters.get("gnss_jumps", 0), msg.fix == FixType.RTK_FIXED))
            out = est.update(msg)
            # a filter may hold a fix until the IMU reaches its time: judge it 50 ms later
            while checks and isinstance(msg, ImuSample) and msg.t_ns >= checks[0][0] + 50_000_000:
                _, before, fixed = checks.pop(0)
                rej = int(est.counters.get("gnss_jumps", 0) > before)
                jumps_rejected += rej
                jumps_fixed[0] += int(fixed)
                jumps_fixed[1] += rej * int(fixed)
            for o in out:
                if isinstance(o, Pose):
                    hist.add(o)
                else:
                    events.append(o)
        wall += time.perf_counter() - w0
        cpu += time.process_time() - c0
    tr = sim.truth.pose_history()
    res = score(tr, hist, t0, outage_at_s, outage_s, jumps_at_s)
    res.update({
        "scenario": scenario, "seed": seed, "sim_seconds": duration_s,
        "jumps_injected": injected, "jumps_rejected": jumps_rejected,
        "jumps_injected_rtk_fixed": jumps_fixed[0], "jumps_rejected_rtk_fixed": jumps_fixed[1],
        "realtime_factor": round(duration_s / wall, 1) if wall > 0 else None,
        "realtime_factor_cpu": round(duration_s / cpu, 1) if cpu > 0 else None,
        "filter_cpu_s": round(cpu, 3), "filter_wall_s": round(wall, 3),
        "events": sorted({e.kind for e in events}),
        "counters": dict(est.counters), "fix_counts": fix_counts,
    })
    if hasattr(est, "status"):
        res["status"] = est.status()
    if keep_truth:
        res["truth"] = tr
    return res


def _errors(tr: dict, hist: PoseHistory, mask: np.ndarray):
    t = tr["t_ns"][mask]
    if t.size == 0 or len(hist) < 2:
        z = np.zeros(0)
        return z.astype(np.int64), np.zeros((0, 3)), z, z, z, np.zeros(0, bool)
    s = hist.sample(t)
    ok = s.valid
    dp = s.position_m[ok] - tr["pos_enu"][mask][ok]
    Rt = geo.quat_to_matrix(tr["quat_wxyz"][mask][ok])
    Re = s.rotation[ok]
    dR = np.einsum("nji,njk->nik", Re, Rt)  # R_est^T R_true
    q = np.array([geo.matrix_to_quat(m) for m in dR]) if len(dR) else np.zeros((0, 4))
    r, p, y = geo.quat_to_euler(q) if len(q) else (np.zeros(0),) * 3
    return t[ok], dp, np.degrees(r), np.degrees(p), np.degrees(y), ok


def _rms(x) -> float:
    x = np.asarray(x, float)
    return float(math.sqrt(np.mean(x * x))) if x.size else float("nan")


def score(tr: dict, hist: PoseHistory, t0: int, outage_at_s, outage_s, jumps_at_s) -> dict:
    ts = (tr["t_ns"] - t0) * 1e-9
    driving = np.abs(tr["speed_mps"]) > 0.2
    base = driving & (ts > 20.0)
    if outage_at_s is not None:
        base &= ~((ts >= outage_at_s) & (ts < outage_at_s + outage_s + 5.0))
    t, dp, er, ep, ey, _ = _errors(tr, hist, base)
    h = np.hypot(dp[:, 0], dp[:, 1])
    # the targets are for RTK fixed: the same errors where the filter's pose carried a fixed fix
    # (RTK float near walls is a GNSS limit, scored in the all-epochs figures)
    fixed = np.array([(p := hist.at(int(x))) is not None and p.fix == FixType.RTK_FIXED for x in t], dtype=bool)
    out = {
        "pos_h_rmse_m": round(_rms(h), 4), "pos_v_rmse_m": round(_rms(dp[:, 2]), 4),
        "roll_rmse_deg": round(_rms(er), 4), "pitch_rmse_deg": round(_rms(ep), 4), "yaw_rmse_deg": round(_rms(ey), 4),
        "pos_h_max_m": round(float(h.max()) if h.size else float("nan"), 4),
        "scored_samples": int(h.size),
        "rtk_fixed_fraction": round(float(fixed.mean()) if fixed.size else float("nan"), 3),
        "pos_h_rmse_rtk_fixed_m": round(_rms(h[fixed]), 4), "pos_v_rmse_rtk_fixed_m": round(_rms(dp[fixed, 2]), 4),
        "roll_rmse_rtk_fixed_deg": round(_rms(er[fixed]), 4), "pitch_rmse_rtk_fixed_deg": round(_rms(ep[fixed]), 4),
        "yaw_rmse_rtk_fixed_deg": round(_rms(ey[fixed]), 4),
    }
    if outage_at_s is not None:
        end = outage_at_s + outage_s
        k = int(np.argmin(np.abs(ts - end)))
        s = hist.sample(tr["t_ns"][k:k + 1])
        e_end = float(np.hypot(*(s.position_m[0, :2] - tr["pos_enu"][k, :2]))) if s.valid[0] else float("nan")
        out["outage_10s_end_error_m"] = round(e_end, 4)
        win = (ts >= end) & (ts < end + 15.0)
        tw, dpw, *_ = _errors(tr, hist, win)
        hw = np.hypot(dpw[:, 0], dpw[:, 1])
        ref = out["pos_h_rmse_rtk_fixed_m"] if math.isfinite(out["pos_h_rmse_rtk_fixed_m"]) else out["pos_h_rmse_m"]
        thr = max(0.03, 2.0 * ref)
        # back within the fixed-RTK error: the first time from which the error stays below the
        # threshold for RECONVERGED_HOLD_S (a later RTK-float excursion is not a reconvergence)
        rec = float("nan")
        tws = (tw - t0) * 1e-9
        for i in range(len(hw)):
            j = int(np.searchsorted(tws, tws[i] + RECONVERGED_HOLD_S))
            if j < len(hw) and np.all(hw[i:j] <= thr):
                rec = tws[i] - end
                break
        out["reconverge_s"] = round(float(max(rec, 0.0)), 2) if math.isfinite(rec) else None
        out["reconverge_threshold_m"] = round(thr, 4)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="filling-day")
    ap.add_argument("--duration", type=float, default=300.0, help="simulated seconds")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--config", help="config.toml (default: the schema defaults)")
    a = ap.parse_args(argv)
    from symeterd.config import load_config

    cfg = load_config(a.config) if a.config else Config()
    d = a.duration
    jumps = tuple(float(x) for x in np.arange(40.0, d - 20.0, 30.0) if not (0.45 * d - 5 <= x <= 0.45 * d + 20))
    res = run(cfg, scenario=a.scenario, duration_s=d, seed=a.seed, outage_at_s=round(0.45 * d, 1), outage_s=10.0,
              jumps_at_s=jumps)
    res["machine"] = f"{platform.machine()} {platform.processor() or ''} {platform.python_version()}".strip()
    res.pop("status", None)
    print(json.dumps(res, sort_keys=True))
    return 0


if __name__ == "__main__":
    sys.exit(main())
