"""Compaction scored against the simulator's truth on a short filling-day run (the whole
appliance headless, bench/compaction.py). Issue-7 targets: pass_count_exact_pct >= 98,
pass_count_within1_pct >= 99, layer_thickness_rmse_m <= 0.02, settlement_rmse_m <= 0.015,
density_error_pct <= 5, update_latency_ms <= 500. Only the latency target is met today
(docs/benchmarks.md, "Compaction"); the other bounds below are the regression floors of the
current pipeline, to be tightened to the targets as the accuracy work lands."""

from __future__ import annotations

import asyncio
import importlib.util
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


def test_update_latency_meets_the_target(scores):
    assert scores["update_latency_ms"] is not None and scores["update_latency_ms"] <= 500.0


def test_pass_counts_against_truth(scores):
    assert scores["cells_driven"] > 10_000
    assert scores["pass_count_exact_pct"] >= 50.0
    assert scores["pass_count_within1_pct"] >= 85.0


def test_layer_thickness_and_settlement_against_truth(scores):
    assert scores["layer_cells_scored"] > 1000
    assert scores["layer_thickness_rmse_m"] <= 0.15
    assert scores["settlement_rmse_m"] <= 0.15


def test_density_from_loads_and_the_thick_layer_alert(scores):
    assert scores["loads_t"] > 1.0
    assert scores["density_error_pct"] is not None and scores["density_error_pct"] <= 90.0
    assert "thick_layer" in scores["alerts"]  # the simulator spreads 0.3 m, twice the maximum
