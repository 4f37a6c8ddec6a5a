"""bench/compaction.py runs the scenario's lidars in the daemon, not only in the simulator."""

from __future__ import annotations

import importlib.util
from pathlib import Path

BENCH = Path(__file__).resolve().parents[2] / "bench" / "compaction.py"


def _bench():
    spec = importlib.util.spec_from_file_location("bench_compaction_cfg", BENCH)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_two_lidars_fits_the_second_lidar_for_the_daemon():
    mod = _bench()
    cfg, names = mod.bench_config("two-lidars", 1)
    assert names == ["lidar", "lidar2"] and cfg.lidar2.enabled
    assert cfg.sim.scenario == "two-lidars" and cfg.sim.seed == 1
    cfg1, names1 = mod.bench_config("filling-day", 3)
    assert names1 == ["lidar"] and not cfg1.lidar2.enabled and cfg1.sim.seed == 3
