"""The mount gate (issue 17): a failed mount check keeps scans out of the silo map, the
session is marked, the tablet is told which mount and its fix; a check still pending after
``localization.selftest_pending_warn_s`` is a warning. Also ``[sim.true_mounts.NAME]``: the
simulator's sensors sit where the config's ``[sim.true_mounts]`` says, the daemon maps with
``[mounts]``."""

from __future__ import annotations

import json

import numpy as np
import pytest

from symeterd.config import Config, ConfigError, MountConfig, TrueMounts, load_config
from symeterd.messages import Event, Severity
from symeterd.pipeline.mapper import Mapper
from symeterd.pipeline.mount_gate import MountChecks, MountGate, SelftestFeed
from symeterd.sim.scenario import Simulation, true_sensor_config
from tests.unit.test_pipeline_mapper import CFG, MS, pose, scan_of_plane
from tests.unit.test_session import Rig

S = 1_000_000_000


def result(name, state, fix="", title=None, message="") -> dict:
    return {"name": name, "title": title or name, "state": state, "message": message, "fix": fix}


GRAVITY_FAIL = result("gravity", "fail", "set [mounts.imu] roll_deg = 180, pitch_deg = 0", "IMU mount (gravity at rest)",
                      "IMU appears mounted upside down")


# ---------------------------------------------------------------------- the gate


def test_a_failing_check_of_any_source_pauses_until_no_check_fails():
    gate, out = MountGate(pending_warn_s=60.0), []
    gate.update("selftest", [result("gravity", "pending"), result("lever_arm", "pending")], 1 * S, out)
    assert not gate.paused and out == []
    gate.update("lidar_mount", [result("lidar_pitch", "fail", "set [mounts.lidar] pitch_deg = 27", "Lidar mount")], 2 * S, out)
    assert gate.paused
    [ev] = out
    assert (ev.source, ev.kind, ev.severity) == ("mapping", "mapping_paused", Severity.ERROR)
    assert "Mapping paused: Lidar mount — set [mounts.lidar] pitch_deg = 27" in ev.message
    st = gate.status()
    assert st["paused"] and st["checks"] == {"gravity": "pending", "lever_arm": "pending", "lidar_pitch": "fail"}
    assert st["message"].startswith("Mapping paused: Lidar mount — set [mounts.lidar] pitch_deg = 27")
    gate.update("selftest", [GRAVITY_FAIL], 3 * S, out)  # a second failure: still one pause
    assert len(out) == 1 and "IMU mount (gravity at rest) — set [mounts.imu] roll_deg = 180" in gate.status()["message"]
    gate.update("lidar_mount", [result("lidar_pitch", "pass")], 5 * S, out)
    assert gate.paused  # gravity still fails
    gate.update("selftest", [result("gravity", "pass")], 7 * S, out)
    assert not gate.paused and out[-1].kind == "mapping_resumed"
    gate.tick(20 * S, out)
    assert gate.pauses() == [(2 * S, 7 * S)] and gate.paused_s() == pytest.approx(5.0)
    assert gate.paused_s(since_ns=4 * S) == pytest.approx(3.0)
    assert gate.status()["pauses_ns"] == [[2 * S, 7 * S]]


def test_results_of_another_shape_are_ignored():
    gate, out = MountGate(), []
    gate.update("x", [{"name": "a", "state": "broken"}, {"state": "fail"}, {"name": "b", "state": "pass"}], S, out)
    assert not gate.paused and gate.status()["checks"] == {"b": "pass"}


def test_a_check_pending_too_long_is_warned_once_and_cleared_by_its_verdict():
    gate, out = MountGate(pending_warn_s=180.0), []
    gate.update("selftest", [result("lever_arm", "pending", title="Antenna lever arm",
                                    message="Waiting for driving with turns."), result("gravity", "pass")], 10 * S, out)
    gate.tick(189 * S, out)
    assert out == [] and gate.status()["pending_overdue"] == []
    gate.tick(190 * S, out)
    [ev] = out
    assert (ev.kind, ev.severity) == ("mount_check_pending", Severity.WARNING)
    assert "Antenna lever arm" in ev.message and "turns" in ev.message and "180 s" in ev.message
    assert [c["name"] for c in gate.status()["pending_overdue"]] == ["lever_arm"]
    assert not gate.paused  # unverified is a warning, not a pause
    gate.tick(400 * S, out)
    assert len(out) == 1 and not gate.holding  # no start-up hold asked of this gate
    gate.update("selftest", [result("lever_arm", "pass")], 401 * S, out)
    assert gate.status()["pending_overdue"] == []


def test_the_selftest_feed_sends_the_results_first_and_when_a_verdict_changes():
    results = [result("gravity", "pending")]
    feed = SelftestFeed(lambda: results)
    msg = type("M", (), {"t_ns": 5})()
    first = feed.poll(msg, [])
    assert isinstance(first, MountChecks) and first.source == "selftest" and first.results[0]["state"] == "pending"
    assert feed.poll(msg, []) is None  # nothing happened
    results[0] = GRAVITY_FAIL
    assert feed.poll(msg, [Event(5, "localization", "x", Severity.INFO, "", {})]) is None  # not a self-test's event
    got = feed.poll(msg, [Event(5, "selftest", "gravity_failed", Severity.ERROR, "", {})])
    assert got.results[0]["state"] == "fail" and got.t_ns == 5


# ---------------------------------------------------------------------- the mapper


def test_the_mapper_fuses_no_scan_while_a_mount_check_fails():
    m = Mapper(CFG)
    for k in range(5):
        m.update(pose(k * 10 * MS))
    m.update(scan_of_plane(10 * MS, pose(0)))
    m.flush()
    assert m.counters["scans_fused"] == 1
    before = m.snapshot()
    out = m.update(MountChecks(45 * MS, "selftest", (GRAVITY_FAIL,)))
    assert [e.kind for e in out] == ["mapping_paused"]
    for k in range(5, 10):
        m.update(pose(k * 10 * MS))
    m.update(scan_of_plane(60 * MS, pose(0), z0=7.8))  # what a wrong mount puts in the map
    m.flush()
    after = m.snapshot()
    assert m.counters["scans_fused"] == 1 and m.counters["scans_paused"] == 1
    assert m.gate.status()["scans_paused"] == 1
    np.testing.assert_array_equal(after.height_m, before.height_m)
    assert after.volume.volume_m3 == before.volume.volume_m3
    m.update(MountChecks(95 * MS, "selftest", (result("gravity", "pass"),)))
    for k in range(10, 15):
        m.update(pose(k * 10 * MS))
    m.update(scan_of_plane(110 * MS, pose(0)))
    m.flush()
    assert m.counters["scans_fused"] == 2


def feed_scans(m: Mapper, k0: int, k1: int, z0: float = 0.8) -> None:
    for k in range(k0, k1):
        m.update(pose(k * 10 * MS))
        if k % 2 == 0 and k > k0:
            m.update(scan_of_plane((k - 1) * 10 * MS, pose(0), z0=z0))
    m.flush()


def test_scans_wait_for_the_start_up_check_and_are_fused_once_it_passes():
    m = Mapper(CFG)
    m.update(MountChecks(0, "selftest", (result("gravity", "pending"), result("lever_arm", "pending"))))
    assert m.gate.holding and not m.gate.paused
    feed_scans(m, 0, 12)
    assert m.counters["scans_fused"] == 0 and not np.isfinite(m.snapshot().height_m).any()
    m.update(MountChecks(115 * MS, "selftest", (result("gravity", "pass"), result("lever_arm", "pending"))))
    assert not m.gate.holding  # the lever arm waits for turns: no hold on it
    assert m.counters["scans_fused"] == 5 and m.counters["scans_paused"] == 0
    seen = np.isfinite(m.snapshot().height_m)
    np.testing.assert_allclose(m.snapshot().height_m[seen], 0.8, atol=1e-4)


def test_scans_wait_for_the_heading_too_and_a_turned_imu_leaves_no_cell():
    m = Mapper(CFG)
    m.update(MountChecks(0, "selftest", (result("gravity", "pass"), result("heading", "pending"))))
    assert m.gate.holding  # gravity passed: the heading still decides
    feed_scans(m, 0, 12, z0=7.8)
    m.update(MountChecks(115 * MS, "selftest", (result("heading", "fail", "set [mounts.imu] yaw_deg = 90"),)))
    assert m.counters["scans_fused"] == 0 and m.counters["scans_paused"] == 5
    assert not np.isfinite(m.snapshot().height_m).any()


def test_a_declination_passes_the_heading_but_its_held_scans_are_dropped_and_the_tablet_told():
    from symeterd.pipeline.mount_gate import gate_alerts

    m = Mapper(CFG)
    m.update(MountChecks(0, "selftest", (result("gravity", "pass"), result("heading", "pending"))))
    feed_scans(m, 0, 12, z0=7.8)  # placed with the first (magnetic) heading, off by the declination
    decl = {**result("heading", "pass", "set [imu] magnetic_declination_deg = -9.0", "IMU heading vs GNSS course",
                     "the magnetic declination is -9.0° off"), "discard_held": True}
    out = m.update(MountChecks(115 * MS, "selftest", (decl,)))
    assert not m.gate.paused and not m.gate.holding and "mapping_paused" not in [e.kind for e in out]
    assert m.counters["scans_fused"] == 0 and m.counters["scans_held_dropped"] == 5
    feed_scans(m, 12, 24)  # the GNSS course has taken over the heading: mapped
    assert m.counters["scans_fused"] == 5
    [a] = [a for a in gate_alerts(m.gate.status()) if a["kind"] == "mount_advice_heading"]
    assert a["severity"] == "warning" and "magnetic_declination_deg = -9.0" in a["message"]


def test_held_scans_of_a_failed_start_up_check_never_reach_the_map(monkeypatch):
    import symeterd.pipeline.mount_gate as gate_module  # the hold buffer lives with the gate

    monkeypatch.setattr(gate_module, "HOLD_MAX_SCANS", 3)
    m = Mapper(CFG)
    m.update(MountChecks(0, "selftest", (result("gravity", "pending"),)))
    feed_scans(m, 0, 12, z0=7.8)  # 5 scans: the 2 oldest dropped from the hold, counted
    assert m.counters["scans_held_dropped"] == 2 and m.gate.status()["scans_held_dropped"] == 2
    out = m.update(MountChecks(115 * MS, "selftest", (GRAVITY_FAIL,)))
    assert [e.kind for e in out] == ["mapping_paused"]
    assert m.counters["scans_fused"] == 0 and m.counters["scans_paused"] == 3
    assert not np.isfinite(m.snapshot().height_m).any()


def test_without_the_hold_scans_are_fused_while_the_check_waits():
    m = Mapper(CFG.replace(mapping={"hold_scans_until_checked": False}))
    m.update(MountChecks(0, "selftest", (result("gravity", "pending"),)))
    feed_scans(m, 0, 12)
    assert not m.gate.holding and m.counters["scans_fused"] == 5


# ---------------------------------------------------------------------- the session


async def test_a_paused_session_is_marked_alerted_and_gives_the_model_no_sample(tmp_path):
    gate = MountGate()
    rig = Rig(tmp_path)
    rig.session._mount_gate = gate.status
    await rig.session.open(rig.store)
    t0 = rig.clock.now_ns()
    rig.clock.advance_to(t0 + 10 * S)
    gate.update("selftest", [GRAVITY_FAIL], t0 + 5 * S, [])
    alerts = rig.session.alert_status(None)  # no session yet: the installer sees it
    [a] = [a for a in alerts if a["kind"] == "mapping_paused"]
    assert a["severity"] == "error"
    assert a["message"].startswith("Mapping paused: IMU mount (gravity at rest) — set [mounts.imu] roll_deg = 180")
    assert "alert_mapping_paused" in rig.kinds("mapping")
    gate.update("selftest", [result("lever_arm", "pending", title="Antenna lever arm", message="Waiting for turns.")],
                t0 + 5 * S, [])
    gate.tick(t0 + 200 * S, [])  # overdue (the gate's own clock: the data's time)
    [w] = [a for a in rig.session.alert_status(None) if a["kind"] == "mount_unverified_lever_arm"]
    assert w["severity"] == "warning" and w["message"] == "Mount not verified: Antenna lever arm. Waiting for turns."
    assert "alert_mount_unverified_lever_arm" in rig.kinds("mapping")
    sid = (await rig.session.start())["session_id"]
    rig.publish({"volume_gain_m3": 20.0, "packing_s": 600.0, "mean_layer_thickness_m": 0.15})
    await rig.session.add_load(14_000.0)
    rig.clock.advance_to(t0 + 70 * S)
    gate.tick(t0 + 70 * S, [])
    await rig.session.stop()
    row = rig.store.db["session_results"].get(sid)
    stored = json.loads(row["figures_json"])
    assert stored["session"]["mapping_paused_s"] == pytest.approx(60.0)
    assert stored["session"]["mapping_pauses_ns"] == [[t0 + 10 * S, None]]
    assert stored["bulk_density_kg_m3"] and row["dm_density_kg_m3"] is None and row["packing_factor"] is None
    assert rig.store.calibration_samples() == []


async def test_a_session_never_paused_keeps_its_density_for_the_model(tmp_path):
    gate = MountGate()
    rig = Rig(tmp_path)
    rig.session._mount_gate = gate.status
    await rig.session.open(rig.store)
    gate.update("selftest", [result("gravity", "pass")], S, [])
    sid = (await rig.session.start())["session_id"]
    rig.publish({"volume_gain_m3": 20.0, "packing_s": 600.0, "mean_layer_thickness_m": 0.15})
    await rig.session.add_load(14_000.0)
    rig.clock.advance_to(60 * S)
    assert not [a for a in rig.session.alert_status(None) if a["kind"] == "mapping_paused"]
    await rig.session.stop()
    row = rig.store.db["session_results"].get(sid)
    assert row["dm_density_kg_m3"] is not None
    assert json.loads(row["figures_json"])["session"]["mapping_paused_s"] == 0.0


# ---------------------------------------------------------------------- [sim.true_mounts]


def test_true_mounts_default_to_the_configured_ones():
    cfg = Config()
    assert cfg.true_mounts() == cfg.mounts
    assert true_sensor_config(cfg).mounts == cfg.mounts


def test_true_mounts_from_a_file_override_only_the_keys_given(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text("[mounts.imu]\nz_m = 1.5\n[sim.true_mounts.imu]\nroll_deg = 180\n"
                    "[sim.true_mounts.lidar]\npitch_deg = 27.0\nz_m = 3.3\n[sim]\ndeclination_error_deg = 10\n")
    cfg = load_config(path)
    tm = cfg.true_mounts()
    assert tm.imu == MountConfig(x_m=1.0, z_m=1.5, roll_deg=180.0)  # z_m from [mounts.imu]
    assert tm.lidar == MountConfig(x_m=1.6, z_m=3.3, pitch_deg=27.0) and tm.gnss == cfg.mounts.gnss
    assert cfg.mounts.imu.roll_deg == 0.0 and cfg.mounts.lidar.pitch_deg == 30.0  # the daemon's are unchanged
    moved = cfg.replace(mounts={"imu": MountConfig(x_m=0.5, z_m=1.0)})  # a later [mounts] keeps the true error
    assert moved.true_mounts().imu == MountConfig(x_m=0.5, z_m=1.0, roll_deg=180.0)
    sim = Simulation(cfg, t0_ns=0)
    np.testing.assert_allclose(sim.imu.R_m, tm.imu.rotation(), atol=1e-12)
    np.testing.assert_allclose(sim.lidar.R_m, tm.lidar.rotation(), atol=1e-12)
    np.testing.assert_allclose(sim.lidar.r_m, [1.6, 0.0, 3.3])
    assert sim.imu.decl_rad == pytest.approx(np.radians(10.0))
    assert sim.cfg.mounts == cfg.mounts


def test_true_mounts_built_in_code():
    cfg = Config().replace(sim={"true_mounts": TrueMounts.of(gnss={"x_m": 0.4})})
    assert cfg.true_mounts().gnss.x_m == 0.4 and cfg.mounts.gnss.x_m == 1.0


@pytest.mark.parametrize("toml, key, found, expected", [
    ("[sim.true_mounts.imu]\nroll_deg = 400\n", "sim.true_mounts.imu.roll_deg", "400", "a number from -180 to 180"),
    ("[sim.true_mounts.imu]\nrol_deg = 4\n", "sim.true_mounts.imu.rol_deg", "an unknown key",
     "one of the keys of [mounts.imu]: x_m, y_m, z_m, roll_deg, pitch_deg, yaw_deg"),
    ("[sim.true_mounts.camera]\nx_m = 1\n", "sim.true_mounts.camera", "an unknown sensor", "one of: lidar, imu, gnss, lidar2"),
    ("[sim]\ntrue_mounts = 3\n", "sim.true_mounts", "3 (int)", "tables [sim.true_mounts.NAME]"),
    ("[sim.true_mounts]\nimu = 'up'\n", "sim.true_mounts.imu", "'up' (str)", "a table [sim.true_mounts.imu]"),
    ("[sim.true_mounts.imu]\nx_m = 'front'\n", "sim.true_mounts.imu.x_m", "'front' (str)", "a number from -20 to 20"),
])
def test_true_mount_errors_name_the_file_key_and_expected(tmp_path, toml, key, found, expected):
    path = tmp_path / "bad.toml"
    path.write_text(toml)
    with pytest.raises(ConfigError) as err:
        load_config(path)
    e = err.value
    assert e.file == str(path) and e.key == key and found in e.found and expected in e.expected
    assert str(path) in str(e) and key in str(e)


def test_a_run_that_ends_while_the_heading_decides_keeps_its_scans_unless_a_check_failed():
    m = Mapper(CFG)
    m.update(MountChecks(0, "selftest", (result("gravity", "pass"), result("heading", "pending"))))
    feed_scans(m, 0, 12)
    assert m.counters["scans_fused"] == 0
    out = m.end_of_data()  # a short run: the tractor never drove straight
    assert m.counters["scans_fused"] == 5 and m.counters["scans_held_fused_unverified"] == 5
    assert [e.kind for e in out] == ["scans_fused_unverified"] and "5 held scans" in out[0].message
    m = Mapper(CFG)
    m.update(MountChecks(0, "selftest", (result("gravity", "pass"), result("heading", "pending"))))
    feed_scans(m, 0, 12, z0=7.8)
    m.update(MountChecks(115 * MS, "selftest", (result("lever_arm", "fail", "set [mounts.gnss] x_m = 1.9"),)))
    assert m.end_of_data() == [] and m.counters["scans_fused"] == 0  # a failed check: nothing reaches the map


def test_a_heading_that_never_decides_stops_holding_after_its_time_and_says_so():
    gate, out = MountGate(hold=("gravity", "heading"), hold_max_s=120.0), []
    gate.update("selftest", [result("gravity", "pass"), result("heading", "pending", title="IMU heading vs GNSS course")],
                1 * S, out)
    assert gate.holding
    gate.tick(100 * S, out)
    assert gate.holding and out == []
    gate.tick(121 * S, out)  # the tractor never drove straight: mapping goes on, unverified
    assert not gate.holding and [e.kind for e in out] == ["mapping_hold_ended"]
    assert "IMU heading vs GNSS course" in out[0].message and not gate.paused


def test_only_the_scans_held_before_the_course_set_the_heading_are_dropped():
    m = Mapper(CFG)
    m.update(MountChecks(0, "selftest", (result("gravity", "pass"), result("heading", "pending"))))
    feed_scans(m, 0, 12)  # scans at 10, 30, 50, 70, 90 ms
    off = {**result("heading", "pass", "", "IMU heading vs GNSS course", "8° off"), "discard_held": True,
           "held_trusted_since_ns": 60 * MS}
    m.update(MountChecks(115 * MS, "selftest", (off,)))
    assert m.counters["scans_held_dropped"] == 3 and m.counters["scans_fused"] == 2
