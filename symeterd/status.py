"""Pieces of the dashboard's status, each built in one place for the API's map message and the
daemon's ``status()`` (symeterd.api, DashboardState). JSON-ready dicts; no web framework here,
so the daemon can build them without loading the web stack.
"""

from __future__ import annotations

import math
import time
from datetime import datetime, timezone

import numpy as np

from . import __version__
from .geo import SiloGrid, quat_to_euler
from .messages import Event, FixType, MapSnapshot, Pose, VolumeEstimate
from .pipeline.density import mass_t
from .timebase import Clock


def pose_status(pose: Pose, grid: SiloGrid, *, attitude: bool = False) -> dict:
    """Pose in the silo frame for the dashboard.

    ``u_m``/``v_m``: vehicle origin (rear-axle centre) in the silo frame; ``z_m``: site up;
    ``heading_deg``: compass heading of the vehicle's x axis (clockwise from true north, the
    number a driver knows). The dashboard turns it into the silo frame with the map's
    ``axis_azimuth_deg``. With ``attitude`` also ``silo_heading_deg`` (yaw from the silo's
    axis, counter-clockwise), ``roll_deg`` and ``pitch_deg``.
    """
    u, v = grid.site_to_silo(np.asarray(pose.position_m, dtype=float))
    roll, pitch, yaw = quat_to_euler(pose.quat_wxyz)
    out = {
        "u_m": float(u),
        "v_m": float(v),
        "z_m": float(pose.position_m[2]),
        "heading_deg": float((90.0 - math.degrees(float(yaw))) % 360.0),
    }
    if attitude:
        out.update(silo_heading_deg=float(np.degrees(yaw - grid.yaw_rad)), roll_deg=float(np.degrees(roll)),
                   pitch_deg=float(np.degrees(pitch)))
    out["fix"] = FixType(pose.fix).label
    return out


def volume_status(volume: VolumeEstimate, density_kg_m3: float | None = None) -> dict:
    """Volume card: mass_t is volume x density when a density is configured (an assumption:
    ``assumed_density_kg_m3``; symeterd.display says so on the screen)."""
    return {
        "volume_m3": volume.volume_m3,
        "std_m3": volume.std_m3,
        "coverage": volume.coverage,
        "unobserved_area_m2": volume.unobserved_area_m2,
        "mass_t": mass_t(volume.volume_m3, density_kg_m3) if density_kg_m3 else None,
        "assumed_density_kg_m3": density_kg_m3 or None,
        "observed_area_m2": volume.observed_area_m2,
    }


def volume_detail(snap: MapSnapshot, density_kg_m3: float) -> dict:
    """The volume card with what the installer reads beside it: the parts of the uncertainty,
    the floor used, the session's own gain, refused scans and the interpolated gaps."""
    v = snap.volume
    return {
        **volume_status(v, density_kg_m3),
        "std_independent_m3": v.std_independent_m3, "std_common_m3": v.std_common_m3,
        "floor": snap.floor_source, "scans_refused_pose": snap.scans_refused,
        "session_volume_m3": snap.volume_session.volume_m3 if snap.volume_session is not None else None,
        "observed_area_m2": v.observed_area_m2,
        "interpolated_area_m2": v.interpolated_area_m2, "interpolated_volume_m3": v.interpolated_volume_m3,
    }


def utc_of(clock: Clock, t_ns: int) -> str:
    """Wall-clock UTC of a monotonic timestamp, for display and records only."""
    offset_s = (t_ns - clock.now_ns()) * 1e-9
    return datetime.fromtimestamp(time.time() + offset_s, timezone.utc).isoformat(timespec="seconds")


def event_status(event: Event, t_utc: str) -> dict:
    """One events-list row. ``t_utc`` is the wall-clock time the daemon records for the event
    (events carry monotonic ``t_ns``, which means nothing to a person)."""
    return {"t_utc": t_utc, "source": event.source, "kind": event.kind, "severity": event.severity.value,
            "message": event.message}


def daemon_status(d) -> dict:
    """The daemon's whole status (``Daemon.status``, api.DashboardState): the sensors, the
    pipeline, the session and the appliance, read from the daemon ``d``'s parts."""
    snap = d.map_snapshot()
    silo = d.cfg.silo
    loc_status = d.localizer.status()
    return {
        "version": __version__,
        "button": d.button.status(),
        "silo": {"id": d.session.silo_id, "name": silo.name, "length_m": silo.length_m, "width_m": silo.width_m,
                 "wall_height_m": silo.wall_height_m, "wall_thickness_m": silo.wall_thickness_m},
        "session": d.session.session_status(),
        "sensors": d.sensor_status(),
        "pose": pose_status(snap.pose, d.grid, attitude=True) if snap is not None and snap.pose is not None else None,
        "volume": volume_detail(snap, silo.density_kg_m3) if snap is not None else None,
        "corrections": d.rtcm_relay.status() if d.rtcm_relay is not None else None,
        "queues": {"localization": d.loc_queue.stats(), "mapping": d.map_queue.stats()},
        "workers": {w.name: {"errors": w.errors, "alive": w.is_alive()} for w in d.workers},
        "counts": dict(d.counts),
        "mapper": dict(d.mapper.counters) if snap is not None else {},
        "events": [event_status(e, utc_of(d.clock, e.t_ns)) for e in list(d.events)[-20:]],
        "view3d_url": d.view3d.url_path if d.view3d is not None else None,
        "localization": {k: v for k, v in loc_status.items() if k != "selftests"},
        "selftests": loc_status.get("selftests", []) + d.mapper.selftests(),
        "mount_gate": d.mapper.gate.status(),
        "compaction": d.session.compaction_status(snap),
        "alerts": d.session.alert_status(snap),
        "inputs": d.session.inputs_status(),
        "settings": d.session.settings_status(),
        "storage": d.session.storage.status(),
        "memory": d.memory.status(),
        # the session's time (the daemon's clock; virtual in a demo) and the newest data in the
        # map: what a power cut's lost map work is measured in (bench/powercut.py)
        "clock": {"now_s": d.clock.now_ns() * 1e-9, "map_newest_s": d.mapper._newest_ns * 1e-9},
    }


__all__ = ["daemon_status", "event_status", "pose_status", "session_compaction_status", "session_inputs_status",
           "utc_of", "volume_detail", "volume_status"]


def session_compaction_status(session, snap: MapSnapshot | None) -> dict | None:
    """A session's compaction summary for the dashboard (SessionController.compaction_status):
    the snapshot's, with the session's figures, layers, model and targets."""
    if snap is None or snap.compaction is None:
        return None
    c = {k: v for k, v in snap.compaction.to_json_dict().items() if k not in ("alerts", "session_layers")}
    c["figures"] = session.figures(snap)
    c["layers"] = session.layers(snap)
    c["model"] = None if session.model is None else {
        "source": session.model["source"], "n": session.model.get("n"), "r2": session.model.get("r2")}
    c["target_dm_density_kg_m3"] = session.cfg.compaction.target_dm_density_kg_m3
    c["max_porosity"] = session.cfg.compaction.max_porosity
    t = session.cfg.tractor
    c["tractor"] = {"wheelbase_m": t.wheelbase_m, "front_track_m": t.front_track_m, "rear_track_m": t.rear_track_m,
                    "front_tyre_width_m": t.front_tyre_width_m, "rear_tyre_width_m": t.rear_tyre_width_m}
    return c


def session_inputs_status(session) -> dict:
    """The operator's inputs and the mass delivered so far (loads, rate, both)."""
    now = session.clock.now_ns()
    return {**session.inputs, "loads": len(session.loads), "loads_t": session.delivery.loads_kg / 1000.0,
            "delivery_t_h": session.delivery.rate_t_h,
            "rate_t": session.delivery.rate_kg(now) / 1000.0,
            "delivered_t": session.delivery.total_kg(now) / 1000.0,
            "nominal_load_t": session.cfg.compaction.nominal_load_t}
