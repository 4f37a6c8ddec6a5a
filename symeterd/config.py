"""config.toml -> frozen dataclasses.

Each section of the file is one dataclass below; each field declares its type, range and a
one-line description in ``metadata``. ``load_config`` checks every key against that schema
and raises :class:`ConfigError` naming the file, the key, what was found and what was
expected — the message a technician needs to fix the file.

This module imports only the standard library, numpy, ``messages`` and ``geo``: loading a
config loads no driver and no simulator. The checks that need a device's protocol or the
simulator live beside that knowledge and raise the same :class:`ConfigError`:
``symeterd.drivers.xsens.check_config`` (the IMU rate against its sample clock, its frames
against the baud rate) and ``symeterd.sim.scenario.check_config`` (``sim.scenario``); the
command line runs them before anything starts (``run``, ``demo``, ``check-config``).
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, get_type_hints

import numpy as np

from . import geo
from .messages import FixType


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
    snapshot_interval_s: float = _f(1800.0, "seconds between whole-grid snapshots stored in SQLite (the "
                                    "checkpoints hold the map between them; one is stored at every stop)", lo=0.5,
                                    hi=86400)
    checkpoint_s: float = _f(5.0, "seconds between checkpoints of the running session's map (changed tiles): "
                             "what a power cut can lose of the map work", lo=0.5, hi=600)
    resume_max_gap_s: float = _f(4 * 3600.0, "a session interrupted for longer (or until another day) is closed "
                                 "with its results at the next start instead of resumed", lo=0, hi=7 * 86400)
    keep_recordings_days: float = _f(14.0, "raw recordings under data_dir/recordings older than this are deleted "
                                     "(oldest first; also when free space falls below min_free_mb). Session "
                                     "results and final maps are kept", lo=0, hi=3650)
    publish_hz: float = _f(4.0, "map snapshots published per second to dashboard and 3D view", lo=0.2, hi=30)
    min_free_mb: float = _f(100.0, "free space kept on the data file system: below it snapshots, time series and "
                            "recordings stop (session records, loads and results are still written)", lo=0, hi=1e6)
    record: bool = _f(True, "record every byte to and from each device, and the decoded stream, while the daemon "
                      "runs: one MCAP file per run in data_dir/recordings (docs/recording.md); false = off")
    record_part_s: float = _f(600.0, "seconds of data per part of a recording (drive-<time>.mcap, then .p001.mcap "
                              "...): bounds the writer's memory and lets retention free space a part at a time",
                              lo=1, hi=86400)
    foxglove_port: int = _f(0, "the recording's decoded channels served live over the Foxglove WebSocket protocol "
                            "on 127.0.0.1:PORT (an installer's laptop through an SSH tunnel; docs/recording.md); "
                            "0 = off", lo=0, hi=65535)


@dataclass(frozen=True)
class LidarConfig:
    enabled: bool = _f(True, "this lidar is fitted (lidar2: a second lidar, off by default)")
    host: str = _f("192.168.0.10", "Hokuyo IP address (factory default 192.168.0.10, PROTOCOLS.md §1.1)")
    port: int = _f(10940, "Hokuyo TCP port (SCIP 2.0 over Ethernet uses 10940, PROTOCOLS.md §1.1)", lo=1, hi=65535)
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
    min_sats_used: int = _f(4, "a GGA fix from fewer satellites in use is taken as no fix (4 = a 3D solution)",
                            lo=0, hi=64)
    vertical_factor: float = _f(1.7, "vertical 1-sigma = factor x horizontal when GST is absent", lo=0.1, hi=10)

    def default_std_m(self, fix) -> float:
        """Horizontal 1-sigma of a fix of this type (a FixType) when GST is absent; NaN without a solution."""
        return {FixType.RTK_FIXED: self.std_rtk_fixed_m, FixType.RTK_FLOAT: self.std_rtk_float_m,
                FixType.DGPS: self.std_dgps_m, FixType.SINGLE: self.std_single_m}.get(fix, math.nan)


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

    def quat(self) -> np.ndarray:
        """Rotation sensor -> vehicle as a unit quaternion (w, x, y, z): qz(yaw) qy(pitch) qx(roll)."""
        return geo.mount_quat(self.roll_deg, self.pitch_deg, self.yaw_deg)

    def rotation(self) -> np.ndarray:
        """Rotation sensor -> vehicle as a 3x3 matrix (v_vehicle = R @ v_sensor)."""
        return geo.quat_to_matrix(self.quat())

    def position_m(self) -> np.ndarray:
        """The sensor's origin in the vehicle frame (m)."""
        return np.array([self.x_m, self.y_m, self.z_m], dtype=float)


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
    front_tyre_patch_m: float = _f(0.40, "front tyre contact patch length along the rolling direction (about wheel load / inflation pressure / contact width: docs/compaction.md)", lo=0.1, hi=1.5)
    rear_tyre_patch_m: float = _f(0.50, "rear tyre contact patch length along the rolling direction (pass counts and the simulator's tyres)", lo=0.1, hi=1.5)
    mass_kg: float = _f(12000.0, "operating mass without removable ballast (the ballast the driver enters, compaction.ballast_kg until then, is added to it)", lo=1000, hi=60000)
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
    cell_m: float = _f(0.05, "elevation grid cell size", lo=0.02, hi=1.0)
    margin_m: float = _f(3.0, "grid extends this far beyond the open end (ramp)", lo=0, hi=30)
    crop: str = _f("maize", "crop")
    density_kg_m3: float = _f(700.0, "bulk (fresh) density used for mass = volume x density", lo=100, hi=1500)


@dataclass(frozen=True)
class CompactionConfig:
    """Compaction advice, layers, density (docs/compaction.md). Layers < 6 in (15 cm): Holmes &
    Muck, Silage Density in Bunker and Bag Silos (UW 2002); >= 240 kg DM/m3: see
    target_dm_density_kg_m3; the pass count and the porosity limit are assumptions."""

    target_passes: int = _f(4, "tractor passes wanted on every layer (advice 'needs passes' below it)", lo=1, hi=50)
    max_layer_m: float = _f(0.15, "largest loose layer thickness before 'layer too thick', m", lo=0.02, hi=2.0)
    new_layer_threshold_m: float = _f(0.06, "surface rise above the last compacted surface that starts a new layer, m", lo=0.01, hi=1.0)
    not_packed_alert_min: float = _f(10.0, "alert when a spread area has had no pass for this many minutes", lo=0.5, hi=600)
    alert_min_area_m2: float = _f(1.0, "smallest area that raises a thick-layer or not-packed alert, m2", lo=0.01, hi=1000)
    layer_growth_window_s: float = _f(60.0, "a layer still grows when its surface rises again within this many s", lo=1, hi=3600)
    dm_fraction: float = _f(0.33, "crop dry-matter fraction until the operator enters one (maize for bunkers: 60-70 % moisture = DM 0.30-0.40, Saxe, UW Team Forage, Managing Forage in Bunker Silos)", lo=0.1, hi=0.9)
    solids_density_kg_m3: float = _f(1500.0, "particle density of forage dry matter for porosity, kg/m3 (assumption: a round value, no source verified)", lo=800, hi=2500)
    target_dm_density_kg_m3: float = _f(240.0, "target dry-matter density (maize), kg DM/m3 (15 lb DM/ft3: the 14-16 lb minimum of Ruppel 1992, per Lawrence, Progressive Dairy, Achieving and measuring silage density)", lo=50, hi=600)
    max_porosity: float = _f(0.40, "porosity above which the silage is flagged (assumption: no source verified; porosity as in Holmes & Muck, UW Team Forage, Packing Bunker and Pile Silos to Minimize Porosity)", lo=0.05, hi=0.95)
    density_height_sys_m: float = _f(0.01, "systematic height error of the map on cells whose surface moved in the session (the measured density's uncertainty: this x the moved area / the volume gain); the simulator's filling-day reads the heap top 1.4-2.3 cm low from 10-15 m (docs/compaction.md)", lo=0, hi=1)
    density_final_max_unseen_pct: float = _f(2.0, "measured density is final (not provisional) when the possible sinking of the area packed since the map last saw it is at most this share of the volume gain, %", lo=0, hi=100)
    nominal_load_t: float = _f(10.0, "nominal fresh mass of one load (count x nominal entry), t", lo=0.1, hi=100)
    ballast_kg: float = _f(0.0, "ballast added to tractor.mass_kg until the operator enters one, kg", lo=0, hi=30000)
    model_enabled: bool = _f(False, "show the modelled density (Muck & Holmes 2000 form); off until calibrated")
    model_a_kg_m3: float = _f(0.0, "model density = a + b*PF + c*H: intercept a, kg DM/m3 (calibrated, not published)", lo=-10000, hi=10000)
    model_b: float = _f(0.0, "slope b on PF, kg DM/m3 per PF unit (PF = W[kg]*sqrt(T[h/t]*D)/L[m])", lo=-1e6, hi=1e6)
    model_c_kg_m4: float = _f(0.0, "slope c on silage height H, kg DM/m3 per m", lo=-10000, hi=10000)


@dataclass(frozen=True)
class GuidanceConfig:
    """The next lane to pack and the driver's cue (symeterd/pipeline/guidance.py, docs/dashboard.md "Guidance")."""

    enabled: bool = _f(True, "compute the next lane and the cue at every snapshot")
    overlap: float = _f(0.5, "share of the lane width (outer tyre edge to outer tyre edge) the next lane overlaps the previous one; 0.5 lays the tyre strips of neighbouring lanes about side by side for a tractor whose half track is about 1.5 tyre widths (the default: 1.275 m apart)", lo=0.0, hi=0.9)
    wall_clearance_m: float = _f(0.35, "the outer tyre edges stay this far from the side walls", lo=0.0, hi=3.0)
    front_reach_m: float = _f(4.5, "rear axle to the front of the tractor (ballast), m: where the lane ends before the back wall", lo=1.0, hi=15.0)
    end_clearance_m: float = _f(0.8, "the tractor's front stops this far from the back wall", lo=0.0, hi=10.0)
    heap_min_m: float = _f(0.1, "a cell is on the heap when its surface is this far above the floor", lo=0.0, hi=3.0)
    done_share: float = _f(0.95, "a lane is done when this share of its cells has the target passes", lo=0.5, hi=1.0)
    end_tolerance_m: float = _f(1.0, "the direction turns when the tractor is this close to the lane's end", lo=0.1, hi=10.0)
    on_line_cm: float = _f(10.0, "cross-track offsets within this are on the line (no steering cue)", lo=1.0, hi=100.0)
    done_show_s: float = _f(6.0, "'lane done' stays on the screen this long", lo=1.0, hi=60.0)


@dataclass(frozen=True)
class MappingConfig:
    """Scans -> points -> elevation grid -> volume (docs/mapping.md)."""

    k_sigma: float = _f(3.0, "a scan departing from a cell by more than this many sigma is a change candidate", lo=1.0, hi=20)
    confirm_scans: int = _f(2, "agreeing departing scans (this cell or a neighbour) that re-learn a cell", lo=1, hi=50)
    process_noise_m2_per_s: float = _f(1e-5, "random-walk variance added to each cell per second (a changing surface)", lo=0, hi=1)
    tyre_pass_var_m2: float = _f(4e-3, "height variance added to a cell when a tractor pass goes over it (the surface sinks under the tyres; 0 = off)", lo=0, hi=1)
    tyre_contact: bool = _f(False, "the tyres measure the surface they stand on: the ground plane of each RTK-fixed pose is fused into the cells their contact lines cross (docs/mapping.md, Tyre contacts; off until the tyres' height offset against the lidar is calibrated)")
    tyre_contact_std_m: float = _f(0.01, "1-sigma of a rear tyre's contact height besides the pose's own height error (suspension, vibration, the patch's unevenness)", lo=0.001, hi=1)
    tyre_contact_front_std_m: float = _f(0.02, "the same for a front tyre (the front axle swings about its centre: the tyre stands off the body's ground plane by the swing)", lo=0.001, hi=1)
    tyre_contact_calibration_cells: int = _f(300, "an axle's contacts are fused once this many cells seen by the lidar after a tyre crossed them have given its height offset (docs/mapping.md, Tyre contacts)", lo=1, hi=1000000)
    tyre_contact_window_cells: int = _f(20000, "the offset is the median of the axle's last this many such cells", lo=1, hi=1000000)
    tyre_contact_gate_m: float = _f(0.15, "a cell whose contact and lidar heights differ by more than this is not a sample (crop spread on it in between)", lo=0.005, hi=2)
    max_pose_std_up_m: float = _f(0.08, "scans whose pose vertical 1-sigma exceeds this are refused", lo=0.001, hi=10)
    max_pose_att_std_deg: float = _f(1.0, "scans whose roll/pitch 1-sigma exceeds this are refused", lo=0.001, hi=45)
    dust_jump_m: float = _f(0.5, "a return nearer than both neighbours by this much is dust and dropped (0 = off)", lo=0, hi=30)
    body_x_min_m: float = _f(-1.0, "tractor body mask: returns inside this vehicle-frame box are dropped (rear)", lo=-20, hi=20)
    body_x_max_m: float = _f(4.0, "tractor body mask: front", lo=-20, hi=20)
    body_half_width_m: float = _f(1.3, "tractor body mask: half width (0 = no mask)", lo=0, hi=10)
    body_z_min_m: float = _f(0.3, "tractor body mask: bottom (above the ground under the tractor)", lo=-2, hi=10)
    body_z_max_m: float = _f(3.5, "tractor body mask: top", lo=-2, hi=10)
    wall_margin_m: float = _f(0.2, "band inside the walls where only the lower envelope of points counts", lo=0, hi=2)
    wall_tol_m: float = _f(0.15, "wall band: points above the nearest interior cell by more than this are wall", lo=0, hi=2)
    gap_fill_m: float = _f(0.15, "volume: unhit gaps up to about twice this wide are interpolated from neighbours (reported)", lo=0, hi=2)
    grid_batch_scans: int = _f(16, "scans fused into the grid together (one kernel call per batch, scan by scan; snapshots flush the batch)", lo=1, hi=64)
    float_var_factor: float = _f(4.0, "RTK-float scans: their pose variance is multiplied by this (down-weighted, not refused)", lo=1, hi=100)
    hold_scans_until_checked: bool = _f(True, "scans wait (the last 15 s of each lidar) for the start-up mount checks, the IMU gravity test (1 s at rest) and heading test (1 s of straight driving), before they reach the map: fused once they pass, discarded if one fails (docs/commissioning.md)")


@dataclass(frozen=True)
class WebConfig:
    host: str = _f("0.0.0.0", "address the dashboard listens on")
    port: int = _f(8080, "dashboard HTTP port", lo=1, hi=65535)
    view3d_port: int = _f(8081, "viser 3D view port", lo=1, hi=65535)
    view3d: bool = _f(True, "serve the 3D view")
    ws_hz: float = _f(2.0, "dashboard WebSocket updates per second", lo=1, hi=20)
    view3d_host: str = _f("127.0.0.1", "address the 3D view (viser) listens on: loopback, so the tablet reaches it "
                          "only through the dashboard's /view3d/ path, behind the pairing (docs/security.md)")
    trust_loopback: bool = _f(True, "requests from this machine itself (127.0.0.0/8, ::1: the appliance's own "
                              "command line, a kiosk browser, the tests) need no pairing")
    allow_unpaired_view: bool = _f(False, "browsers that are not paired may watch the dashboard (read only: "
                                   "every change still needs a paired tablet)")
    allowed_hosts: str = _f("", "extra host names the dashboard answers to, separated by commas (e.g. "
                            "\"symeter-cab.local\"); loopback, this machine's name and the address a tablet "
                            "connected to are always allowed")
    max_body_kib: int = _f(64, "largest request body accepted, KiB (larger: 413, not read)", lo=1, hi=65536)
    ws_max_clients: int = _f(8, "dashboard WebSockets served at once (each 3D view counts apart)", lo=1, hi=1000)
    ws_queue_frames: int = _f(8, "messages waiting for one slow tablet before the oldest are dropped", lo=2, hi=256)
    ws_stall_s: float = _f(10.0, "a tablet whose one message takes longer to get through is disconnected "
                           "(its place freed)", lo=0.5, hi=600)
    tls_cert_file: str = _f("", "certificate (PEM, its chain after it) the dashboard serves HTTPS with; empty: plain "
                            "HTTP. Set with tls_key_file (docs/security.md, \"HTTPS\")")
    tls_key_file: str = _f("", "the certificate's private key (PEM), readable by the service user only")


@dataclass(frozen=True)
class ButtonConfig:
    """The cab's push button (symeterd/button.py, docs/installation.md): short press starts a session, long press stops it."""

    backend: str = _f("none", "where the button is read: none, evdev (an input event device, e.g. a USB button typing a key) or gpio (a GPIO line)", choices=("none", "evdev", "gpio"))
    device: str = _f("/dev/symeter-button", "evdev: the input event device (udev symlink, systemd/99-symeter.rules; or /dev/input/by-id/...)")
    key: str = _f("KEY_ENTER", "evdev: the key the button types (a Linux key name: KEY_ENTER, KEY_SPACE, BTN_0, ...)")
    chip: str = _f("/dev/gpiochip0", "gpio: the GPIO chip device")
    line: int = _f(17, "gpio: the line offset on that chip (the button between it and ground)", lo=0, hi=4095)
    active_low: bool = _f(True, "gpio: the line reads low while pressed (button to ground)")
    bias: str = _f("pull-up", "gpio: the line's bias resistor", choices=("pull-up", "pull-down", "disabled", "as-is"))
    long_press_s: float = _f(3.0, "holding the button this long stops the session (a shorter press starts one; a bump never stops it)", lo=0.5, hi=30)
    debounce_s: float = _f(0.03, "presses shorter than this are contact bounce and ignored (gpio: also the kernel's debounce period)", lo=0, hi=0.5)
    retry_s: float = _f(5.0, "a missing button device is tried again this often", lo=0.5, hi=600)


#: a tractor's name on the fleet's topics (docs/fleet.md): one MQTT topic level, no wildcards
TRACTOR_NAME_RE = r"^[A-Za-z0-9_-]{1,32}$"


@dataclass(frozen=True)
class FleetConfig:
    """Several tractors on one silo over MQTT (symeterd/fleet/, docs/fleet.md); off by default."""

    enabled: bool = _f(False, "share this tractor's map deltas with the other tractors of the silo through an MQTT 5 broker (the local map stays this tractor's own: it works alone when the link drops)")
    tractor: str = _f("", "this tractor's name on the silo's topics, unique among the tractors (letters, digits, _ and -, up to 32)")
    broker_host: str = _f("127.0.0.1", "the MQTT broker (Mosquitto): a yard gateway, or the tractor that runs it")
    broker_port: int = _f(1883, "the broker's port (8883 is the usual one with TLS)", lo=1, hi=65535)
    username: str = _f("", "the broker user of this appliance (empty: the tractor's name)")
    password_file: str = _f("", "file holding the broker user's password (one line; readable by the daemon only)")
    tls_ca_file: str = _f("", "CA certificate (PEM) of a broker off the tractor: TLS on when set; empty: plain TCP (a broker on this machine or the yard's own network)")
    silo_uid: str = _f("", "the silo's name on the topics; empty: derived from [silo]'s datum and dimensions, so tractors configured for the same silo meet")
    publish_s: float = _f(2.0, "seconds between rounds of changed tiles sent (docs/fleet.md: the link's load)", lo=0.1, hi=60)
    height_deadband_mm: float = _f(5.0, "a surface tile is sent again at the next round once a cell moved by more than this and by more than 3 sigma of what was sent", lo=0, hi=1000)
    refine_s: float = _f(10.0, "a surface tile's refinements (cells newly seen, moves within their noise but beyond height_deadband_mm, a variance changed twofold) are sent at most this often", lo=0, hi=600)
    session_expiry_s: int = _f(86400, "how long the broker keeps this tractor's session (its subscriptions and queued messages) while it is away", lo=0, hi=30 * 86400)
    reconnect_max_s: float = _f(10.0, "cap of the reconnect back-off", lo=0.1, hi=600)
    keepalive_s: int = _f(15, "MQTT keepalive: a dead link is noticed within about 1.5 times this", lo=5, hi=3600)
    member_expiry_s: float = _f(30.0, "another tractor not heard from for this long is stale: greyed on the map, no longer counted as packing the silo, its lane free again", lo=1, hi=3600)


@dataclass(frozen=True)
class TrueMounts:
    """``[sim.true_mounts.NAME]``: where the simulated sensor NAME really sits, when the installer
    mounted it differently from ``[mounts.NAME]`` (same keys; a key not given is the configured
    one). Only the simulator reads it: the daemon maps with ``[mounts]``. Kept as the given
    keys, so a config whose ``[mounts]`` is replaced later still simulates the right mounts."""

    given: tuple[tuple[str, tuple[tuple[str, float], ...]], ...] = ()

    def keys(self, name: str) -> dict[str, float]:
        """The keys given for ``[sim.true_mounts.NAME]`` (empty: the sensor sits as configured)."""
        return dict(next((kv for n, kv in self.given if n == name), ()))

    @classmethod
    def of(cls, **mounts: dict[str, float]) -> "TrueMounts":
        """From ``{name: {key: value}}`` (tests and benches; the loader checks what a file gives)."""
        return cls(tuple((n, tuple(sorted(kv.items()))) for n, kv in sorted(mounts.items()) if kv))


@dataclass(frozen=True)
class SimConfig:
    """Simulator settings for `symeterd demo` (ignored by `symeterd run`)."""

    scenario: str = _f("filling-day", "named scenario (`symeterd demo --list-scenarios`)")
    seed: int = _f(1, "random seed (same seed, same bytes)", lo=0, hi=2**31 - 1)
    speed_kmh: float = _f(5.0, "tractor speed while packing", lo=0.5, hi=20)
    start_standstill_s: float = _f(0.0, "the tractor stands still this long at the start (s; 0 = the scenario's own: 5 s, the calibration drive's 20 s)", lo=0, hi=3600)
    apron_turn_radius_m: float = _f(0.0, "before its drive plan the tractor drives a full circle of this radius on the apron in front of the silo (it comes in from the yard: heading changes let the localizer learn the accelerometer bias); 0 = starts at the plan", lo=0, hi=20)
    heap_height_m: float = _f(1.5, "height of the heap at the start", lo=0.0, hi=8)
    drive: str = _f("plan", "what the simulated tractor drives: plan (its scripted packing plan) or cue (the dashboard's guidance cue: the next lane, its direction and end)", choices=("plan", "cue"))
    lidar_range_noise_m: float = _f(0.015, "1-sigma lidar range noise up to 10 m: the UTM-30LX-EW sheet's accuracy +-30 mm read as 2 sigma", lo=0, hi=1)
    gnss_rtk_std_m: float = _f(0.01, "1-sigma horizontal RTK fixed noise", lo=0, hi=10)
    imu_gyro_noise_dps_rthz: float = _f(0.05, "gyro white-noise density (deg/s/sqrt(Hz)); per sample this times sqrt(imu.rate_hz); MTi-28A: Xsens MT0100P rev. N, Table 1", lo=0, hi=10)
    imu_acc_noise_mps2_rthz: float = _f(0.002, "accelerometer white-noise density (m/s^2/sqrt(Hz)); per sample this times sqrt(imu.rate_hz); MTi-28A: Xsens MT0100P rev. N, Table 1", lo=0, hi=10)
    imu_att_noise_deg: float = _f(0.05, "1-sigma roll/pitch white noise of the IMU orientation output (angular resolution, MT0100P rev. N section 4.2)", lo=0, hi=10)
    imu_heading_noise_deg: float = _f(0.05, "1-sigma heading white noise of the IMU orientation output (angular resolution, MT0100P rev. N section 4.2)", lo=0, hi=30)
    imu_tilt_static_error_deg: float = _f(0.5, "1-sigma roll/pitch error of the IMU orientation output, drawn once per run (static accuracy, MT0100P rev. N section 4.2)", lo=0, hi=10)
    imu_heading_static_error_deg: float = _f(1.0, "1-sigma heading error of the IMU orientation output, drawn once per run (static accuracy in a homogeneous field, MT0100P rev. N section 4.2)", lo=0, hi=30)
    lidar_range_noise_far_m: float = _f(0.025, "1-sigma lidar range noise beyond 10 m: the UTM-30LX-EW sheet's accuracy +-50 mm read as 2 sigma", lo=0, hi=1)
    lidar_grazing_max_deg: float = _f(85.0, "beams hitting more obliquely than this from the surface normal return nothing", lo=45, hi=90)
    lidar_dust_prob: float = _f(2e-4, "probability per beam of a spurious return from dust", lo=0, hi=0.5)
    gnss_float_std_m: float = _f(0.15, "1-sigma horizontal error of RTK float (correlated, 10 s)", lo=0, hi=10)
    gnss_single_std_m: float = _f(1.5, "1-sigma horizontal error of a single-point fix (correlated, 30 s)", lo=0, hi=50)
    multipath_zone_m: float = _f(1.5, "GNSS antenna closer than this to a wall: RTK float (multipath)", lo=0, hi=10)
    gnss_float_after_s: float = _f(5.0, "correction age after which the rover falls back to RTK float", lo=0.5, hi=120)
    gnss_single_after_s: float = _f(15.0, "correction age after which the rover falls back to single", lo=1, hi=600)
    gnss_refix_s: float = _f(3.0, "RTK float time after corrections return before the fix is regained", lo=0, hi=120)
    gnss_jumps_per_h: float = _f(1.0, "rate of position jumps (wrong ambiguity fix)", lo=0, hi=3600)
    imu_mag_disturbance_deg: float = _f(6.0, "magnetic heading error at a steel-reinforced wall face", lo=0, hi=90)
    imu_mag_disturbance_range_m: float = _f(2.0, "e-folding distance of that disturbance from the wall", lo=0.1, hi=20)
    imu_dynamic_tilt_gain: float = _f(0.3, "roll/pitch output error per unit of horizontal acceleration / g (low-passed 2 s)", lo=0, hi=2)
    engine_vibration_scale: float = _f(1.0, "engine vibration of the tractor body (docs/simulator.md) times this; 0 = none", lo=0, hi=10)
    truth_surface_interval_s: float = _f(30.0, "ground truth: true surface saved this often", lo=1, hi=3600)
    truth_pose_hz: float = _f(100.0, "ground truth: vehicle pose rate", lo=100, hi=1000)
    truth_history_s: float = _f(3600.0, "ground truth: simulated seconds of pose, surface and volume history kept (older records dropped, so a day-long demo stays in bounded memory); truth.npz of a longer headless run holds the last this many seconds", lo=0, hi=86400)
    rtcm_capture: str = _f("gnss/gpsd/ublox-zed-f9t-rtcm3.log", "real RTCM capture replayed by the demo's NTRIP caster (relative to the shared data dir)")
    declination_error_deg: float = _f(0.0, "the site's true magnetic declination minus imu.magnetic_declination_deg: the simulated IMU's magnetometer and heading follow the true one (an installer's wrong declination; 0 = the configured one is right)", lo=-180, hi=180)
    true_mounts: "TrueMounts" = field(default_factory=lambda: TrueMounts(), metadata={"doc": "", "mount_overrides": True})


@dataclass(frozen=True)
class LocalizationConfig:
    """Error-state Kalman filter (docs/localization.md): noise densities, gates, ZUPT, self-tests."""

    estimator: str = _f("eskf", "eskf = error-state Kalman filter (IMU + GNSS, docs/localization.md); simple = the IMU's own attitude + GNSS position, constant velocity between fixes (fallback)", choices=("eskf", "simple"))
    gravity_mps2: float = _f(9.81, "local gravity magnitude used to remove gravity from the accelerometer", lo=9.7, hi=9.9)
    earth_rate: bool = _f(True, "include the Earth's rotation in the attitude propagation")
    gyro_noise_dps_rthz: float = _f(0.05, "gyro white-noise density (deg/s/sqrt(Hz)): the MTi-28A's 0.05 (Xsens MT0100P rev. N, Table 1); the cab's rocking at idle (0.16 deg/s per sample, an oscillation that integrates away) is not added", lo=1e-5, hi=10, lo_open=True)
    acc_noise_mps2_rthz: float = _f(0.01, "accelerometer white-noise density (m/s^2/sqrt(Hz)): the MTi-28A's own 0.002 (MT0100P rev. N, Table 1) x 5 for what the mechanisation leaves unmodelled; the engine vibration at the mount (0.3 m/s^2 per 100 Hz sample at idle, 11-54 Hz) is a bounded oscillation that integrates away, not a velocity random walk: as one (0.03) it hid the GNSS's view of the tilt (docs/localization.md, 'Tilt with the MTi-28A')", lo=1e-5, hi=10, lo_open=True)
    gyro_bias_rw_dps_rts: float = _f(0.004, "gyro bias random walk (deg/s/sqrt(s)): MT0100P rev. N gives no in-run figure; 0.24 deg/s in an hour keeps inside its bias stability of 1 deg/s (Table 1), the simulator's figure", lo=0, hi=10)
    acc_bias_rw_mps2_rts: float = _f(0.0002, "accelerometer bias random walk (m/s^2/sqrt(s)): 0.012 m/s^2 in an hour, inside the bias stability of 0.02 m/s^2 (MT0100P rev. N, Table 1), the simulator's figure", lo=0, hi=10)
    init_gyro_bias_std_dps: float = _f(0.25, "initial 1-sigma of the gyro bias: the MTi's turn-on repeatability +-0.5 deg/s (Xsens knowledge base, 'Bias repeatability of gyroscopes') read as 2 sigma", lo=1e-4, hi=10)
    init_acc_bias_std_mps2: float = _f(0.05, "initial 1-sigma of the accelerometer bias: 2.5 x the MTi-28A's bias stability 0.02 m/s^2 (MT0100P rev. N, Table 1), so that the turns' evidence is not held back by the prior (the datasheet 0.02 itself: pitch 0.18 instead of 0.11 deg on filling-day seed 1, docs/localization.md)", lo=1e-4, hi=10)
    init_heading_std_deg: float = _f(5.0, "initial 1-sigma of the heading taken from the IMU orientation", lo=0.01, hi=180)
    init_static_s: float = _f(0.3, "standstill needed to level from gravity at start-up (the tilt is refined by the zero-velocity updates that follow)", lo=0.1, hi=30)
    level_refine_s: float = _f(2.0, "if that first standstill lasts this long, roll, pitch and gyro bias are levelled again from its longer means", lo=0.1, hi=60)
    fuse_imu_orientation: bool = _f(False, "fuse the MTi's own orientation output as a measurement (off: its roll/pitch carry dynamic errors under acceleration that cost the ESKF accuracy, docs/localization.md; the heading still initialises the filter)")
    imu_orientation_hz: float = _f(10.0, "rate at which the IMU orientation output is fused", lo=0.1, hi=100)
    imu_tilt_std_deg: float = _f(0.5, "1-sigma of the IMU's roll/pitch output as a measurement: static accuracy 0.5 deg (MT0100P rev. N, section 4.2; dynamic 2 deg RMS)", lo=0.001, hi=30)
    imu_heading_std_deg: float = _f(3.0, "1-sigma of the IMU's (magnetic) heading as a measurement: static accuracy 1 deg in a homogeneous field (MT0100P rev. N, section 4.2), widened for the silo's steel-reinforced walls", lo=0.001, hi=180)
    tilt_settled_acc_bias_std_mps2: float = _f(0.01, "the accelerometer bias counts as learnt (tilt settled) when its 1-sigma along x and y is below this (0.01 m/s^2 leaves about 0.06 deg of roll/pitch error); straight runs cannot learn it, a full turn does", lo=1e-4, hi=1)
    gnss_chi2_gate: float = _f(16.27, "chi-square gate of a 3-D GNSS position innovation (16.27 = 99.9 %)", lo=1, hi=1000)
    zupt_chi2_gate: float = _f(100.0, "chi-square gate of a zero-velocity update (velocity and angular rate, 6 DOF; the 99.9 % point is 22.46)", lo=1, hi=10000)
    nhc_chi2_gate: float = _f(50.0, "chi-square gate of the non-holonomic (no sideways speed) update, 1 DOF (the 99.9 % point is 10.83)", lo=1, hi=10000)
    imu_tilt_chi2_gate: float = _f(25.0, "chi-square gate of the IMU's roll/pitch output as a measurement, 2 DOF (the 99.9 % point is 13.82)", lo=1, hi=10000)
    imu_heading_chi2_gate: float = _f(10.83, "chi-square gate of the IMU's (magnetic) heading as a measurement, 1 DOF (10.83 = 99.9 %)", lo=1, hi=10000)
    gnss_confirm_count: int = _f(50, "consecutive consistent rejected fixes that confirm a persistent offset (50 = 5 s at 10 Hz: longer than a wrong RTK fix episode, 1-4 s)", lo=2, hi=1000)
    gnss_error_corr_s: float = _f(10.0, "correlation time of RTK float / DGPS / single position errors: their variance is inflated by 2 x this / fix interval (a wandering solution is not white noise); 0 = treat as white", lo=0, hi=600)
    gnss_max_age_s: float = _f(0.5, "fixes older than this relative to the IMU are dropped", lo=0.01, hi=10)
    nhc_std_mps: float = _f(0.05, "non-holonomic constraint 1-sigma (lateral/vertical speed of the rear axle); 0 = off", lo=0, hi=10)
    apron_climb_std_deg: float = _f(0.2, "on the apron (the hard yard in front of the open end, beyond [silo] margin_m) the rear axle rolls in the plane of the body: 1-sigma of its climb angle in the vehicle frame, a pitch reference that an accelerometer bias cannot imitate (docs/localization.md, 'Apron pitch'); an assumption for a concrete yard's joints and unevenness; 0 = off", lo=0, hi=10)
    cog_min_speed_mps: float = _f(0.8, "course over ground refines the heading above this speed", lo=0.1, hi=20)
    zupt_speed_mps: float = _f(0.05, "standstill when GNSS speed and filter speed are below this", lo=0, hi=2)
    zupt_gyro_dps: float = _f(1.0, "and the mean angular rate over 0.25 s is below this", lo=0, hi=30)
    zupt_acc_std_mps2: float = _f(0.5, "and the accelerometer spread over 0.25 s is below this", lo=0, hi=10)
    zupt_std_mps: float = _f(0.01, "1-sigma of a zero-velocity update", lo=1e-4, hi=1)
    selftest_pending_warn_s: float = _f(180.0, "a mount check (self-test) still waiting for its verdict this many seconds after the first data is a warning on the tablet (the installer is told what to drive)", lo=1, hi=86400)
    max_dead_reckoning_s: float = _f(15.0, "GNSS outage longer than this: poses are marked 'no fix'", lo=0.1, hi=600)
    estimate_lever_arm: bool = _f(False, "estimate the antenna lever arm online (3 extra states)")
    selftests: bool = _f(True, "run the start-up self-tests on live data")
    record: bool = _f(False, "older key: true records as daemon.record = true does (the MCAP recording calibrate reads)")
    gyro_range_dps: float = _f(300.0, "gyro measurement range; readings beyond it are clipped (MTi-28A standard: 300 deg/s, Xsens MTi/MTx user manual)", lo=10, hi=5000)
    acc_range_mps2: float = _f(50.0, "accelerometer measurement range; readings beyond it are clipped (MTi-28A53: 50 m/s^2, PROTOCOLS.md §2.1)", lo=5, hi=2000)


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
    button: ButtonConfig = field(default_factory=ButtonConfig)
    sim: SimConfig = field(default_factory=SimConfig)
    compaction: CompactionConfig = field(default_factory=CompactionConfig)
    guidance: GuidanceConfig = field(default_factory=GuidanceConfig)
    mapping: MappingConfig = field(default_factory=MappingConfig)
    localization: LocalizationConfig = field(default_factory=LocalizationConfig)
    fleet: FleetConfig = field(default_factory=FleetConfig)
    source: str = "<defaults>"  # file the config was read from

    def lidars(self) -> list[tuple[str, LidarConfig, MountConfig]]:
        """(name, lidar, mount) of every fitted lidar; the name is also its [mounts.NAME]."""
        return [(name, getattr(self, name), getattr(self.mounts, name))
                for name in LIDAR_NAMES if getattr(self, name).enabled]

    def true_mounts(self) -> MountsConfig:
        """The mounts the simulator's sensors really have: ``[mounts]`` with the keys of
        ``[sim.true_mounts.NAME]`` over them (the same as ``[mounts]`` when none are given)."""
        tm = self.sim.true_mounts
        return dataclasses.replace(self.mounts, **{
            f.name: dataclasses.replace(getattr(self.mounts, f.name), **tm.keys(f.name))
            for f in dataclasses.fields(MountsConfig) if tm.keys(f.name)})

    def replace(self, **sections: Any) -> "Config":
        """A copy with whole sections or section fields replaced: replace(lidar={"port": 1})."""
        changes = {}
        for name, value in sections.items():
            current = getattr(self, name)
            if isinstance(value, dict):
                value = dataclasses.replace(current, **value)
            changes[name] = value
        return dataclasses.replace(self, **changes)

    def with_overrides(self, origin: str, **sections: dict[str, Any]) -> "Config":
        """:meth:`replace` for values from outside the file (command-line options): each value
        is checked against the schema and the cross-checks run again; a :class:`ConfigError`
        names ``origin`` (e.g. "command line") instead of the file."""
        hints = get_type_hints(Config)
        for name, values in sections.items():
            cls = hints[name]
            fields = {f.name: f for f in dataclasses.fields(cls)}
            sub = get_type_hints(cls)
            for key, value in values.items():
                _check_value(origin, f"{name}.{key}", value, sub[key], fields[key].metadata)
        cfg = self.replace(**sections)
        _cross_checks(cfg, origin)
        return cfg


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


def expected_of(section: type, key: str) -> str:
    """What ``key`` of a section (a dataclass above) takes, in the words of :class:`ConfigError`
    ("a number from 5 to 200"): for a caller that reports a missing value."""
    f = next(f for f in dataclasses.fields(section) if f.name == key)
    return _expected_text(get_type_hints(section)[key], f.metadata)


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


#: keys that changed name or unit: what the loader tells a config that still has them
RENAMED_KEYS = {
    "sim.imu_gyro_noise_dps": "sim.imu_gyro_noise_dps_rthz, a density in deg/s/sqrt(Hz): the old per-sample sigma "
                              "divided by sqrt(imu.rate_hz) (0.5 per 100 Hz sample = 0.05)",
    "sim.imu_acc_noise_mps2": "sim.imu_acc_noise_mps2_rthz, a density in m/s^2/sqrt(Hz): the old per-sample sigma "
                              "divided by sqrt(imu.rate_hz) (0.02 per 100 Hz sample = 0.002)",
}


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
            if full in RENAMED_KEYS:
                raise ConfigError(file, full, "a key renamed", RENAMED_KEYS[full])
            known = ", ".join(sorted(fields))
            raise ConfigError(file, full, "an unknown key", f"one of: {known}")
        tp = hints[key]
        if fields[key].metadata.get("mount_overrides"):
            kwargs[key] = _build_true_mounts(value, file, full)
        elif dataclasses.is_dataclass(tp):
            kwargs[key] = _build(tp, value, file, full, getattr(base, key))
        else:
            kwargs[key] = _check_value(file, full, value, tp, fields[key].metadata)
    return dataclasses.replace(base, **kwargs)


def _build_true_mounts(data: Any, file: str, prefix: str) -> TrueMounts:
    """``[sim.true_mounts.NAME]`` tables: NAME one of ``[mounts]``'s, each key one of
    ``[mounts.NAME]``'s with its range."""
    if not isinstance(data, dict):
        raise ConfigError(file, prefix, _describe(data), f"tables [{prefix}.NAME] with NAME a sensor of [mounts]")
    names = [f.name for f in dataclasses.fields(MountsConfig)]
    mount_fields = {f.name: f for f in dataclasses.fields(MountConfig)}
    hints = get_type_hints(MountConfig)
    given: dict[str, dict[str, float]] = {}
    for name, table in data.items():
        full = f"{prefix}.{name}"
        if name not in names:
            raise ConfigError(file, full, "an unknown sensor", "one of: " + ", ".join(names))
        if not isinstance(table, dict):
            raise ConfigError(file, full, _describe(table), f"a table [{full}] with the keys of [mounts.{name}]")
        given[name] = {}
        for key, value in table.items():
            if key not in mount_fields:
                raise ConfigError(file, f"{full}.{key}", "an unknown key",
                                  f"one of the keys of [mounts.{name}]: " + ", ".join(mount_fields))
            given[name][key] = _check_value(file, f"{full}.{key}", value, hints[key], mount_fields[key].metadata)
    return TrueMounts.of(**given)


def _cross_checks(cfg: Config, file: str) -> None:
    for name in LIDAR_NAMES:
        lc = getattr(cfg, name)
        if lc.end_step <= lc.start_step:
            raise ConfigError(file, f"{name}.end_step", str(lc.end_step), f"a step greater than {name}.start_step ({lc.start_step})")
        if lc.max_range_m <= lc.min_range_m:
            raise ConfigError(file, f"{name}.max_range_m", str(lc.max_range_m), f"more than {name}.min_range_m ({lc.min_range_m})")
    if cfg.web.view3d and cfg.web.port == cfg.web.view3d_port:
        raise ConfigError(file, "web.view3d_port", str(cfg.web.view3d_port), f"a port other than web.port ({cfg.web.port})")
    m = cfg.mapping
    for axis in ("x", "z"):
        lo, hi = getattr(m, f"body_{axis}_min_m"), getattr(m, f"body_{axis}_max_m")
        if hi <= lo:
            raise ConfigError(file, f"mapping.body_{axis}_max_m", str(hi), f"more than mapping.body_{axis}_min_m ({lo})")
    if cfg.sim.gnss_single_after_s <= cfg.sim.gnss_float_after_s:
        raise ConfigError(file, "sim.gnss_single_after_s", str(cfg.sim.gnss_single_after_s),
                          f"more than sim.gnss_float_after_s ({cfg.sim.gnss_float_after_s})")
    if not cfg.lidar.enabled:
        raise ConfigError(file, "lidar.enabled", "false", "true: the primary lidar is needed to map")
    if cfg.ntrip.enabled:
        for key in ("host", "mountpoint"):
            if not getattr(cfg.ntrip, key):
                raise ConfigError(file, f"ntrip.{key}", "an empty string", "a value when ntrip.enabled = true")
    b = cfg.button
    if b.backend == "evdev" and not b.key.startswith(("KEY_", "BTN_")):
        raise ConfigError(file, "button.key", repr(b.key), "a Linux key name such as 'KEY_ENTER' or 'BTN_0'")
    if cfg.gnss.rtcm_source == "ntrip" and not cfg.ntrip.enabled:
        raise ConfigError(file, "gnss.rtcm_source", "'ntrip'", "'ntrip' only with ntrip.enabled = true")
    _check_fleet(cfg.fleet, file)
    _check_web_tls(cfg.web, file)
    if cfg.ntrip.enabled and cfg.gnss.rtcm_source != "ntrip":
        # an enabled caster that nothing reads: the installer expects corrections and gets none
        raise ConfigError(file, "gnss.rtcm_source", repr(cfg.gnss.rtcm_source),
                          "'ntrip' when ntrip.enabled = true (or set ntrip.enabled = false)")


def _check_web_tls(w: WebConfig, file: str) -> None:
    """Both files or neither; readable; a certificate and its key that belong together."""
    import ssl

    if not w.tls_cert_file and not w.tls_key_file:
        return
    for key, other in (("tls_cert_file", "tls_key_file"), ("tls_key_file", "tls_cert_file")):
        if not getattr(w, key):
            raise ConfigError(file, f"web.{key}", "an empty string",
                              f"a PEM file path: web.{other} is set, and HTTPS needs both (or neither: plain HTTP)")
    for key in ("tls_cert_file", "tls_key_file"):
        path = getattr(w, key)
        try:
            Path(path).read_bytes()
        except OSError as exc:
            raise ConfigError(file, f"web.{key}", f"{path!r}, which cannot be read ({exc})", "a readable PEM file") from None
    try:
        ssl.create_default_context(ssl.Purpose.CLIENT_AUTH).load_cert_chain(w.tls_cert_file, w.tls_key_file)
    except (ssl.SSLError, ValueError) as exc:
        raise ConfigError(file, "web.tls_cert_file", f"{w.tls_cert_file!r} with key {w.tls_key_file!r} ({exc})",
                          "a PEM certificate and the private key that belongs to it") from None


def _check_fleet(f: FleetConfig, file: str) -> None:
    import re

    if not f.enabled:
        return
    if not re.match(TRACTOR_NAME_RE, f.tractor):
        raise ConfigError(file, "fleet.tractor", repr(f.tractor),
                          "this tractor's name, 1 to 32 letters, digits, _ or - (fleet.enabled = true)")
    if f.silo_uid and not re.match(TRACTOR_NAME_RE, f.silo_uid):
        raise ConfigError(file, "fleet.silo_uid", repr(f.silo_uid), "empty, or 1 to 32 letters, digits, _ or -")
    if not f.password_file:
        raise ConfigError(file, "fleet.password_file", "an empty string",
                          "the file holding the broker password (fleet.enabled = true: the broker admits users only)")
    for key in ("password_file", "tls_ca_file"):
        path = getattr(f, key)
        if not path:
            continue
        try:
            text = Path(path).read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as exc:
            raise ConfigError(file, f"fleet.{key}", f"{path!r}, which cannot be read ({exc})",
                              "a readable file") from None
        if not text.strip():
            raise ConfigError(file, f"fleet.{key}", f"{path!r}, an empty file",
                              "the broker password on its first line" if key == "password_file" else "a PEM certificate")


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
            if f.metadata.get("mount_overrides"):
                continue  # optional tables, none by default (config.toml's [sim] comment says so)
            if dataclasses.is_dataclass(tp):
                walk(tp, getattr(obj, f.name), key)
            else:
                out.append((key, f.metadata.get("doc", ""), getattr(obj, f.name)))

    walk(Config, Config(), "")
    return out


__all__ = [
    "ButtonConfig",
    "CompactionConfig",
    "Config",
    "ConfigError",
    "DaemonConfig",
    "FleetConfig",
    "GnssConfig",
    "ImuConfig",
    "LidarConfig",
    "LocalizationConfig",
    "MappingConfig",
    "MountConfig",
    "MountsConfig",
    "NtripConfig",
    "SiloConfig",
    "SimConfig",
    "TractorConfig",
    "TrueMounts",
    "WebConfig",
    "describe_schema",
    "expected_of",
    "load_config",
    "parse_config",
]
