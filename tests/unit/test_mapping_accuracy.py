"""Mapping accuracy against the simulator's truth on a short scenario (bench/mapping.py's
harness): heights, bias, the volume on the observed footprint, and the response to a new layer
and to a settlement. Regressions fail."""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path

import pytest

_spec = importlib.util.spec_from_file_location("bench_mapping", Path(__file__).resolve().parents[2] / "bench" / "mapping.py")
bench = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bench)


@pytest.fixture(scope="module")
def figures():
    out, _ = bench.accuracy(static_s=20.0, change_s=10.0, seed=1)
    return out


def test_heights_on_the_observed_static_heap(figures):
    assert figures["height_rmse_m"] <= 0.025
    assert abs(figures["height_bias_m"]) <= 0.005


def test_a_new_layer_and_a_settlement_are_followed(figures):
    assert figures["layer_response_s"] <= 2.0 and figures["layer_learnt_fraction"] >= 0.9
    assert figures["drop_response_s"] <= 3.0 and figures["drop_learnt_fraction"] >= 0.8
    assert math.isfinite(figures["layer_response_p90_s"])


def test_volume_std_is_not_the_independent_sum_alone(figures):
    assert figures["volume_std_m3"] > 10 * figures["volume_std_independent_m3"]


def test_volume_on_the_observed_footprint_and_the_unobserved_rest(figures):
    """The map's volume on the cells it observed matches the truth on those cells; the whole
    silo misses exactly the truth standing on the area reported as unobserved (never filled)."""
    assert abs(figures["volume_error_pct"]) <= 0.5
    assert figures["unobserved_area_m2"] > 0 and figures["truth_volume_unobserved_m3"] > 0
    missing = figures["truth_volume_m3"] - figures["volume_m3"]
    assert missing == pytest.approx(figures["truth_volume_unobserved_m3"], abs=0.005 * figures["truth_volume_m3"])
