"""Every named scenario end to end through the daemon (`run_demo`, headless, virtual clock):
real drivers against the fake devices, scored against the simulator's truth file."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from symeterd.config import Config
from symeterd.sim.demo import run_demo
from symeterd.sim.truth import load_truth

pytestmark = pytest.mark.hil

DURATION = {"empty-silo-survey": 12.0, "filling-day": 12.0, "rtk-dropout": 24.0, "steep-heap": 12.0, "two-lidars": 10.0}


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    out = {}
    for name, seconds in DURATION.items():
        data = tmp_path_factory.mktemp(name)
        cfg = Config().replace(sim={"scenario": name})
        out[name] = asyncio.run(run_demo(cfg, headless=True, duration_s=seconds, data_dir=str(data)))
    return out


@pytest.mark.parametrize("name", list(DURATION))
def test_scenario_runs_through_the_daemon_and_writes_its_truth(runs, name):
    s = runs[name]
    seconds = DURATION[name]
    assert s["scenario"] == name and s["queue_drops"] == 0
    for lidar in s["lidars"]:
        assert s["scans_by_lidar"][lidar] == pytest.approx(40 * seconds, rel=0.03)
    assert s["imu_samples"] == pytest.approx(100 * seconds, rel=0.03)
    truth = load_truth(s["truth"])
    assert truth.info["scenario"] == name
    h = truth.pose_history()
    assert len(h["t_ns"]) >= 100 * seconds and np.all(np.diff(h["t_ns"]) == 10_000_000)
    assert truth.volume_m3() == pytest.approx(s["truth_volume_m3"], abs=1e-3)
    assert truth.passes.shape == truth.final_surface_z.shape


def test_empty_silo_survey_measures_no_heap(runs):
    s = runs["empty-silo-survey"]
    assert s["truth_volume_m3"] == 0.0
    assert s["scans_fused"] >= 0.9 * s["scans"]
    assert s["cells_observed"] > 3000
    c = Config().silo
    # an empty silo reads (near) empty: within 3 % of its capacity after one partial survey
    assert abs(s["volume_m3"]) < 0.03 * c.length_m * c.width_m * c.wall_height_m


def test_filling_day_mass_is_the_heap_plus_the_load_tipped(runs):
    s = runs["filling-day"]
    truth = load_truth(s["truth"])
    series = truth.series()
    dump = [e for e in truth.layer_history() if e["kind"] == "dump"]
    assert len(dump) == 1  # tipped at 5 s, the tractor still standing on the apron
    assert series["mass_kg"][-1] - series["mass_kg"][0] == pytest.approx(dump[0]["mass_kg"], rel=1e-9)
    assert s["scans_fused"] >= 0.9 * s["scans"]
    assert 0.0 < s["volume_m3"] <= 1.1 * s["truth_volume_m3"]


def test_rtk_dropout_degrades_fixed_float_single_and_corrections_flowed(runs):
    s = runs["rtk-dropout"]
    assert s["rtcm_frames"] > 0  # the real capture went caster -> NtripClient -> RtcmRelay -> receiver
    seen = {int(q) for q in s["gnss_quality_counts"]}
    assert {4, 5, 1} <= seen  # on the wire, as the daemon received it
    truth = load_truth(s["truth"])
    assert {1, 4, 5} <= truth.fix_qualities()
    kinds = {e["kind"] for e in truth.events()}
    assert {"outage_start", "outage_end", "gnss_fix"} <= kinds


def test_steep_heap_is_mapped_without_overshoot(runs):
    s = runs["steep-heap"]
    assert s["scans_fused"] >= 0.9 * s["scans"]
    assert 0.0 < s["volume_m3"] <= 1.1 * s["truth_volume_m3"]


def test_two_lidars_are_both_fused(runs):
    s = runs["two-lidars"]
    assert s["lidars"] == ["lidar", "lidar2"]
    n1, n2 = s["scans_by_lidar"]["lidar"], s["scans_by_lidar"]["lidar2"]
    assert n1 == pytest.approx(n2, rel=0.03)
    assert s["scans"] == n1 + n2
    assert s["scans_fused"] >= 0.9 * s["scans"]  # both streams reach the map
