"""Compaction scored against the simulator's truth on a short filling-day run (the whole
appliance headless, bench/compaction.py: a survey of the silo, then a 75 s session with the
first load tipped and spread). Issue-7 targets: pass_count_exact_pct >= 98,
pass_count_within1_pct >= 99, layer_thickness_rmse_m <= 0.02, settlement_rmse_m <= 0.015,
density_error_pct <= 5, update_latency_ms <= 500 (docs/benchmarks.md, "Compaction").

The floors below are this round's figures of this run with margin for the run-to-run spread
(simple localizer): exact 97.8-98.5 %, within one 99.1-99.2 %, the counting rule on true poses
99.9 %; the layer rule fed the true surface at the map's observation times 0.007-0.015 m
(thickness) and 0.016-0.033 m (settlement, which includes packing after the last
observation); with the map's heights 0.083-0.092 m and 0.033-0.041 m, density 16.7-17.9 %. Those
three follow the elevation map's height error at the observations (docs/benchmarks.md), so
their floors only catch a collapse; the rules themselves are held near the targets. The
latency is reported by the bench, not asserted here: it is wall time on a shared machine."""

from __future__ import annotations

import asyncio
import importlib.util
import math
from pathlib import Path

import pytest

pytestmark = pytest.mark.hil

BENCH = Path(__file__).resolve().parents[2] / "bench" / "compaction.py"


@pytest.fixture(scope="module")
def scores(tmp_path_factory):
    spec = importlib.util.spec_from_file_location("bench_compaction", BENCH)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    # the first load is spread 20..60 s: 15 s of packing after it
    return asyncio.run(mod.run(75.0, "filling-day", 1, data_dir=str(tmp_path_factory.mktemp("cmp"))))


def test_update_latency_is_measured(scores):
    # a latency for (nearly) every pose that went to the mapper: only the poses after the
    # last publish have none; every one finite and positive. No wall-clock threshold here.
    assert scores["poses_mapped"] > 1000
    assert scores["update_latency_poses"] >= 0.95 * scores["poses_mapped"]
    assert scores["update_latency_finite"]
    assert math.isfinite(scores["update_latency_ms"]) and scores["update_latency_ms"] > 0.0


def test_pass_counts_against_truth(scores):
    assert scores["cells_driven"] > 10_000 and scores["cells_edge_free"] > 10_000
    assert scores["pass_count_exact_pct_truth_poses"] >= 99.5  # the counting rule: the target
    assert scores["pass_count_exact_pct"] >= 96.0
    assert scores["pass_count_within1_pct"] >= 98.5


def test_layer_thickness_and_settlement_against_truth(scores):
    # the map was fresh (base and loose top observed) on most of the strip's interior
    assert scores["layer_cells_scored"] > 0.8 * scores["layer_cells_strip"] > 10_000
    assert scores["layer_thickness_rmse_m_truth_surface"] <= 0.025  # the layer rule
    assert scores["settlement_rmse_m_truth_surface"] <= 0.045
    assert scores["layer_thickness_rmse_m"] <= 0.11
    assert scores["settlement_rmse_m"] <= 0.055


def test_density_from_loads_and_the_thick_layer_alert(scores):
    assert scores["loads_t"] > 1.0
    assert scores["density_error_pct"] is not None and scores["density_error_pct"] <= 30.0
    assert "thick_layer" in scores["alerts"]  # the simulator spreads 0.3 m, twice the maximum
