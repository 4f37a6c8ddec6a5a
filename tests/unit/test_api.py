"""Dashboard API: routes, map encoding, WebSocket pushes, errors as JSON.

The app runs on a real uvicorn on 127.0.0.1 (tests/live_server.py); requests go over TCP
with httpx and the websockets client. ``SiloState`` below is a small, complete
DashboardState built from real MapSnapshot objects (test scaffolding for the daemon's side
of the protocol, not a device mock).
"""

from __future__ import annotations

import base64
import dataclasses
import math

import numpy as np
import pytest
from symeterd.api import DashboardState, encode_map, sensor_level
from symeterd.config import SiloConfig
from symeterd.geo import SiloGrid, euler_to_quat
from symeterd.map_wire import MapView
from symeterd.messages import Event, FixType, MapSnapshot, Pose, Severity, VolumeEstimate
from symeterd.session import SessionError
from symeterd.status import event_status, pose_status, volume_status
from tests.live_server import live_client


def make_grid(**kw) -> SiloGrid:
    return SiloGrid.from_config(SiloConfig(**{"length_m": 20.0, "width_m": 8.0, "cell_m": 0.25, **kw}))


def make_pose(grid: SiloGrid, u: float, v: float, heading_deg: float) -> Pose:
    """A pose at silo (u, v) with a compass heading, expressed in site ENU like the ESKF's."""
    en = grid.silo_to_site(np.array([u, v]))
    yaw = math.radians(90.0 - heading_deg)
    return Pose(t_ns=0, position_m=np.array([en[0], en[1], 1.2]), quat_wxyz=euler_to_quat(0.0, 0.0, yaw),
                velocity_mps=np.zeros(3), pos_std_m=np.full(3, 0.02), att_std_rad=np.full(3, 0.01),
                fix=FixType.RTK_FIXED)


def make_snapshot(grid: SiloGrid, seq: int, observed_up_to_u: float, pose: Pose | None = None) -> MapSnapshot:
    U, V = grid.cell_centres()
    height = (grid.floor_z(U) + 1.5 + 0.3 * np.sin(U / 3.0)).astype(np.float32)
    seen = U < observed_up_to_u
    height[~seen] = np.nan
    passes = np.clip((6.0 - np.abs(V)) // 1.2, 0, 9).astype(np.int16) * seen
    inside = grid.inside_mask()
    observed_area = float((seen & inside).sum()) * grid.cell_area_m2
    footprint = float(inside.sum()) * grid.cell_area_m2
    vol = VolumeEstimate(volume_m3=1.5 * observed_area, std_m3=0.8, observed_area_m2=observed_area,
                         unobserved_area_m2=footprint - observed_area, footprint_area_m2=footprint)
    return MapSnapshot(t_ns=seq * 250_000_000, seq=seq, grid=grid,
                       layers=dict(height_m=height, variance_m2=np.full(height.shape, 1e-4, np.float32),
                                   count=seen.astype(np.int32) * 5, passes=passes.astype(np.int16),
                                   last_seen_ns=seen.astype(np.int64)), volume=vol, pose=pose,
                       scans=seq * 10, points=seq * 10_000)


class SiloState:
    """A DashboardState over a fixed silo; tests advance the map and flip failures."""

    def __init__(self):
        self.grid = make_grid()
        self.snapshot: MapSnapshot | None = None
        self.session: dict | None = None
        self.starts = 0
        self.stops = 0
        self.fail_status = False
        self.gnss_fix = "RTK fixed"
        self.storage: dict | None = None  # the daemon's storage state (storage.StorageGuard.status)

    def publish(self, seq: int, upto_u: float = 10.0) -> MapSnapshot:
        self.snapshot = make_snapshot(self.grid, seq, upto_u, make_pose(self.grid, upto_u, 0.5, 90.0))
        return self.snapshot

    def status(self) -> dict:
        if self.fail_status:
            raise RuntimeError("pipeline worker died")
        sensor = {"ok": True, "state": "streaming", "rate_hz": 40.0, "detail": "streaming"}
        snap = self.snapshot
        return {
            "silo": {"name": "Silo Nord"},
            "session": self.session,
            "sensors": {"lidar": dict(sensor), "imu": dict(sensor, rate_hz=100.0),
                        "gnss": dict(sensor, rate_hz=10.0, fix=self.gnss_fix)},
            "pose": pose_status(snap.pose, self.grid) if snap and snap.pose else None,
            "volume": volume_status(snap.volume, 700.0) if snap else None,
            "queues": {"scans": {"dropped": 0, "depth": 1}},
            "events": [event_status(Event(0, "gnss", "fix_change", Severity.INFO, "RTK fixed."), "2025-09-01T08:00:00Z")],
            "view3d_url": ":8081/",
            **({"storage": self.storage} if self.storage is not None else {}),
        }

    def map_snapshot(self) -> MapSnapshot | None:
        return self.snapshot

    async def start_session(self) -> dict:
        if self.session and self.session["running"]:
            raise SessionError("A session is already running.")
        self.starts += 1
        self.session = {"id": self.starts, "started_utc": "2025-09-01T08:00:00Z", "running": True}
        return self.session

    async def stop_session(self) -> dict:
        if not (self.session and self.session["running"]):
            raise SessionError("No session is running.")
        self.stops += 1
        self.session = dict(self.session, running=False)
        return self.session


@pytest.fixture
def state() -> SiloState:
    return SiloState()


@pytest.fixture
def client(state):
    with live_client(state, ws_hz=20.0, map_hz=20.0) as c:
        yield c


def decode(encoded: dict) -> tuple[np.ndarray, np.ndarray]:
    """The decoder the dashboard implements, in numpy: heights in m (NaN unobserved), passes."""
    g = encoded["geometry"]
    raw = np.frombuffer(base64.b64decode(encoded["height"]["data"]), dtype="<u2").reshape(g["nu"], g["nv"])
    h = np.where(raw == encoded["height"]["nan"], np.nan, encoded["height"]["ref_m"] + raw / 1000.0)
    p = np.frombuffer(base64.b64decode(encoded["passes"]["data"]), dtype=np.uint8).reshape(g["nu"], g["nv"])
    return h, p


def test_state_class_satisfies_protocol(state):
    assert isinstance(state, DashboardState)


def test_index_and_static_assets(client):
    r = client.get("/")
    assert r.status_code == 200 and "text/html" in r.headers["content-type"]
    assert 'data-testid="session-button"' in r.text
    for asset in ("/static/app.js", "/static/style.css"):
        assert client.get(asset).status_code == 200
    # offline appliance: nothing may be fetched from another host
    for page in (r.text, client.get("/static/app.js").text, client.get("/static/style.css").text):
        assert "http://" not in page and "https://" not in page and "//cdn" not in page


def test_status_adds_badge_levels(client, state):
    body = client.get("/api/status").json()
    assert body["silo"]["name"] == "Silo Nord"
    assert {n: s["level"] for n, s in body["sensors"].items()} == {"lidar": "ok", "imu": "ok", "gnss": "ok"}
    state.gnss_fix = "RTK float"
    assert client.get("/api/status").json()["sensors"]["gnss"]["level"] == "warn"


def test_sensor_level_rules():
    assert sensor_level("lidar", {"ok": False, "state": "reconnecting"}) == "warn"
    assert sensor_level("lidar", {"ok": False, "state": "disconnected"}) == "error"
    # a device being opened or in its handshake is coming up (amber), not a fault (red)
    for state in ("opening", "handshake", "connecting", "configuring", "starting", "waiting"):
        assert sensor_level("imu", {"ok": False, "state": state}) == "warn", state
    assert sensor_level("imu", {"ok": False, "state": "missing"}) == "error"
    assert sensor_level("gnss", {"ok": True, "state": "streaming", "fix": "no fix"}) == "error"
    assert sensor_level("imu", {"ok": True, "level": "warn"}) == "warn"


def test_status_error_is_json(client, state):
    state.fail_status = True
    r = client.get("/api/status")
    assert r.status_code == 500
    assert r.json()["ok"] is False and "pipeline worker died" in r.json()["error"]
    assert client.get("/api/health").status_code == 503
    state.fail_status = False
    assert client.get("/api/health").json() == {"ok": True}


def test_health_reports_the_storage_state(client, state):
    state.storage = {"state": "ok", "reason": "", "free_mb": 5000.0, "min_free_mb": 100.0, "kept_records": 0}
    assert client.get("/api/health").json() == {"ok": True, "storage": state.storage}
    state.storage = {"state": "full", "reason": "database or disk is full", "free_mb": 0.0, "min_free_mb": 100.0,
                     "kept_records": 3}
    r = client.get("/api/health")
    assert r.status_code == 200 and r.json() == {"ok": False, "storage": state.storage}


def test_map_missing_then_encoded(client, state):
    r = client.get("/api/map")
    assert r.status_code == 404 and "no map yet" in r.json()["error"]
    snap = state.publish(seq=3, upto_u=7.0)
    body = client.get("/api/map").json()
    g = body["geometry"]
    assert (g["nu"], g["nv"], g["cell_m"], g["decimation"]) == (snap.grid.nu, snap.grid.nv, 0.25, 1)
    assert body["seq"] == 3 and body["pose"]["fix"] == "RTK fixed"
    h, p = decode(body)
    seen = np.isfinite(snap.height_m)
    assert np.array_equal(np.isfinite(h), seen)
    assert np.nanmax(np.abs(h - snap.height_m)) <= 0.0005 + 1e-9  # 1 mm quantisation
    assert np.array_equal(p, snap.passes.astype(np.uint8))


def test_large_grid_is_decimated_conservatively():
    grid = make_grid(length_m=120.0, width_m=30.0, cell_m=0.05)
    snap = make_snapshot(grid, 1, 60.0)
    passes = snap.passes.copy()
    passes[100, 300] = 0  # one unpacked cell among packed ones must survive the reduction
    snap = snap.with_layers(passes=passes)
    body = encode_map(snap, max_cells=120_000)
    g = body["geometry"]
    k = g["decimation"]
    assert k > 1 and g["nu"] * g["nv"] <= 120_000 and g["cell_m"] == pytest.approx(0.05 * k)
    h, p = decode(body)
    assert p[100 // k, 300 // k] == 0
    assert np.isfinite(h[: int(50 / g["cell_m"])]).all() and np.isnan(h[-1]).all()


def test_pose_status_heading_and_silo_position():
    grid = make_grid(axis_azimuth_deg=30.0)
    s = pose_status(make_pose(grid, 12.0, -2.0, 75.0), grid)
    assert s["u_m"] == pytest.approx(12.0) and s["v_m"] == pytest.approx(-2.0)
    assert s["heading_deg"] == pytest.approx(75.0) and s["z_m"] == pytest.approx(1.2)


def test_session_start_stop_and_refusal(client, state):
    r = client.post("/api/session/start")
    assert r.status_code == 200 and r.json()["session"]["running"] is True and state.starts == 1
    r = client.post("/api/session/start")
    assert r.status_code == 409 and r.json()["error"] == "A session is already running."
    r = client.post("/api/session/stop")
    assert r.status_code == 200 and r.json()["session"]["running"] is False and state.stops == 1


def test_session_answer_is_what_status_reports(client, state):
    """A daemon whose start_session() returns its own shape still gets a correct button."""

    async def start_returning_other_shape():
        await SiloState.start_session(state)
        return {"ok": True, "session_id": state.starts}

    state.start_session = start_returning_other_shape
    body = client.post("/api/session/start").json()
    assert body["session"] == {"id": 1, "started_utc": "2025-09-01T08:00:00Z", "running": True}


def test_nan_in_status_is_sent_as_null(client, state):
    state.publish(seq=1)
    state.snapshot = dataclasses.replace(state.snapshot, volume=VolumeEstimate(
        float("nan"), float("inf"), 0.0, 160.0, 160.0))
    body = client.get("/api/status").json()
    assert body["volume"]["volume_m3"] is None and body["volume"]["std_m3"] is None


def test_websocket_pushes_status_and_each_new_map_once(client, state):
    state.publish(seq=1)
    with client.websocket_connect("/ws") as ws:
        msgs = [ws.receive() for _ in range(6)]
        kinds = ["map" if isinstance(m, bytes) else m["type"] for m in msgs]
        assert kinds.count("map") == 1 and kinds.count("status") == 5
        view = MapView()  # binary map frames: test_map_wire.py
        assert view.apply(next(m for m in msgs if isinstance(m, bytes)))
        state.publish(seq=2, upto_u=12.0)
        for _ in range(10):
            msg = ws.receive()
            if isinstance(msg, bytes):
                assert view.apply(msg) and view.meta["seq"] == 2
                break
        else:
            pytest.fail("new snapshot was not pushed")


def test_websocket_survives_state_errors_and_app_survives_closed_socket(client, state):
    with client.websocket_connect("/ws") as ws:
        assert ws.receive_json()["type"] == "status"
        state.fail_status = True
        msg = ws.receive_json()
        while msg["type"] == "status":
            msg = ws.receive_json()
        assert msg["type"] == "error" and "pipeline worker died" in msg["message"]
        state.fail_status = False
        while ws.receive_json()["type"] != "status":
            pass
    # the socket above was closed by the client; the app still serves
    assert client.get("/api/health").json() == {"ok": True}
    with client.websocket_connect("/ws") as ws:
        assert ws.receive_json()["type"] == "status"
