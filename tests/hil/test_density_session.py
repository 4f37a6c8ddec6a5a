"""The density of a packing session against the simulator's truth: 15 min of filling-day with
the field procedure (a full circle on the apron first, so the localizer learns the
accelerometer bias: docs/localization.md, "Tilt settled"), through the whole appliance
headless (bench/compaction.py's run). Issue 7's density_error_pct <= 5.

Why 15 min and not the 150 s of test_compaction_bench.py: the density is loads / mapped volume
gain, and the gain is the difference of two maps; on 150 s (6 t, 7 m3 over ~320 m2) 1 mm of
height bias between them is 4.5 % of the density, so that run measures the maps' millimetres,
not the session's density (docs/compaction.md, "Where the gain's error sits"). Measured on
15 min (36 t, 59.8 m3): 0.58 / 0.73 / 1.97 % after the closing reverse, 2.25 / 1.59 / 1.13 %
mid-packing (seeds 1 / 2 / 3); 30 min: 2.45 / 2.06 / 0.27 % (docs/benchmarks.md)."""

from __future__ import annotations

import asyncio
import importlib.util
from pathlib import Path

import pytest

pytestmark = pytest.mark.hil

BENCH = Path(__file__).resolve().parents[2] / "bench" / "compaction.py"
SESSION_S = 900.0


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    spec = importlib.util.spec_from_file_location("bench_compaction_session", BENCH)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return asyncio.run(mod.run(SESSION_S, "filling-day", 1, data_dir=str(tmp_path_factory.mktemp("dens")),
                               overrides={"sim": {"apron_turn_radius_m": 4.5}}, survey_s=80.0))


@pytest.mark.timeout(1500)  # ~4 min of wall time on one core (the suite's default is 5 min a test)
def test_session_density_from_loads_is_within_5_pct(session):
    assert session["loads_t"] >= 30.0  # six 6 t loads tipped, spread and packed
    assert session["tilt_settled"] is True and session["tilt_settled_mid_packing"] is True
    assert session["density_error_pct"] is not None and session["density_error_pct"] <= 5.0  # issue 7
    assert session["density_error_pct_mid_packing"] is not None and session["density_error_pct_mid_packing"] <= 5.0
    # the screen's own uncertainty covers the error it makes
    assert session["density_std_pct"] is not None and session["density_error_pct"] <= 3.0 * session["density_std_pct"]


@pytest.mark.timeout(60)
def test_session_passes_stay_exact_over_many_traversals(session):
    # over 15 min every cell is crossed dozens of times: a miscount per traversal would add up
    assert session["pass_count_exact_pct"] >= 98.0
    assert session["pass_count_within1_pct"] >= 95.0
