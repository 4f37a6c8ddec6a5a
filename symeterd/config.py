"""config.toml -> frozen dataclasses.

Each section of the file is one dataclass below; each field declares its type, range and a
one-line description in ``metadata``. ``load_config`` checks every key against that schema
and raises :class:`ConfigError` naming the file, the key, what was found and what was
expected — the message a technician needs to fix the file.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, get_type_hints


class ConfigError(Exception):
    """An invalid configuration. ``str()`` is the full message for the operator."""

    def __init__(self, file: str, key: str, found: str, expected: str):
        self.file, self.key, self.found, self.expected = file, key, found, expected
        super().__init__(f"{file}: {key}: found {found}; expected {expected}")


def _f(default, doc: str, *, lo=None, hi=None, choices=None, lo_open=False):
    """A config field: default, description, optional range [lo, hi] or choices."""
    md = {"doc": doc, "lo": lo, "hi": hi, "choices": choices, "lo_open": lo_open}
    if isinstance(default, (list, dict)):
        return field(default_factory=lambda: type(default)(default), metadata=md)
    return field(default=default, metadata=md)


# --------------------------------------------------------------------------------------
# sections


@dataclass(frozen=True)
class DaemonConfig:
    data_dir: str = _f("/var/lib/symeter", "directory for the SQLite database and recordings")
    log_level: str = _f("info", "log level", choices=("debug", "info", "warning", "error"))
    queue_size: int = _f(256, "bound of each loop->worker queue (oldest dropped when full)", lo=8, hi=100000)
    snapshot_interval_s: float = _f(10.0, "seconds between grid snapshots stored in SQLite", lo=0.5, hi=3600)
    publish_hz: float = _f(4.0, "map snapshots published per second to dashboard and 3D view", lo=0.2, hi=30)


@dataclass(frozen=True)
class LidarConfig:
    enabled: bool = _f(True, "this lidar is fitted (lidar2: a second lidar, off by default)")
    host: str = _f("192.168.0.10", "Hokuyo IP address (factory default 192.168.0.10)")
    port: int = _f(10940, "Hokuyo TCP port (SCIP 2.0 over Ethernet uses 10940)", lo=1, hi=65535)
    mode: str = _f("MD", "MD = distances, ME = distances + intensities", choices=("MD", "ME"))
    start_step: int = _f(0, "first step requested (0 = -135 deg)", lo=0, hi=1080)
    end_step: int = _f(1080, "last step requested (1080 = +135 deg)", lo=0, hi=1080)
    cluster: int = _f(1, "adjacent steps merged per value (1 = none)", lo=1, hi=99)
    scan_interval: int = _f(0, "scans skipped between transmitted scans", lo=0, hi=9)
    connect_timeout_s: float = _f(3.0, "TCP connect and command reply timeout", lo=0.1, hi=60)
    stall_timeout_s: float = _f(1.0, "no scan for this long = stalled; reconnect", lo=0.1, hi=60)
    reconnect_max_s: float = _f(5.0, "cap of the reconnect back-off", lo=0.1, hi=300)
    min_range_m: float = _f(0.1, "returns closer than this are dropped", lo=0.0, hi=10)
    max_range_m: float = _f(30.0, "returns further than this are dropped", lo=1.0, hi=60)


@dataclass(frozen=True)
class ImuConfig:
    port: str = _f("/dev/xsens", "serial device of the Xsens USB converter (udev symlink)")
    baudrate: int = _f(115200, "serial bit rate", choices=(4800, 9600, 14400, 19200, 28800, 38400, 57600, 76800, 115200, 230400, 460800, 921600))
    rate_hz: int = _f(100, "output rate; the period sent is 115200/rate_hz (16-bit: >= 2 Hz)", lo=2, hi=512)
    orientation: str = _f("quaternion", "orientation output format", choices=("quaternion", "euler"))
    temperature: bool = _f(False, "also output the temperature")
    magnetic_declination_deg: float = _f(0.0, "declination added to magnetic heading (east positive)", lo=-180, hi=180)
    stall_timeout_s: float = _f(1.0, "no sample for this long = stalled; reopen", lo=0.1, hi=60)
    reconnect_max_s: float = _f(5.0, "cap of the reopen back-off", lo=0.1, hi=300)
    command_timeout_s: float = _f(1.0, "timeout for each configuration step's ack", lo=0.05, hi=30)


@dataclass(frozen=True)
class GnssConfig:
    port: str = _f("/dev/gnss", "serial device of the GNSS receiver (udev symlink)")
    baudrate: int = _f(115200, "serial bit rate", choices=(4800, 9600, 19200, 38400, 57600, 115200, 230400, 460800, 921600))
    rate_hz: float = _f(10.0, "expected NMEA epoch rate (for diagnostics and the simulator)", lo=0.1, hi=50)
    latency_ms: float = _f(0.0, "receiver output latency subtracted from arrival times", lo=0.0, hi=1000)
    stall_timeout_s: float = _f(2.0, "no GGA for this long = stalled; reopen", lo=0.2, hi=60)
    reconnect_max_s: float = _f(5.0, "cap of the reopen back-off", lo=0.1, hi=300)
    rtcm_source: str = _f("none", "where corrections come from", choices=("none", "serial", "ntrip"))
    rtcm_port: str = _f("/dev/base-radio", "serial device of the base radio (rtcm_source = serial)")
    rtcm_baudrate: int = _f(57600, "bit rate of the base radio", lo=1200, hi=921600)
    std_rtk_fixed_m: float = _f(0.02, "horizontal 1-sigma used when GST is absent, RTK fixed", lo=0.001, hi=100, lo_open=True)
    std_rtk_float_m: float = _f(0.3, "same, RTK float", lo=0.001, hi=100)
    std_dgps_m: float = _f(0.7, "same, DGPS", lo=0.001, hi=100)
    std_single_m: float = _f(2.5, "same, single point", lo=0.001, hi=100)
    vertical_factor: float = _f(1.7, "vertical 1-sigma = factor x horizontal when GST is absent", lo=0.1, hi=10)


@dataclass(frozen=True)
class NtripConfig:
    enabled: bool = _f(False, "fetch RTCM corrections from an NTRIP caster")
    host: str = _f("", "caster host name or address")
    port: int = _f(2101, "caster TCP port", lo=1, hi=65535)
    mountpoint: str = _f("", "mount point name")
    user: str = _f("", "user name (Basic auth)")
    password: str = _f("", "password (Basic auth)")
    version: int = _f(2, "NTRIP protocol version", choices=(1, 2))
    gga_interval_s: float = _f(10.0, "send our GGA to the caster this often (0 = never)", lo=0, hi=3600)
    reconnect_max_s: float = _f(30.0, "cap of the reconnect back-off", lo=0.1, hi=600)


@dataclass(frozen=True)
class MountConfig:
    """Pose of a sensor in the vehicle frame (x forward, y left, z up; origin rear-axle centre on the ground)."""

    x_m: float = _f(0.0, "forward of the rear axle", lo=-20, hi=20)
    y_m: float = _f(0.0, "left of the centre line", lo=-10, hi=10)
    z_m: float = _f(0.0, "above the ground", lo=-2, hi=10)
    roll_deg: float = _f(0.0, "rotation about the vehicle x axis", lo=-180, hi=180)
    pitch_deg: float = _f(0.0, "rotation about y (positive tilts the sensor's x axis down)", lo=-180, hi=180)
    yaw_deg: float = _f(0.0, "rotation about z (positive turns the sensor's x axis left)", lo=-180, hi=180)


@dataclass(frozen=True)
class MountsConfig:
    lidar: MountConfig = field(default_factory=lambda: MountConfig(x_m=1.6, y_m=0.0, z_m=3.1, pitch_deg=30.0))
    imu: MountConfig = field(default_factory=lambda: MountConfig(x_m=1.0, y_m=0.0, z_m=1.2))
    gnss: MountConfig = field(default_factory=lambda: MountConfig(x_m=1.0, y_m=0.0, z_m=3.2))
    lidar2: MountConfig = field(default_factory=lambda: MountConfig(x_m=-0.6, y_m=0.0, z_m=3.1, pitch_deg=30.0, yaw_deg=180.0))


@dataclass(frozen=True)
class TractorConfig:
    name: str = _f("packing tractor", "shown in reports")
    wheelbase_m: float = _f(2.9, "front to rear axle", lo=1.0, hi=6.0)
    front_track_m: float = _f(1.9, "distance between front tyre centres", lo=1.0, hi=4.0)
    rear_track_m: float = _f(1.9, "distance between rear tyre centres", lo=1.0, hi=4.0)
    front_tyre_width_m: float = _f(0.54, "front tyre contact width", lo=0.1, hi=1.5)
    rear_tyre_width_m: float = _f(0.65, "rear tyre contact width", lo=0.1, hi=1.5)
    mass_kg: float = _f(12000.0, "operating mass with ballast", lo=1000, hi=60000)
    max_steer_deg: float = _f(40.0, "largest front-wheel steering angle", lo=5, hi=60)


@dataclass(frozen=True)
class SiloConfig:
    """The silo this appliance is packing. The datum is the centre of the open end on the floor."""

    name: str = _f("Silo 1", "name shown to the driver")
    datum_lat_deg: float = _f(52.0, "latitude of the datum (WGS84)", lo=-90, hi=90)
    datum_lon_deg: float = _f(10.0, "longitude of the datum (WGS84)", lo=-180, hi=180)
    datum_h_m: float = _f(100.0, "ellipsoidal height of the datum", lo=-500, hi=9000)
    axis_azimuth_deg: float = _f(90.0, "direction from the open end into the silo, clockwise from true north", lo=0, hi=360)
    length_m: float = _f(30.0, "inside length along the axis", lo=5, hi=200)
    width_m: float = _f(10.0, "inside width between the walls", lo=2, hi=60)
    wall_height_m: float = _f(3.0, "wall height above the floor", lo=0.5, hi=8)
    wall_thickness_m: float = _f(0.25, "wall thickness", lo=0.05, hi=2)
    floor_slope_pct: float = _f(1.0, "floor rise per metre inwards from the open end, percent", lo=-10, hi=10)
    back_wall: bool = _f(True, "closed at the far end")
    cell_m: float = _f(0.1, "elevation grid cell size", lo=0.02, hi=1.0)
    margin_m: float = _f(3.0, "grid extends this far beyond the open end (ramp)", lo=0, hi=30)
    crop: str = _f("maize", "crop")
    density_kg_m3: float = _f(700.0, "bulk (fresh) density used for mass = volume x density", lo=100, hi=1500)


@dataclass(frozen=True)
class WebConfig:
    host: str = _f("0.0.0.0", "address the dashboard listens on")
    port: int = _f(8080, "dashboard HTTP port", lo=1, hi=65535)
    view3d_port: int = _f(8081, "viser 3D view port", lo=1, hi=65535)
    view3d: bool = _f(True, "serve the 3D view")
    ws_hz: float = _f(2.0, "dashboard WebSocket updates per second", lo=1, hi=20)


@dataclass(frozen=True)
class SimConfig:
    """Simulator settings for `symeterd demo` (ignored by `symeterd run`)."""

    scenario: str = _f("filling-day", "named scenario")
    seed: int = _f(1, "random seed (same seed, same bytes)", lo=0, hi=2**31 - 1)
    speed_kmh: float = _f(5.0, "tractor speed while packing", lo=0.5, hi=20)
    heap_height_m: float = _f(1.5, "height of the heap at the start", lo=0.0, hi=8)
    lidar_range_noise_m: float = _f(0.015, "1-sigma lidar range noise", lo=0, hi=1)
    gnss_rtk_std_m: float = _f(0.01, "1-sigma horizontal RTK fixed noise", lo=0, hi=10)
    imu_gyro_noise_dps: float = _f(0.05, "1-sigma gyro noise per sample", lo=0, hi=10)
    imu_acc_noise_mps2: float = _f(0.02, "1-sigma accelerometer noise per sample", lo=0, hi=10)
    imu_att_noise_deg: float = _f(0.05, "1-sigma roll/pitch noise of the IMU orientation output", lo=0, hi=10)
    imu_heading_noise_deg: float = _f(0.3, "1-sigma heading noise of the IMU orientation output", lo=0, hi=30)


LIDAR_NAMES = ("lidar", "lidar2")


@dataclass(frozen=True)
class Config:
    daemon: DaemonConfig = field(default_factory=DaemonConfig)
    lidar: LidarConfig = field(default_factory=LidarConfig)
    lidar2: LidarConfig = field(default_factory=lambda: LidarConfig(enabled=False, host="192.168.0.11"))
    imu: ImuConfig = field(default_factory=ImuConfig)
    gnss: GnssConfig = field(default_factory=GnssConfig)
    ntrip: NtripConfig = field(default_factory=NtripConfig)
    mounts: MountsConfig = field(default_factory=MountsConfig)
    tractor: TractorConfig = field(default_factory=TractorConfig)
    silo: SiloConfig = field(default_factory=SiloConfig)
    web: WebConfig = field(default_factory=WebConfig)
    sim: SimConfig = field(default_factory=SimConfig)
    source: str = "<defaults>"  # file the config was read from

    def lidars(self) -> list[tuple[str, LidarConfig, MountConfig]]:
        """(name, lidar, mount) of every fitted lidar; the name is also its [mounts.NAME]."""
        return [(name, getattr(self, name), getattr(self.mounts, name))
                for name in LIDAR_NAMES if getattr(self, name).enabled]

    def replace(self, **sections: Any) -> "Config":
        """A copy with whole sections or section fields replaced: replace(lidar={"port": 1})."""
        changes = {}
        for name, value in sections.items():
            current = getattr(self, name)
            if isinstance(value, dict):
                value = dataclasses.replace(current, **value)
            changes[name] = value
        return dataclasses.replace(self, **changes)


# --------------------------------------------------------------------------------------
# loading and validation


def _describe(value: Any) -> str:
    text = repr(value)
    if len(text) > 60:
        text = text[:57] + "..."
    return f"{text} ({type(value).__name__})"


def _expected_text(tp: type, md: dict) -> str:
    if md.get("choices"):
        return "one of " + ", ".join(repr(c) for c in md["choices"])
    names = {int: "an integer", float: "a number", str: "a string", bool: "true or false"}
    text = names.get(tp, tp.__name__)
    lo, hi = md.get("lo"), md.get("hi")
    if lo is not None and hi is not None:
        text += f" from {lo} to {hi}"
    elif lo is not None:
        text += f" >= {lo}"
    elif hi is not None:
        text += f" <= {hi}"
    return text


def _check_value(file: str, key: str, value: Any, tp: type, md: dict) -> Any:
    expected = _expected_text(tp, md)
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(file, key, _describe(value), expected)
    elif tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(file, key, _describe(value), expected)
    elif tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(file, key, _describe(value), expected)
        value = float(value)
        if not math.isfinite(value):
            raise ConfigError(file, key, _describe(value), expected + " (finite)")
    elif tp is str:
        if not isinstance(value, str):
            raise ConfigError(file, key, _describe(value), expected)
    if md.get("choices") is not None and value not in md["choices"]:
        raise ConfigError(file, key, _describe(value), expected)
    lo, hi = md.get("lo"), md.get("hi")
    if lo is not None and (value < lo or (md.get("lo_open") and value == lo)):
        raise ConfigError(file, key, _describe(value), expected)
    if hi is not None and value > hi:
        raise ConfigError(file, key, _describe(value), expected)
    return value


def _build(cls: type, data: Any, file: str, prefix: str, defaults: Any = None) -> Any:
    if not isinstance(data, dict):
        raise ConfigError(file, prefix, _describe(data), f"a table [{prefix}]")
    hints = get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.name != "source"}
    base = defaults if defaults is not None else cls()
    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        full = f"{prefix}.{key}" if prefix else key
        if key not in fields:
            known = ", ".join(sorted(fields))
            raise ConfigError(file, full, "an unknown key", f"one of: {known}")
        tp = hints[key]
        if dataclasses.is_dataclass(tp):
            kwargs[key] = _build(tp, value, file, full, getattr(base, key))
        else:
            kwargs[key] = _check_value(file, full, value, tp, fields[key].metadata)
    return dataclasses.replace(base, **kwargs)


def _cross_checks(cfg: Config, file: str) -> None:
    if cfg.lidar.end_step <= cfg.lidar.start_step:
        raise ConfigError(file, "lidar.end_step", str(cfg.lidar.end_step), f"a step greater than lidar.start_step ({cfg.lidar.start_step})")
    if cfg.lidar.max_range_m <= cfg.lidar.min_range_m:
        raise ConfigError(file, "lidar.max_range_m", str(cfg.lidar.max_range_m), f"more than lidar.min_range_m ({cfg.lidar.min_range_m})")
    if not cfg.lidar.enabled:
        raise ConfigError(file, "lidar.enabled", "false", "true: the primary lidar is needed to map")
    if cfg.ntrip.enabled:
        for key in ("host", "mountpoint"):
            if not getattr(cfg.ntrip, key):
                raise ConfigError(file, f"ntrip.{key}", "an empty string", "a value when ntrip.enabled = true")
    if cfg.gnss.rtcm_source == "ntrip" and not cfg.ntrip.enabled:
        raise ConfigError(file, "gnss.rtcm_source", "'ntrip'", "'ntrip' only with ntrip.enabled = true")


def parse_config(data: dict, file: str = "<memory>") -> Config:
    cfg = _build(Config, data, file, "")
    _cross_checks(cfg, file)
    return dataclasses.replace(cfg, source=file)


def load_config(path: str | Path) -> Config:
    path = Path(path)
    file = str(path)
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise ConfigError(file, "(file)", "no such file", "a readable config.toml") from None
    except OSError as exc:
        raise ConfigError(file, "(file)", f"an unreadable file ({exc.strerror})", "a readable config.toml") from None
    try:
        data = tomllib.loads(raw.decode("utf-8"))
    except UnicodeDecodeError as exc:
        raise ConfigError(file, "(file)", f"bytes that are not UTF-8 at offset {exc.start}", "a UTF-8 TOML file") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(file, "(syntax)", str(exc), "valid TOML") from None
    return parse_config(data, file)


def describe_schema() -> list[tuple[str, str, Any]]:
    """(key, description, default) for every leaf key: used by docs and tests."""
    out: list[tuple[str, str, Any]] = []

    def walk(cls: type, obj: Any, prefix: str) -> None:
        hints = get_type_hints(cls)
        for f in dataclasses.fields(cls):
            if f.name == "source":
                continue
            tp = hints[f.name]
            key = f"{prefix}.{f.name}" if prefix else f.name
            if dataclasses.is_dataclass(tp):
                walk(tp, getattr(obj, f.name), key)
            else:
                out.append((key, f.metadata.get("doc", ""), getattr(obj, f.name)))

    walk(Config, Config(), "")
    return out


__all__ = [
    "Config",
    "ConfigError",
    "DaemonConfig",
    "GnssConfig",
    "ImuConfig",
    "LidarConfig",
    "MountConfig",
    "MountsConfig",
    "NtripConfig",
    "SiloConfig",
    "SimConfig",
    "TractorConfig",
    "WebConfig",
    "describe_schema",
    "load_config",
    "parse_config",
]
