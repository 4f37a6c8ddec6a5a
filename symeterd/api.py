"""FastAPI app for the cab tablet: REST + one WebSocket, serving the static dashboard in web/.

The app runs inside the daemon's asyncio loop (``uvicorn.Server.serve()``, DESIGN §3), so every
route and the WebSocket sender run on the loop thread and call the daemon's
:class:`DashboardState` directly; those calls must be cheap and never block.

Routes
------
``GET /``                    web/index.html
``GET /static/...``          the rest of web/ (no build step, nothing from a CDN)
``GET /api/status``          ``DashboardState.status()`` plus a ``level`` per sensor
``GET /api/map``             the latest map snapshot, encoded as described in :func:`encode_map`
``POST /api/session/start``  ``{"ok": true, "session": status()["session"]}``; 409 on SessionError;
                             body ``{"silo_id": N}`` (optional): on that silo (``GET /api/silos``)
``POST /api/session/stop``   ``{"ok": true, "session": status()["session"] or null}``
``GET /api/health``          ``{"ok": true}`` (503 when ``status()`` fails); with the storage state
                             ``{"ok": false, "storage": {"state": "full", ...}}`` on a full disk
``POST /api/loads``          ``{"mass_t": 12.4}`` or ``{"count": 3, "nominal_t": 10}`` (nominal from
                             status()["inputs"] when omitted) -> ``{"ok": true, ...add_load()}``
``GET /api/loads``           this session's loads, newest first, corrections applied, and those deleted
``POST /api/loads/{id}/correct`` the load's mass as for ``POST /api/loads`` (kept: a correction row)
``POST /api/loads/{id}/delete``  ``{"reason": "..."}`` or no body (kept: a deletion row)
``POST /api/inputs``         ``{"dm_fraction": 0.33, "ballast_kg": 1500}`` (either) -> ``{"ok": true, "inputs"}``
``GET /api/settings``, ``POST /api/settings``  the session's settings (target passes, layer limit,
                             tractor mass, ballast, crop, DM, silo; symeterd/settings.py): a partial
                             ``{"target_passes": 5}``, ``null`` = the config's default -> ``{"ok", "settings"}``
``POST /api/alerts/{id}/ack`` acknowledge an active alert -> ``{"ok": true, "alert": {...}}``
``GET /history``             web/history.html: the stored sessions per silo, their maps, downloads
``GET /diagnostics``         web/diagnostics.html: the installer's detail (counters, events as written)
``GET /api/sessions``        the stored sessions per silo (``symeterd.export.downloads.list_sessions``)
``GET /api/sessions/{id}``   one session (row, layers, loads, alerts, self-tests, its maps' names);
                             ``GET /api/sessions/{id}/map.png?layer=height_m|passes|...`` a map drawn
``GET /api/sessions/{id}/export?format=laz|tif|csv|geojson|pdf`` one session's file (csv: a zip);
                             ``GET /api/silos/{id}/report`` the PDF of all the silo's sessions.
``GET /api/silos``, ``POST /api/silos``  the silos, nearest first; a new one (symeterd/silos_api.py)
``POST /api/sessions/{id}/delete``, ``POST /api/silos/{id}/delete``: ``{}`` -> ``{"question",
                             "confirm": token}``; ``{"confirm": token}`` deletes (docs/exports.md)
                             Need ``state.db_path``; 404 for an unknown session, 422 a bad format

Operator inputs are parsed and checked by symeterd/inputs.py (docs/inputs.md): a bad value is
HTTP 422 with a sentence naming the field, the value and the accepted range; a refusal by the
session (``symeterd.session.SessionError``: no session running, an alert already gone) is 409.
``WS /ws``                   ``{"type": "status", ...}`` at ``ws_hz``; the map as binary frames
                             (symeterd/map_wire.py: a full frame on connect, then the changed
                             tiles of each new snapshot, at most ``map_hz``; the client sends
                             ``{"type": "map_full"}`` after a missed frame to get a full one); at most
                             ``[web] ws_max_clients``, each with a bounded queue (symeterd/ws_hub.py)
``GET /pair``, ``POST /api/pair``  pairing a tablet; ``/view3d/`` the 3D view (symeterd/view3d_proxy.py)
``GET /commissioning``, ``/api/commissioning/...``  the installer's commissioning page (symeterd/commissioning_api.py)

Who may call what (pairing, Host/Origin, content type, body size) is decided before any route
by :mod:`symeterd.web_auth` (docs/security.md); /api/status carries its counts under ``web``.

Every error is JSON: ``{"ok": false, "error": "<one sentence>"}``. A failing state call or a
closed socket ends that request or that socket, never the app.
"""

from __future__ import annotations

import asyncio
import base64
import contextlib
import enum
import logging
import math
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np
import uvicorn
from fastapi import FastAPI, Request, WebSocket
from fastapi.responses import FileResponse, JSONResponse, Response
from fastapi.staticfiles import StaticFiles

from . import commissioning_api, silos_api, view3d_proxy, web_auth
from .config import WebConfig
from .geo import SiloGrid
from .inputs import InputError, deletion_reason, driver_from_body, inputs_from_body, load_from_body, silo_of
from .layers import LAYERS, Layer
from .fleet_api import fleet_feeds, fleet_status
from .map_feed import MapFeed
from .map_wire import decimate, decimation, geometry, layer_values, quantise_u8, quantise_u16
from .messages import FixType, MapSnapshot
from .session import SessionError
from .settings import settings_from_body
from .display import display_figures
from .status import pose_status, volume_status
from .words import STATE_WORDS, event_words, sensor_words
from .ws_hub import Hub

log = logging.getLogger(__name__)

# Above this many cells the map is block-reduced before it is sent: a tablet redraws it at
# 2 Hz over Wi-Fi, and no screen has more pixels across a silo than this anyway.
MAP_MAX_CELLS = 120_000
SENSORS = ("lidar", "imu", "gnss")


@runtime_checkable
class DashboardState(Protocol):
    """What the dashboard needs from the daemon. All methods are called on the asyncio loop.

    ``status()`` returns a JSON-ready dict (floats may be NaN: they are sent as null)::

        {"silo": {"name": str, ...},
         "session": {"id": str|int, "started_utc": str (ISO 8601), "running": bool} | None,
         "sensors": {"lidar": {"ok": bool, "state": str, "rate_hz": float, "detail": str},
                     "imu":   {...same...},
                     "gnss":  {...same..., "fix": "RTK fixed"}},      # FixType.label
         "pose": {"u_m", "v_m", "z_m", "heading_deg", "fix"} | None,  # see pose_status()
         "volume": {"volume_m3", "std_m3", "coverage", "unobserved_area_m2", "mass_t"} | None,
         "queues": {"<queue name>": {"dropped": int, ...}, ...},
         "events": [{"t_utc": str, "source": str, "kind": str, "severity": "info|warning|error",
                     "message": str}, ...],                              # last 20, oldest first
         "view3d_url": str | None,   # absolute URL, or ":PORT/" = same host as the dashboard
         "selftests": [{"name": "gravity"|"heading"|"lever_arm"|"lidar_mount", "title": str,
                        "state": "pending"|"pass"|"fail", "message": str, "fix": str}, ...]}
                        # lidar_mount also "estimate" (pipeline/lidar_mount.py)

    A sensor dict may carry ``"level": "ok"|"warn"|"error"``; without it the API derives one
    (see :func:`sensor_level`). The helpers ``pose_status``, ``volume_status`` and
    ``event_status`` of :mod:`symeterd.status` build the sub-dicts with the conventions the
    dashboard expects.

    ``start_session()`` / ``stop_session()`` raise :class:`symeterd.session.SessionError` to
    refuse with a message for the driver (HTTP 409). The HTTP answer is ``{"ok": true, "session":
    status()["session"]}`` read right after the call; the call's own return value is used
    only when ``status()`` fails, so it may be any JSON-ready dict.
    """

    def status(self) -> dict: ...

    def map_snapshot(self) -> MapSnapshot | None: ...

    async def start_session(self) -> dict: ...

    async def stop_session(self) -> dict: ...


# Optional DashboardState methods for compaction (docs/compaction.md); a state without them
# answers 501 on the matching routes:
#   async add_load(mass_kg: float, count: int, nominal_t: float | None, *, by: str) -> dict
#   list_loads() -> {"session_id", "loads": [...], "deleted": [...], "totals": {...}}  (loadbook.py)
#   async correct_load(load_id: int, mass_kg, count, nominal_t, *, by: str) -> dict
#   async delete_load(load_id: int, *, by: str, reason: str) -> dict
#   async set_inputs(dm_fraction: float | None, ballast_kg: float | None,
#                    delivery_t_h: float | None) -> dict   (a rate needs a running session)
#   ack_alert(alert_id: str) -> dict            (raise SessionError when unknown: 409)
#   map_extras() -> {"loose_density_kg_m3": float | None}   (density layer of /api/map)
# status() may carry "alerts": [{"id", "kind", "severity", "message", "acked", ...}],
# "compaction": {..., "figures": {...}, "layers": [...]} and "inputs": {"dm_fraction",
# "ballast_kg", "nominal_load_t", "loads", "loads_t", "delivery_t_h", "rate_t", "delivered_t"}.

# ------------------------------------------------------------------ status helpers
#
# pose_status, volume_status and event_status (symeterd.status) build the status' pieces for
# this module's map message and for the daemon's status() alike.


#: driver states that are a device coming up (amber), not a fault: every state the badge calls
#: "connecting", "starting" or "waiting" (symeterd.words.STATE_WORDS), and a degraded one
_WARN_STATES = {state for state, word in STATE_WORDS.items() if word in ("connecting", "starting", "waiting")} | {
    "reconnecting", "degraded", "stale"}


def sensor_level(name: str, sensor: dict) -> str:
    """Badge colour: "ok" (green), "warn" (amber: coming up or degraded), "error" (red).

    GNSS is only "ok" with an RTK fixed solution: float or single is centimetres to metres off,
    which the driver must know before trusting the compaction map.
    """
    level = sensor.get("level")
    if level in ("ok", "warn", "error"):
        return level
    state = str(sensor.get("state", "")).lower()
    if not sensor.get("ok"):
        return "warn" if state in _WARN_STATES else "error"
    if name == "gnss":
        fix = sensor.get("fix")
        if fix == FixType.NONE.label:
            return "error"
        if fix is not None and fix != FixType.RTK_FIXED.label:
            return "warn"
    return "ok"


def jsonable(obj: Any) -> Any:
    """Deep copy into plain JSON types: numpy scalars/arrays become numbers/lists, enums their
    value, and non-finite floats null (browsers' JSON.parse rejects NaN)."""
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, enum.Enum):
        return jsonable(obj.value)
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        f = float(obj)
        return f if math.isfinite(f) else None
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist())
    if obj is None or isinstance(obj, str):
        return obj
    return str(obj)


def build_status(state: DashboardState) -> dict:
    status = jsonable(state.status())
    sensors = status.get("sensors") or {}
    for name in SENSORS:
        sensors.setdefault(name, {"ok": False, "state": "missing", "rate_hz": None, "detail": "not reported"})
    for name, sensor in sensors.items():
        sensor.update(sensor_words(name, sensor))  # what to check, in the driver's words
        sensor["level"] = sensor_level(name, sensor)
    status["sensors"] = sensors
    status.setdefault("alerts", [])
    # the figures as the driver sees them (true or absent, symeterd.display) and the words
    status["display"] = display_figures(status.get("volume"), status.get("compaction"), status.get("inputs"),
                                        status.get("silo"))
    status["events"] = [dict(e, **event_words(e)) for e in status.get("events") or []]
    if (link := getattr(state, "fleet_link", None)) is not None:  # [fleet] on (docs/fleet.md)
        status["fleet"] = jsonable(fleet_status(link))
    return status


# ------------------------------------------------------------------ map encoding


def _encode_layer(layer: Layer, a: np.ndarray) -> dict:
    w = layer.wire
    out: dict[str, Any] = {"encoding": w.encoding}
    if w.ref:  # relative to the lowest known value, floored to the centimetre
        known = np.isfinite(a)
        ref = math.floor(float(a[known].min()) * 100.0) / 100.0 if known.any() else 0.0
        out["ref_m"] = ref
        a = a - np.float32(ref)
    if layer.codes:
        out["codes"] = {str(c): label for c, label in layer.codes.items()}
    if w.nan is not None:
        out["nan"] = w.nan
    if w.encoding == "u8":
        data = quantise_u8(layer, a)
    else:
        data = quantise_u16(a, w.scale, w.nan)
    out["data"] = base64.b64encode(data.tobytes()).decode("ascii")
    return out


def _wire_layers(snap: MapSnapshot, producer: str, k: int, extras: dict | None) -> dict:
    out = {}
    for layer in LAYERS:
        if layer.wire is None or layer.producer != producer:
            continue
        a = layer_values(layer, snap, extras)
        if a is None:
            continue
        out[layer.wire.key] = _encode_layer(layer, decimate(layer, a, k, snap) if k > 1 else a)
    return out


def encode_map(snapshot: MapSnapshot, max_cells: int = MAP_MAX_CELLS, extras: dict | None = None) -> dict:
    """The map snapshot as compact JSON: the layers with a wire encoding in the registry
    (:data:`symeterd.layers.LAYERS`), those of the mapper, then the volume and the pose, then
    those of the compaction state (present when the snapshot has them, docs/compaction.md).

    ::

        {"type": "map", "seq": int, "t_ns": int, "scans": int, "points": int,
         "geometry": {"nu", "nv", "cell_m", "u0_m", "v0_m", "length_m", "width_m",
                      "wall_height_m", "wall_thickness_m", "back_wall", "floor_slope",
                      "axis_azimuth_deg", "decimation"},
         "height": {"encoding": "u16le-mm", "ref_m": float, "nan": 65535, "data": base64},
         "passes": {"encoding": "u8", "data": base64},
         "volume": volume_status(...), "pose": pose_status(...) | None,
         "advice": {"encoding": "u8", "codes": {...}, "data"}, "layer_passes": {...}, ...}

    Layers are row-major over ``[iu, iv]``: element ``iu * nv + iv`` is cell ``(iu, iv)``,
    spanning ``u0_m + iu*cell_m`` .. ``+cell_m`` along the silo and ``v0_m + iv*cell_m`` ..
    ``+cell_m`` to the left. ``u16le-mm``: value / 1000 metres (height: ``ref_m`` + that, site
    z, floor at the datum is 0); ``nan`` marks an unknown cell; ``u8`` layers are clipped to
    255 (``layer_index``: 254, 255 = none).

    A grid with more than ``max_cells`` cells is block-reduced by an integer ``decimation``
    factor (``nu``, ``nv``, ``cell_m`` describe the reduced grid), each layer as its wire's
    ``block`` says: mean height of the observed cells in a block, the *fewest* passes in it
    (so an under-packed patch is never hidden), the worst advice, the thickest layer.

    Compaction layers: ``advice`` 0 no data, 1 done, 2 needs passes, 3 layer too thick;
    ``layer_passes`` passes on the current layer; ``thickness`` loose thickness of the current
    layer, mm; ``settlement`` mm; ``density`` (``u16le-kg_m3``) estimated bulk density of the
    current layer (:func:`cell_density`); ``layer_index`` 0 = surface found at start.
    """
    nu, nv = snapshot.layers["height_m"].shape
    k = decimation(nu, nv, max_cells)
    g: SiloGrid = snapshot.grid
    return {
        "type": "map",
        "seq": int(snapshot.seq),
        "t_ns": int(snapshot.t_ns),
        "scans": int(snapshot.scans),
        "points": int(snapshot.points),
        "geometry": geometry(snapshot, k),
        **_wire_layers(snapshot, "map", k, extras),
        "volume": jsonable(volume_status(snapshot.volume)),
        "pose": jsonable(pose_status(snapshot.pose, g)) if snapshot.pose is not None else None,
        **_wire_layers(snapshot, "compaction", k, extras),
    }


class _MapCache:
    """Encodes each snapshot once, however many tablets are connected."""

    def __init__(self, state: DashboardState):
        self._state = state
        self._key: tuple[int, int] | None = None
        self._encoded: dict | None = None

    def latest(self) -> dict | None:
        snap = self._state.map_snapshot()
        if snap is None:
            return None
        extras_fn = getattr(self._state, "map_extras", None)
        extras = extras_fn() if callable(extras_fn) else None
        key = (id(snap), int(snap.seq), repr(extras))
        if key != self._key:
            self._encoded = encode_map(snap, extras=extras)
            self._key = key
        return self._encoded


# ------------------------------------------------------------------ the app


def _error(status_code: int, message: str) -> JSONResponse:
    return JSONResponse({"ok": False, "error": message}, status_code=status_code)


def _describe(exc: BaseException) -> str:
    text = str(exc).strip()
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def create_app(state: DashboardState, web_dir: Path, *, ws_hz: float = 2.0, map_hz: float = 2.0,
               web: WebConfig | None = None, tablets=None) -> FastAPI:
    """Build the dashboard app. ``ws_hz`` is ``WebConfig.ws_hz`` (status pushes per second,
    at least 1 so the tablet's 3 s connection-lost timer never fires on a healthy link).
    ``web`` ([web]: who may use it, limits) and ``tablets`` (a :class:`symeterd.pairing.TabletStore`,
    None: nothing can pair) set the door of :mod:`symeterd.web_auth`."""
    web_dir = Path(web_dir)
    web = web or WebConfig()
    status_period_s = 1.0 / max(1.0, float(ws_hz))
    map_period_s = 1.0 / max(0.1, float(map_hz))
    maps = _MapCache(state)
    hub = Hub(lambda: {"type": "status", **build_status(state)}, MapFeed(state, map_period_s, MAP_MAX_CELLS),
              max_clients=web.ws_max_clients,
              queue_frames=web.ws_queue_frames, status_period_s=status_period_s, map_period_s=map_period_s,
              stall_s=web.ws_stall_s, feeds=fleet_feeds(state, map_period_s, MAP_MAX_CELLS))
    app = FastAPI(title="symeterd", docs_url=None, redoc_url=None, openapi_url=None)

    @app.middleware("http")
    async def no_stale_assets(request: Request, call_next):
        # After a software update the tablet must not keep running yesterday's app.js from its
        # cache; revalidation against the ETag is free on the cab LAN.
        response = await call_next(request)
        response.headers.setdefault("Cache-Control", "no-cache")
        return response

    @app.exception_handler(Exception)
    async def any_error(request: Request, exc: Exception):
        log.exception("dashboard request %s failed", request.url.path)
        return _error(500, _describe(exc))

    @app.get("/", include_in_schema=False)
    async def index():
        return FileResponse(web_dir / "index.html", media_type="text/html")

    app.mount("/static", StaticFiles(directory=web_dir), name="static")

    @app.get("/api/status")
    async def get_status():
        try:
            return JSONResponse({**build_status(state), "web": {**door.stats(), "ws": hub.stats(), "view3d": view3d}})
        except Exception as exc:
            log.exception("status() failed")
            return _error(500, f"status unavailable: {_describe(exc)}")

    @app.get("/api/map")
    async def get_map():
        try:
            encoded = maps.latest()
        except Exception as exc:
            log.exception("map encoding failed")
            return _error(500, f"map unavailable: {_describe(exc)}")
        if encoded is None:
            return _error(404, "no map yet: the mapper has not published a snapshot")
        return JSONResponse(encoded)

    async def _session(action: str, call):
        try:
            session = await call()
        except SessionError as exc:  # START without its sensors: which, in the badge's words (start_check.py)
            missing = getattr(exc, "missing", None)
            return _error(409, str(exc)) if missing is None else JSONResponse(
                {"ok": False, "error": str(exc), "missing": jsonable(missing)}, status_code=409)
        except Exception as exc:
            log.exception("%s session failed", action)
            return _error(500, f"could not {action} the session: {_describe(exc)}")
        # The button shows the session as status() reports it right after the call, so the
        # tablet never disagrees with the next status push whatever the call returned.
        try:
            session = build_status(state).get("session")
        except Exception:
            log.exception("status() failed after %s session", action)
        return JSONResponse({"ok": True, "session": jsonable(session)})

    @app.post("/api/session/start")
    async def session_start(request: Request):
        try:  # no body: the silo measured now; {"silo_id": N}: that one (the picker's, symeterd/silos_api.py)
            silo_id = silo_of(await _body(request, empty={}))
        except InputError as exc:
            return _error(422, str(exc))
        if silo_id is None:
            return await _session("start", state.start_session)
        return await _session("start", lambda: state.start_session(silo_id=silo_id))

    @app.post("/api/session/stop")
    async def session_stop():
        return await _session("stop", state.stop_session)

    async def _body(request: Request, empty: Any = None) -> Any:
        if empty is not None and not await request.body():
            return empty
        kind = request.headers.get("content-type", "").split(";")[0].strip().lower()
        if kind != "application/json":  # a form or text/plain body is no operator's input (issue 19)
            raise InputError(f"Send the body as application/json; got {kind[:40] or 'no content type'}.")
        try:
            return await request.json()
        except Exception:
            raise InputError("The request body is not JSON.") from None

    async def _operator(name: str, call):
        fn = getattr(state, name, None)
        if fn is None:
            return _error(501, f"this appliance does not take {name.replace('_', ' ')} inputs")
        try:
            out = call(fn)
            if asyncio.iscoroutine(out):
                out = await out
        except InputError as exc:
            return _error(422, str(exc))
        except SessionError as exc:
            return _error(409, str(exc))
        except Exception as exc:
            log.exception("%s failed", name)
            return _error(500, f"{name.replace('_', ' ')} failed: {_describe(exc)}")
        return JSONResponse({"ok": True, **jsonable(out if isinstance(out, dict) else {"result": out})})

    def _nominal_t() -> float | None:
        try:
            return (build_status(state).get("inputs") or {}).get("nominal_load_t")
        except Exception:
            return None

    def _who(request: Request) -> str:
        # who entered it: the paired tablet's name where the pairing check names it, else its address
        name = getattr(request.state, "tablet", None)
        return str(name) if name else f"tablet {request.client.host if request.client else 'unknown'}"

    def _load_id(text: str) -> int:
        if not (text.isascii() and text.isdigit() and len(text) <= 12):
            raise InputError(f"No load {text[:20]!r}: a load is named by its number, e.g. /api/loads/12/correct.")
        return int(text)

    @app.post("/api/loads")
    async def post_load(request: Request):
        try:
            entry = load_from_body(await _body(request), _nominal_t())
        except InputError as exc:
            return _error(422, str(exc))
        return await _operator("add_load", lambda fn: fn(entry.mass_kg, entry.count, entry.nominal_t, by=_who(request)))

    @app.get("/api/loads")
    async def get_loads():
        return await _operator("list_loads", lambda fn: fn())

    @app.post("/api/loads/{load_id}/correct")
    async def correct_load(load_id: str, request: Request):
        try:
            n, entry = _load_id(load_id), load_from_body(await _body(request), _nominal_t())
        except InputError as exc:
            return _error(422, str(exc))
        return await _operator("correct_load", lambda fn: fn(n, entry.mass_kg, entry.count, entry.nominal_t,
                                                             by=_who(request)))

    @app.post("/api/loads/{load_id}/delete")
    async def delete_load(load_id: str, request: Request):
        try:
            n, reason = _load_id(load_id), deletion_reason(await _body(request, empty={}))
        except InputError as exc:
            return _error(422, str(exc))
        return await _operator("delete_load", lambda fn: fn(n, by=_who(request), reason=reason))

    @app.post("/api/inputs")
    async def post_inputs(request: Request):
        try:
            dm, ballast, rate = inputs_from_body(await _body(request))
        except InputError as exc:
            return _error(422, str(exc))
        return await _operator("set_inputs", lambda fn: _wrap("inputs", fn(dm, ballast, rate)))

    @app.post("/api/driver")
    async def post_driver(request: Request):  # who drives: with the session, its history and report
        try:
            name = driver_from_body(await _body(request))
        except InputError as exc:
            return _error(422, str(exc))
        return await _operator("set_driver", lambda fn: fn(name))

    @app.get("/api/settings")
    async def get_settings():  # each setting: value, the config's default, who set it, its range
        fn = getattr(state, "settings_status", None) or getattr(getattr(state, "session", None), "settings_status", None)
        if fn is None:
            return _error(501, "this appliance takes no settings from the tablet")
        return JSONResponse({"ok": True, "settings": jsonable(fn())})

    @app.post("/api/settings")
    async def post_settings(request: Request):  # symeterd/settings.py: one rule per setting
        try:
            changes = settings_from_body(await _body(request))
        except InputError as exc:
            return _error(422, str(exc))
        return await _operator("set_settings", lambda fn: fn(changes, by=_who(request)))

    @app.post("/api/alerts/{alert_id}/ack")
    async def ack(alert_id: str):
        return await _operator("ack_alert", lambda fn: _wrap("alert", fn(alert_id)))

    # downloads (docs/exports.md): blocking work in a worker thread, its own SQLite connection
    def _downloads_db() -> Path | None:
        path = getattr(state, "db_path", None)
        return Path(path) if path is not None else None

    def _compaction_keys() -> dict:
        c = getattr(getattr(state, "cfg", None), "compaction", None)
        return {} if c is None else {"target_passes": c.target_passes, "min_area_m2": c.alert_min_area_m2}

    async def _download(call):
        from .export import ExportError

        if _downloads_db() is None:
            return _error(501, "this appliance keeps no session database")
        try:
            content, name, media = await asyncio.to_thread(call)
        except ExportError as exc:
            return _error(404, str(exc))
        how = "inline" if media.startswith("image/") else "attachment"  # a map shows in the page, a file downloads
        return Response(content, media_type=media, headers={"Content-Disposition": f'{how}; filename="{name}"'})

    @app.get("/api/sessions")
    async def get_sessions():
        from .export import ExportError
        from .export.downloads import list_sessions

        if _downloads_db() is None:
            return _error(501, "this appliance keeps no session database")
        try:
            return JSONResponse(jsonable(await asyncio.to_thread(list_sessions, _downloads_db())))
        except ExportError as exc:
            return _error(404, str(exc))

    @app.get("/history", include_in_schema=False)
    async def history():
        return FileResponse(web_dir / "history.html", media_type="text/html")

    @app.get("/diagnostics", include_in_schema=False)
    async def diagnostics():
        return FileResponse(web_dir / "diagnostics.html", media_type="text/html")

    @app.get("/api/sessions/{session_id}")
    async def get_session(session_id: int):
        from .export import ExportError
        from .export.downloads import session_detail

        if _downloads_db() is None:
            return _error(501, "this appliance keeps no session database")
        passes = _compaction_keys().get("target_passes", 4)
        try:
            return JSONResponse(jsonable(await asyncio.to_thread(session_detail, _downloads_db(), session_id,
                                                                 target_passes=passes)))
        except ExportError as exc:
            return _error(404, str(exc))

    @app.get("/api/sessions/{session_id}/map.png")
    async def get_session_map(session_id: int, layer: str = "height_m"):
        from .export.downloads import session_map_png

        passes = _compaction_keys().get("target_passes", 4)
        return await _download(lambda: session_map_png(_downloads_db(), session_id, layer, target_passes=passes))

    @app.get("/api/sessions/{session_id}/export")
    async def get_session_export(session_id: int, format: str = "pdf"):
        from .export import FORMATS
        from .export.downloads import session_export

        if format not in FORMATS:
            return _error(422, f"unknown export format {format!r}: one of {', '.join(FORMATS)}")
        keys = _compaction_keys()
        return await _download(lambda: session_export(_downloads_db(), session_id, format, **keys))

    @app.get("/api/silos/{silo_id}/report")
    async def get_silo_report(silo_id: int):
        from .export.downloads import silo_report_pdf

        passes = _compaction_keys().get("target_passes", 4)
        return await _download(lambda: silo_report_pdf(_downloads_db(), silo_id, target_passes=passes))

    # deleting from the history page, asked twice (symeterd/export/removal.py)
    async def _delete(kind: str, ident: int, request: Request):
        from .export.removal import deletion_request

        if _downloads_db() is None:
            return _error(501, "this appliance keeps no session database")
        try:
            body = await _body(request) if (await request.body()).strip() else {}
        except InputError as exc:
            return _error(422, str(exc))
        who = {"client": request.client.host if request.client else None,
               "user_agent": request.headers.get("user-agent", "")[:200]}
        try:
            current = (state.status().get("silo") or {}).get("name")
        except Exception:  # no status: the daemon's silo is unknown, the store still refuses a running session
            current = None
        code, out = await asyncio.to_thread(deletion_request, _downloads_db(), kind, ident, body, who, current)
        return JSONResponse(jsonable(out)) if code == 200 else _error(code, out)

    @app.post("/api/sessions/{session_id}/delete")
    async def delete_session(session_id: int, request: Request):
        return await _delete("session", session_id, request)

    @app.post("/api/silos/{silo_id}/delete")
    async def delete_silo(silo_id: int, request: Request):
        return await _delete("silo", silo_id, request)

    silos_api.register(app, state)  # GET/POST /api/silos

    @app.get("/api/health")
    async def health():
        try:
            status = build_status(state)
        except Exception as exc:
            return _error(503, _describe(exc))
        storage = status.get("storage")
        if storage is None:
            return {"ok": True}
        # a full disk is not cured by a restart: 200, and the installer reads why
        return {"ok": storage.get("state") == "ok", "storage": storage}

    @app.websocket("/ws")
    async def ws(websocket: WebSocket):
        await hub.serve(websocket, door.still_allowed(websocket.scope))

    commissioning_api.register(app, state, web_dir, lambda: build_status(state))  # the installer's page
    view3d = view3d_proxy.install(app, lambda: getattr(getattr(state, "view3d", None), "port", None),
                                  max_clients=web.ws_max_clients)
    door = web_auth.install(app, web, tablets, web_dir)  # last: the outermost middleware
    return app


async def _wrap(key: str, value):
    if asyncio.iscoroutine(value):
        value = await value
    return {key: value}


class EmbeddedServer(uvicorn.Server):
    """uvicorn run inside the daemon's own loop with ``await server.serve()``.

    Stock ``serve()`` replaces the process' SIGINT/SIGTERM handlers while it runs (from the
    main thread); the daemon owns those (DESIGN §3) and stops the server itself by setting
    ``should_exit``, so signal capture is switched off here.
    """

    @contextlib.contextmanager
    def capture_signals(self):
        yield


def tls_options(web) -> dict:
    """uvicorn's HTTPS options for ``[web]``: none (plain HTTP) unless a certificate is set."""
    return {"ssl_certfile": web.tls_cert_file, "ssl_keyfile": web.tls_key_file} if web.tls_cert_file else {}


def embedded_server(app: FastAPI, host: str, port: int, **config) -> EmbeddedServer:
    """An :class:`EmbeddedServer` for ``app``; ``config`` goes to ``uvicorn.Config``. Open
    WebSockets get at most 2 s to close on shutdown so a stuck tablet cannot hold the daemon."""
    config.setdefault("log_level", "warning")
    config.setdefault("lifespan", "off")
    config.setdefault("timeout_graceful_shutdown", 2)
    return EmbeddedServer(uvicorn.Config(app, host=host, port=port, **config))
