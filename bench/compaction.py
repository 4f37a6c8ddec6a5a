"""Compaction accuracy and latency against the simulator's truth (docs/compaction.md).

The whole appliance runs headless: fake devices -> real drivers -> localization -> mapping ->
compaction, on the virtual clock, with loads entered every 10 simulated seconds (the truth's
mass brought in since the last entry). Scored at the end:

* ``pass_count_exact_pct``: cells away from tyre edges (truth count equal in the 3x3
  neighbourhood) that anyone drove over (truth or measured > 0), whose count is exact;
  "Away from tyre edges" therefore means at least about one cell (5 cm) from any edge of
  the truth's pass pattern: RTK-fixed poses (1-2 cm) must then count exactly;
* ``pass_count_within1_pct``: all cells driven over, count within +-1;
* ``pass_count_exact_pct_truth_poses``: the same as the first, with PassCounter fed the
  simulator's true poses instead of the localizer's (the counting rule alone; the gap to
  ``pass_count_exact_pct`` is localization error);
* ``layer_thickness_rmse_m`` / ``settlement_rmse_m``: cells under the interior of the last
  layer spread (1 m from its tapered ends, 0.3 m from the walls) that the lidar saw after the
  spreading ended: measured loose thickness (peak - base) and settlement (peak - now) of
  the current layer against the same quantities of the true surface (sampled every second);
* ``density_error_pct``: measured bulk density (loads / mapped volume gain) against loads /
  true volume gain;
* ``update_latency_ms``: p95 of wall time from a pose entering the mapping queue to the
  first published snapshot that includes it.

Last line of output: one JSON object.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import platform
import tempfile
import time
from pathlib import Path

import numpy as np

from symeterd.config import Config
from symeterd.messages import FixType, Pose
from symeterd.pipeline.compaction import PassCounter
from symeterd.sim.demo import FakeDevices, SimRunner, _wait_streaming
from symeterd.sim.scenario import Simulation
from symeterd.timebase import VirtualClock

TARGETS = {"pass_count_exact_pct": (">=", 98.0), "pass_count_within1_pct": (">=", 99.0),
           "layer_thickness_rmse_m": ("<=", 0.02), "settlement_rmse_m": ("<=", 0.015),
           "density_error_pct": ("<=", 5.0), "update_latency_ms": ("<=", 500.0)}


_Z3 = np.zeros(3)


def _edge_free(truth: np.ndarray) -> np.ndarray:
    """Cells whose 3x3 neighbourhood has the same truth count (not on a tyre edge)."""
    p = np.pad(truth, 1, mode="edge")
    same = np.ones(truth.shape, dtype=bool)
    for du in (-1, 0, 1):
        for dv in (-1, 0, 1):
            same &= p[1 + du:1 + du + truth.shape[0], 1 + dv:1 + dv + truth.shape[1]] == truth
    return same


async def run(seconds: float = 150.0, scenario: str = "filling-day", seed: int = 1, load_every_s: float = 10.0,
              data_dir: str | None = None, dump: str | None = None, overrides: dict | None = None) -> dict:
    from symeterd.daemon import Daemon

    cfg = Config().replace(sim={"scenario": scenario, "seed": seed}, **(overrides or {}))
    clock = VirtualClock()
    work = Path(tempfile.mkdtemp(prefix="symeter-bench-compaction-"))
    devices = FakeDevices(clock, work, seed=seed)
    ep = await devices.start()
    host, port = ep["lidar"]
    dcfg = cfg.replace(lidar={"host": host, "port": port}, imu={"port": ep["imu"]},
                       gnss={"port": ep["gnss"], "rtcm_source": "none"}, ntrip={"enabled": False},
                       daemon={"data_dir": str(Path(data_dir) if data_dir else work / "data")})
    daemon = Daemon(dcfg, clock, serve_ui=False, install_signals=False)

    # latency instrumentation: wall time of each pose put, and of each publish
    puts: list[tuple[float, int]] = []
    pubs: list[tuple[float, int]] = []
    poses: list[Pose] = []
    heights: list[tuple[int, np.ndarray]] = []
    put0 = daemon.map_queue.put

    def put(item):
        if isinstance(item, Pose):
            puts.append((time.perf_counter(), int(item.t_ns)))
            if dump:
                poses.append(item)
        put0(item)

    daemon.map_queue.put = put
    pub0 = daemon._publish

    def publish():
        pub0()
        snap = daemon.map_snapshot()
        if snap is not None and snap.pose is not None:
            pubs.append((time.perf_counter(), int(snap.pose.t_ns)))
        if dump and snap is not None:
            heights.append((int(snap.t_ns), np.asarray(snap.height_m, dtype=np.float32)))

    daemon._publish = publish

    wall0 = time.monotonic()
    await daemon.start()
    try:
        await _wait_streaming(daemon, clock)
        await daemon.start_session()
        sim = Simulation(dcfg, seed=seed, t0_ns=clock.now_ns())
        runner = SimRunner(sim, devices, clock, backlog=daemon.pipeline_backlog)
        truth = sim.truth
        surf_t, surf = [], []
        mass_entered = truth.mass_kg()
        v_truth0 = truth.volume_m3()
        loads_kg = 0.0
        t = 0.0
        while t < seconds:
            t = min(seconds, t + 1.0)
            await runner.run(t)
            surf_t.append(t)
            surf.append(truth.surface_z_grid())
            if t % load_every_s < 1e-9 or t >= seconds:
                m = truth.mass_kg()
                if m - mass_entered > 1.0:
                    await daemon.drain()
                    await daemon.add_load(m - mass_entered)
                    loads_kg += m - mass_entered
                    mass_entered = m
        await asyncio.sleep(0.05)
        await daemon.drain()
        snap = daemon.map_snapshot()
        fig = daemon._session_figures(snap) or {}
        out = score(sim, snap, np.array(surf_t), np.array(surf), loads_kg, truth.volume_m3() - v_truth0, fig,
                    puts, pubs)
        out.update({"bench": "compaction", "scenario": scenario, "seed": seed, "sim_seconds": seconds,
                    "wall_seconds": round(time.monotonic() - wall0, 1), "machine": f"{platform.machine()} "
                    f"{platform.processor() or ''} {__import__('os').cpu_count()} cpu".strip(),
                    "alerts": [a["kind"] for a in daemon.alert_status(snap)]})
        if dump:  # raw material for replaying PassCounter / CompactionState offline
            ok = [p for p in poses if np.all(np.isfinite(p.position_m))]
            np.savez(dump, pose_t_ns=np.array([p.t_ns for p in ok]), pose_pos=np.array([p.position_m for p in ok]),
                     pose_quat=np.array([p.quat_wxyz for p in ok]), pose_vel=np.array([p.velocity_mps for p in ok]),
                     pose_fix=np.array([int(p.fix) for p in ok]), h_t_ns=np.array([t for t, _ in heights]),
                     h=np.array([h for _, h in heights]), truth_passes=sim.truth.passes_grid(),
                     meas_passes=np.asarray(snap.passes), surf_t=np.array(surf_t), surf=np.array(surf),
                     sim_t0_ns=sim.t0_ns, loads_kg=loads_kg, truth_gain=truth.volume_m3() - v_truth0,
                     session_t0_ns=int(daemon._session_t0_ns or 0), last_seen_ns=np.asarray(snap.last_seen_ns),
                     layer_index=np.asarray(snap.layer_index), layer_thickness_m=np.asarray(snap.layer_thickness_m),
                     settlement_m=np.asarray(snap.settlement_m))
            sim.save_truth(str(dump) + ".truth.npz")
        await daemon.stop_session()
        return out
    finally:
        await daemon.shutdown()
        await devices.stop()


def score(sim, snap, surf_t, surf, loads_kg, truth_gain_m3, fig, puts, pubs) -> dict:
    g = sim.grid
    truth_p = sim.truth.passes_grid().astype(np.int32)
    meas_p = np.asarray(snap.passes, dtype=np.int32)
    driven = (truth_p > 0) | (meas_p > 0)
    core = driven & _edge_free(truth_p)
    exact = float(100.0 * np.mean(meas_p[core] == truth_p[core])) if core.any() else None
    within1 = float(100.0 * np.mean(np.abs(meas_p[driven] - truth_p[driven]) <= 1)) if driven.any() else None

    # the same count from the truth's own poses (counting rule vs localization error)
    pc = PassCounter(g, sim.cfg.tractor)
    h = sim.truth.pose_history()
    for t_ns, p, q, v in zip(h["t_ns"], h["pos_enu"], h["quat_wxyz"], h["vel_enu"]):
        pc.update(Pose(int(t_ns), p, q.astype(float), v.astype(float), _Z3, _Z3, FixType.RTK_FIXED))  # exact
    tpp = pc.passes.astype(np.int32)
    drv_t = (truth_p > 0) | (tpp > 0)
    core_t = drv_t & _edge_free(truth_p)
    exact_tp = float(100.0 * np.mean(tpp[core_t] == truth_p[core_t])) if core_t.any() else None

    # layers: the last job that has finished spreading
    th_rmse = st_rmse = None
    n_layer_cells = 0
    jobs = [j for j in sim.spec.layers if j.t_start_s + j.duration_s <= surf_t[-1] - 1.0]
    if jobs:
        job = jobs[-1]
        U, V = g.cell_centres()
        sel = (U >= job.u0_m + 1.0) & (U <= job.u1_m - 1.0) & (np.abs(V) <= g.width_m / 2 - 0.3)
        before = surf_t < job.t_start_s
        base_t = surf[before][-1] if before.any() else surf[0]
        after = surf_t >= job.t_start_s
        peak_t = surf[after].max(axis=0)
        now_t = surf[-1]
        t_end_ns = sim.t0_ns + int((job.t_start_s + job.duration_s) * 1e9)
        ok = (sel & (np.asarray(snap.layer_index) >= 1) & (np.asarray(snap.last_seen_ns) >= t_end_ns)
              & np.isfinite(snap.layer_thickness_m))
        # the measured current layer must be this job's: as many layers as jobs over the cell
        n_jobs = sum(((U >= j.u0_m) & (U <= j.u1_m)).astype(int) for j in jobs)
        ok &= np.asarray(snap.layer_index) == n_jobs
        n_layer_cells = int(ok.sum())
        if n_layer_cells:
            th_true = (peak_t - base_t)[ok]
            st_true = (peak_t - now_t)[ok]
            th_rmse = float(np.sqrt(np.mean((np.asarray(snap.layer_thickness_m)[ok] - th_true) ** 2)))
            st_rmse = float(np.sqrt(np.mean((np.asarray(snap.settlement_m)[ok] - st_true) ** 2)))

    dens_err = None
    meas_rho = fig.get("bulk_density_kg_m3")
    true_rho = loads_kg / truth_gain_m3 if loads_kg > 0 and truth_gain_m3 > 0 else None
    if meas_rho and true_rho:
        dens_err = float(100.0 * abs(meas_rho - true_rho) / true_rho)

    lat = None
    if puts and pubs:
        pw = np.array([p[0] for p in pubs])
        pt = np.maximum.accumulate(np.array([p[1] for p in pubs]))
        lats = []
        for w, t_ns in puts:
            i = int(np.searchsorted(pt, t_ns))
            if i < len(pubs):
                j = max(i, int(np.searchsorted(pw, w)))
                if j < len(pubs):
                    lats.append(pw[j] - w)
        if lats:
            lat = float(np.percentile(lats, 95) * 1e3)

    r = lambda x, d: None if x is None else round(x, d)  # noqa: E731
    return {
        "pass_count_exact_pct": r(exact, 2), "pass_count_within1_pct": r(within1, 2),
        "pass_count_exact_pct_truth_poses": r(exact_tp, 2),
        "layer_thickness_rmse_m": r(th_rmse, 4), "settlement_rmse_m": r(st_rmse, 4),
        "density_error_pct": r(dens_err, 2), "update_latency_ms": r(lat, 1),
        "cells_driven": int(driven.sum()), "cells_edge_free": int(core.sum()), "layer_cells_scored": n_layer_cells,
        "loads_t": round(loads_kg / 1000.0, 3), "measured_density_kg_m3": r(meas_rho, 1),
        "truth_density_kg_m3": r(true_rho, 1), "coverage_target": r((snap.compaction or {}).get("coverage_target"), 4),
        "max_passes_truth": int(truth_p.max()), "max_passes_measured": int(meas_p.max()),
    }


def targets_met(out: dict) -> dict:
    res = {}
    for k, (op, lim) in TARGETS.items():
        v = out.get(k)
        res[k] = v is not None and (v >= lim if op == ">=" else v <= lim)
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=150.0)
    ap.add_argument("--scenario", default="filling-day")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--dump", help="write poses, published heights and truth to this .npz (debugging)")
    args = ap.parse_args()
    out = asyncio.run(run(args.seconds, args.scenario, args.seed, dump=args.dump))
    out["targets_met"] = targets_met(out)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
