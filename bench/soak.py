"""A day on the farm, accelerated: a filling-day packing session of ``--hours`` simulated hours
(default 10), headless on the virtual clock, through the real path (simulator -> fake devices
-> TCP/pty -> drivers -> queues -> localization and mapping threads -> SQLite), with the
periodic snapshots (``daemon.snapshot_interval_s``) and the IMU/GNSS recording
(``localization.record``) on.

    .venv/bin/python bench/soak.py [--hours 10] [--sample-s 300] [--warmup-s 600] [--trace N] [--census N]

Every ``--sample-s`` simulated seconds it samples the process's RSS, the database's size
(``symeter.sqlite`` with its WAL) and the recordings' size; the growth figures are the
least-squares slopes over the samples after ``--warmup-s`` (the map, the pose history and the
filters fill their fixed-size buffers in the first minutes), per simulated hour. The RSS is
the whole process's: daemon, simulator and fake devices (the simulator keeps
``sim.truth_history_s`` of ground truth; this bench scores nothing against it and keeps one
minute). The session's checkpoints (``daemon.checkpoint_s``) are on: ``checkpoint_ms_p95`` is
the time of one (encode on the mapping worker + durable commit, wall ms), ``checkpoint_mb_per_h``
their bytes per simulated hour (the database's growth besides them is the time series, the
events and the half-hourly whole-grid snapshots).

The last line is JSON, also when the run is stopped early (SIGINT/SIGTERM: ``stopped_early``,
from the samples so far; the session's figures are then missing): ``sim_hours`` (what was
run, never extrapolated), ``loadavg`` (at the end), ``wall_hours``,
``sim_s_per_wall_s``, ``rss_start_mb`` (at the end of the warm-up), ``rss_end_mb``,
``rss_growth_mb_per_h`` (target <= 5), ``db_mb_per_h`` (target <= 50: the steady rate, the
slope over the run's second half), ``db_first_half_mb_per_h`` and ``db_one_time_mb`` (what the
first half grew beyond the steady rate: the cells seen for the first time, once a silo),
``db_10h_day_mb_est`` (one-time + 10 h at the steady rate), ``recording_mb_per_h``,
``checkpoint_ms_p95``, ``queue_drops`` (target 0), ``samples`` and the session's volume figures;
``rss_second_half_mb_per_h`` (the slope over the run's second half, once the silo is covered),
``cpu_s_per_sim_s`` (the process's CPU seconds, all threads, per simulated second: the cost of a
run whatever the machine's load; ``cpu_s_per_sim_s_second_half``: the same over the second half,
so a cost that grows with the session's length shows). Each sample also carries the anonymous and file-backed
resident memory (``/proc/self/smaps_rollup``) and glibc's heap in use, free but held, and
mmapped (``mallinfo2``): ``anon_mb_per_h``, ``heap_in_use_mb_per_h`` are their slopes after the
warm-up, so a growth of the RSS can be told apart from free memory the allocator holds.

``--trace N`` starts ``tracemalloc`` (one frame per allocation) at the end of the warm-up; each
sample then takes a snapshot and prints (stderr) the growth since the first; ``traced_mb_per_h`` is the slope of the Python heap (what
``tracemalloc`` sees: Python objects and numpy arrays, not SQLite's or zstd's own memory), and
``traced_top`` the N source lines whose allocations grew most between the first snapshot and
the last, per simulated hour.

``--census N`` walks the daemon's objects at every sample after the warm-up (attributes, dict
values, sequence items; cheap enough for a long run, unlike ``--trace``): the numpy arrays'
bytes and the containers' items by owner path; ``census_grown`` is the N paths that grew most
between the first census and the last (stderr: at every sample).
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import ctypes
import json
import os
import resource
import signal
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from symeterd.checkpoint import StateEncoder  # noqa: E402
from symeterd.config import load_config  # noqa: E402
from symeterd.sim.demo import run_demo  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
MB = 1e6


def rss_mb() -> float:
    """The process's resident set now (VmRSS), MB."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024 / MB
    raise RuntimeError("no VmRSS in /proc/self/status")


def cpu_s() -> float:
    """The process's CPU seconds so far, all threads (user + system)."""
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def smaps_mb() -> dict:
    """Anonymous against file-backed resident memory (``/proc/self/smaps_rollup``), MB."""
    out = {}
    try:
        with open("/proc/self/smaps_rollup") as f:
            for line in f:
                key, _, rest = line.partition(":")
                if key in ("Anonymous", "Rss"):
                    out[key] = int(rest.split()[0]) * 1024 / MB
    except OSError:
        return {}
    return {"anon_mb": round(out.get("Anonymous", 0.0), 1), "file_mb": round(out.get("Rss", 0.0) - out.get("Anonymous", 0.0), 1)}


class _Mallinfo2(ctypes.Structure):
    _fields_ = [(n, ctypes.c_size_t) for n in ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks",
                                                "fsmblks", "uordblks", "fordblks", "keepcost")]


try:  # glibc >= 2.33
    _libc = ctypes.CDLL("libc.so.6")
    _libc.mallinfo2.restype = _Mallinfo2
except (OSError, AttributeError):
    _libc = None


def malloc_mb() -> dict:
    """glibc's heap: in use, free but held, and the mmapped blocks (``mallinfo2``; all arenas), MB."""
    if _libc is None:
        return {}
    m = _libc.mallinfo2()
    return {"heap_in_use_mb": round(m.uordblks / MB, 1), "heap_free_mb": round(m.fordblks / MB, 1),
            "mmapped_mb": round(m.hblkhd / MB, 1)}


def census(root, *, limit_objects: int = 400_000) -> dict:
    """The numpy arrays and the long containers reachable from ``root`` (the daemon) through
    attributes, dict values and sequence items, by owner path (indices and keys as ``[*]``):
    ``{path: [array bytes, arrays, container items]}``. Each array's memory is counted once
    (a view's base is counted where it is first reached). The walk's own memory (the ids seen,
    the queue) is freed at the end but part of it stays with the allocators: a run with
    ``--census`` held ≈ 20 MB more RSS at 720 simulated s than one without (docs/benchmarks.md, "Soak"), so its
    RSS slope is not the daemon's."""
    seen: set[int] = set()
    counted: set[int] = set()
    out: dict = collections.defaultdict(lambda: [0, 0, 0])
    todo = collections.deque([(root, "daemon")])
    skip = (str, bytes, int, float, bool, type(None), type, type(len), ctypes.CDLL)
    while todo and len(seen) < limit_objects:
        obj, path = todo.popleft()
        if id(obj) in seen or isinstance(obj, skip):
            continue
        seen.add(id(obj))
        if isinstance(obj, np.ndarray):
            base = obj
            while isinstance(base.base, np.ndarray):
                base = base.base
            if id(base) not in counted:
                counted.add(id(base))
                out[path][0] += base.nbytes
                out[path][1] += 1
            continue
        try:
            if isinstance(obj, dict):
                items = list(obj.values())
                out[path][2] += len(items)
                todo.extend((v, path + "[*]") for v in items[:20_000])
            elif isinstance(obj, (list, tuple, collections.deque, set, frozenset)):
                items = list(obj)
                out[path][2] += len(items)
                todo.extend((v, path + "[*]") for v in items[:20_000])
            else:
                d = getattr(obj, "__dict__", None)
                if isinstance(d, dict):
                    todo.extend((v, f"{path}.{k}") for k, v in list(d.items()))
                for k in getattr(type(obj), "__slots__", ()):
                    if hasattr(obj, k):
                        todo.append((getattr(obj, k), f"{path}.{k}"))
        except (RuntimeError, TypeError):  # changed under us by a worker thread: the next sample sees it
            continue
    return dict(out)


def census_growth(a: dict, b: dict, top: int) -> list[dict]:
    """The owner paths whose arrays (MB) or container items grew most from census ``a`` to ``b``."""
    keys = set(a) | set(b)
    rows = [{"where": k, "array_mb": round(b.get(k, [0, 0, 0])[0] / MB, 3),
             "array_mb_diff": round((b.get(k, [0, 0, 0])[0] - a.get(k, [0, 0, 0])[0]) / MB, 3),
             "arrays_diff": b.get(k, [0, 0, 0])[1] - a.get(k, [0, 0, 0])[1],
             "items": b.get(k, [0, 0, 0])[2], "items_diff": b.get(k, [0, 0, 0])[2] - a.get(k, [0, 0, 0])[2]}
            for k in keys]
    rows = [r for r in rows if r["array_mb_diff"] or r["items_diff"]]
    rows.sort(key=lambda r: (-abs(r["array_mb_diff"]), -abs(r["items_diff"])))
    return rows[:top]


def dir_mb(path: Path, pattern: str) -> float:
    return sum(p.stat().st_size for p in path.glob(pattern) if p.is_file()) / MB


def slope_per_h(samples: list[dict], key: str, after_s: float) -> float | None:
    """Least-squares growth of ``key`` per simulated hour over the samples after ``after_s``."""
    pts = [(s["sim_s"], s[key]) for s in samples if s["sim_s"] >= after_s]
    if len(pts) < 2:
        return None
    t, y = np.array(pts).T
    return float(np.polyfit(t / 3600.0, y, 1)[0])


def trace_growth(traces: list, top: int) -> dict:
    """The source lines whose Python allocations grew most between two tracemalloc snapshots,
    MB per simulated hour."""
    (t0, a), (t1, b) = traces
    dt_h = max(t1 - t0, 1e-9) / 3600.0
    stats = b.compare_to(a, "lineno")
    return {"traced_window_s": [t0, t1],
            "traced_mb_per_h": round(sum(st.size_diff for st in stats) / MB / dt_h, 2),
            "top": [{"where": f"{st.traceback[0].filename}:{st.traceback[0].lineno}",
                     "mb_per_h": round(st.size_diff / MB / dt_h, 3), "blocks": st.count_diff} for st in stats[:top]]}


class Probe:
    """Samples RSS, database and recording sizes every ``every_s`` of simulated time."""

    def __init__(self, data: Path, every_s: float, log, *, trace_after_s: float | None = None):
        self.data = data
        self.trace_after_s = trace_after_s  # tracemalloc snapshots from then on (--trace)
        self.trace_top = 20
        self.traces: list[tuple[float, tracemalloc.Snapshot]] = []
        self.every_s = every_s
        self.log = log
        self.samples: list[dict] = []
        self.queue_drops = 0
        self.checkpoints: dict = {}
        self.census_after_s = 0.0
        self.census_top = 0  # --census N: the N owner paths that grew most, every sample
        self.censuses: list[tuple[float, dict]] = []  # the first (end of the warm-up) and the last

    def sample(self, daemon, t0_ns: int, wall0: float) -> None:
        s = {"sim_s": round((daemon.clock.now_ns() - t0_ns) * 1e-9, 1), "wall_s": round(time.monotonic() - wall0, 1),
             "rss_mb": round(rss_mb(), 1), "db_mb": round(dir_mb(self.data, "symeter.sqlite*"), 3),
             "recording_mb": round(dir_mb(self.data / "recordings", "*"), 3), "cpu_s": round(cpu_s(), 1)}
        self.queue_drops = daemon.loc_queue.dropped + daemon.map_queue.dropped
        self.checkpoints = daemon.checkpointer.status()
        s["checkpoint_mb"] = round(self.checkpoints["bytes"] / MB, 3)
        s["checkpoint_held_mb"] = round(self.checkpoints.get("held_bytes", 0) / MB, 3)
        s["entries_mb"] = {k: round(v / MB, 4) for k, v in daemon.checkpointer.encoder.entry_bytes.items()}
        s["queue_drops"] = self.queue_drops
        s.update(smaps_mb())
        s.update(malloc_mb())
        if self.census_top and s["sim_s"] >= self.census_after_s:
            c = census(daemon)
            s["census_array_mb"] = round(sum(v[0] for v in c.values()) / MB, 2)
            self.censuses = [self.censuses[0], (s["sim_s"], c)] if self.censuses else [(s["sim_s"], c)]
            if len(self.censuses) == 2:
                print(json.dumps({"census_window_s": [self.censuses[0][0], s["sim_s"]],
                                  "grown": census_growth(self.censuses[0][1], c, self.census_top)}),
                      file=self.log, flush=True)
        if self.trace_after_s is not None and s["sim_s"] >= self.trace_after_s:
            if not tracemalloc.is_tracing():  # from the warm-up on: what was allocated before is not growth
                tracemalloc.start(1)
            s["traced_mb"] = round(tracemalloc.get_traced_memory()[0] / MB, 2)
            s["tracemalloc_mb"] = round(tracemalloc.get_tracemalloc_memory() / MB, 2)  # its own, part of the RSS
            snap = tracemalloc.take_snapshot().filter_traces([tracemalloc.Filter(False, tracemalloc.__file__)])
            self.traces = [self.traces[0], (s["sim_s"], snap)] if self.traces else [(s["sim_s"], snap)]
            if len(self.traces) == 2:
                print(json.dumps(trace_growth(self.traces, self.trace_top)), file=self.log, flush=True)
        self.samples.append(s)
        print(json.dumps(s), file=self.log, flush=True)

    async def __call__(self, daemon) -> None:
        t0, wall0 = daemon.clock.now_ns(), time.monotonic()
        self.sample(daemon, t0, wall0)
        try:
            while True:
                await daemon.clock.sleep(self.every_s)
                self.sample(daemon, t0, wall0)
        except asyncio.CancelledError:
            if self.samples[-1]["sim_s"] < round((daemon.clock.now_ns() - t0) * 1e-9, 1):
                self.sample(daemon, t0, wall0)  # the end of the run, when it fell between samples
            raise


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--hours", type=float, default=10.0, help="simulated hours of session (default 10)")
    p.add_argument("--sample-s", type=float, default=300.0, help="simulated seconds between samples")
    p.add_argument("--warmup-s", type=float, default=600.0, help="simulated seconds before the growth is measured")
    p.add_argument("--scenario", default="filling-day")
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--entries", action="store_true",
                   help="measure each checkpoint entry's compressed bytes (a second compression of each)")
    p.add_argument("--trace", type=int, default=0, metavar="N",
                   help="tracemalloc on: the N source lines whose Python allocations grew most between the "
                        "first sample after the warm-up and the last (slows the run)")
    p.add_argument("--census", type=int, default=0, metavar="N",
                   help="every sample after the warm-up, walk the daemon's objects: the N owner paths whose numpy "
                        "arrays or container items grew most since the end of the warm-up")
    args = p.parse_args()
    StateEncoder.measure_entries = args.entries
    cfg = load_config(ROOT / "config.toml")
    sim = {"scenario": args.scenario, "truth_history_s": 60.0}
    if args.seed is not None:
        sim["seed"] = args.seed
    cfg = cfg.replace(sim=sim, localization={"record": True}, web={"view3d": False})
    duration_s = args.hours * 3600.0
    wall0 = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="symeter-soak-") as tmp:
        data = Path(tmp)
        probe = Probe(data, args.sample_s, sys.stderr, trace_after_s=args.warmup_s if args.trace else None)
        probe.trace_top = args.trace
        probe.census_top, probe.census_after_s = args.census, args.warmup_s
        signal.signal(signal.SIGTERM, signal.default_int_handler)  # SIGTERM as ^C: stop, report what was run
        try:
            summary = asyncio.run(run_demo(cfg, headless=True, duration_s=duration_s, data_dir=str(data),
                                           observe=probe))
        except KeyboardInterrupt:
            summary = {"stopped_early": True}
        if not probe.samples:
            raise SystemExit("soak: stopped before the first sample")
        final = {"db_mb": round(dir_mb(data, "symeter.sqlite*"), 3), "recording_mb": round(dir_mb(data / "recordings", "*"), 3)}
    wall_s = time.monotonic() - wall0
    smp = probe.samples
    warm = [s for s in smp if s["sim_s"] >= args.warmup_s] or smp[-1:]
    hours = smp[-1]["sim_s"] / 3600.0 if smp else 0.0

    def rounded(x, nd=2):
        return None if x is None else round(x, nd)

    # the steady rate: the second half's slope (packing the same cells again); the first half
    # also pays for the cells seen for the first time, once a silo
    half_s = smp[-1]["sim_s"] / 2 if smp else 0.0
    steady = slope_per_h(smp, "db_mb", half_s)
    mid = min(smp, key=lambda s: abs(s["sim_s"] - half_s)) if smp else None
    one_time = None if steady is None or mid is None else \
        (mid["db_mb"] - smp[0]["db_mb"]) - steady * (mid["sim_s"] - smp[0]["sim_s"]) / 3600.0
    entries = None
    if args.entries and mid is not None and smp[-1]["sim_s"] > mid["sim_s"]:
        dt_h = (smp[-1]["sim_s"] - mid["sim_s"]) / 3600.0
        e0, e1 = mid["entries_mb"], smp[-1]["entries_mb"]
        entries = dict(sorted(((k, round((v - e0.get(k, 0.0)) / dt_h, 2)) for k, v in e1.items()),
                              key=lambda kv: -kv[1]))

    grown = trace_growth(probe.traces, args.trace)["top"] if len(probe.traces) == 2 else None

    out = {
        "scenario": args.scenario,
        "sim_hours": round(hours, 3),
        "wall_hours": round(wall_s / 3600.0, 3),
        "sim_s_per_wall_s": round(smp[-1]["sim_s"] / wall_s, 3),
        "cpu_s_per_sim_s": round(cpu_s() / max(smp[-1]["sim_s"], 1e-9), 3),  # both cores' work, whatever the load
        # a cost that grows with the session's length shows as a steeper second half
        "cpu_s_per_sim_s_second_half": rounded(slope_per_h(smp, "cpu_s", half_s) / 3600.0
                                               if slope_per_h(smp, "cpu_s", half_s) is not None else None, 3),
        "stopped_early": bool(summary.get("stopped_early")),
        "loadavg": [round(x, 2) for x in os.getloadavg()],
        "rss_start_mb": warm[0]["rss_mb"],
        "rss_end_mb": smp[-1]["rss_mb"],
        "rss_peak_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
        "rss_growth_mb_per_h": rounded(slope_per_h(smp, "rss_mb", args.warmup_s)),
        "rss_second_half_mb_per_h": rounded(slope_per_h(smp, "rss_mb", max(half_s, args.warmup_s))),
        "anon_mb_per_h": rounded(slope_per_h(smp, "anon_mb", args.warmup_s)) if "anon_mb" in smp[-1] else None,
        "heap_in_use_mb_per_h": rounded(slope_per_h(smp, "heap_in_use_mb", args.warmup_s))
        if "heap_in_use_mb" in smp[-1] else None,
        "heap_in_use_mb_end": smp[-1].get("heap_in_use_mb"), "heap_free_mb_end": smp[-1].get("heap_free_mb"),
        "census_grown": census_growth(probe.censuses[0][1], probe.censuses[1][1], args.census)
        if len(probe.censuses) == 2 else None,
        "db_mb_per_h": rounded(slope_per_h(smp, "db_mb", half_s)),
        "db_first_half_mb_per_h": rounded(slope_per_h([s for s in smp if s["sim_s"] <= half_s], "db_mb", 0.0)),
        "db_one_time_mb": rounded(one_time),
        "db_10h_day_mb_est": rounded(None if one_time is None or steady is None else one_time + 10 * steady),
        "db_mb_end": final["db_mb"],
        "recording_mb_per_h": rounded(slope_per_h(smp, "recording_mb", 0.0)),
        "checkpoint_ms_p95": rounded(probe.checkpoints.get("ms_p95"), 1),
        "checkpoint_mb_per_h": rounded(slope_per_h(smp, "checkpoint_mb", half_s)),
        "checkpoint_held_mb_end": smp[-1].get("checkpoint_held_mb") if smp else None,
        "checkpoint_entries_mb_per_h": entries,
        "checkpoints": probe.checkpoints.get("written"),
        "queue_drops": summary.get("queue_drops", probe.queue_drops),
        "warmup_s": args.warmup_s,
        "samples": len(smp),
        "traced_mb_per_h": rounded(slope_per_h(smp, "traced_mb", args.warmup_s)) if args.trace else None,
        "traced_top": grown,
        "volume_m3": summary.get("volume_m3"),
        "truth_volume_m3": summary.get("truth_volume_m3"),
        "scans_fused": summary.get("scans_fused"),
        "scans": summary.get("scans"),
    }
    print(json.dumps(out, sort_keys=True))


if __name__ == "__main__":
    main()
