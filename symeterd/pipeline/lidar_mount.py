"""The lidar mount check and calibration (issue 17; docs/mapping.md, Lidar mount check).

Pure: fed the poses and the scans the mapping stage uses (``on_pose``, ``on_scan``), it keeps
a result in the self-tests' shape (``results()``, as :class:`~.selftest.SelfTests`) and an
estimate of the lidar's pitch, roll and height error (``estimate()``); a verdict is one
:class:`Event` (source ``"selftest"``, ``lidar_mount_ok`` / ``lidar_mount_failed``).

The reference is the ground the rear tyres stood on. Every RTK-fixed pose puts its two rear
tyre contacts (vehicle frame (0, ±track/2, 0): the origin is the rear-axle centre on the
ground) into a coarse map of contact heights with their times. A scan's returns in the rear
tyre tracks ahead of the tractor (within ``TRACK_BAND_M`` of a track's centre line), turned
into the site frame with the configured ``[mounts.lidar]`` and the pose of each beam, are
compared with the contact height of their cell when a tyre stood there *before* the lidar saw
it (at most ``WINDOW_S`` earlier: a reversing tractor sees the cells its tyres have just left,
the next forward run sees the previous reverse run's tracks). Comparing lidar returns with
ground the tyres had not yet pressed would read the loose layer's sinking as a mount error.

A mount error moves a vehicle-frame point p_V by (small angles, lidar origin t_L):

    pitch error δ:  δ · (a_pitch × (p_V − t_L)),  a_pitch = Rz(yaw) e_y
    roll error ε:   ε · (a_roll × (p_V − t_L)),   a_roll = Rz(yaw) Ry(pitch) e_x
    height error h: h · e_z

so a site height reads J · x too high, J = the site-z rows of R_SV times these columns and
x = configured − true. On level ground a pitch error reads −δ·d (d the point's distance ahead
of the lidar, 5.4 m for the shipped mount on level ground) and a roll error tilts the ground
line by ε·cos(pitch) across; a height error reads h everywhere. On level ground d is the same
for every point, so pitch and height are told apart only where the tractor pitches (the
heap's ramp, a pile's flanks: the same tracks seen from 5 m and 13 m). A weak prior
(``PRIOR_HEIGHT_M``: the height is the tape-measured one) gives the undetermined combination
to the pitch, and the message says so.

Per scan and track the median residual and the mean J are one sample; the estimate is a
robust (Huber) least-squares fit over the last ``MAX_SAMPLES`` samples (the counts scaled
down where only every ``SCAN_EVERY``-th scan is sampled, as live). The verdict:

* fail when a parameter the drive determined is beyond its tolerance by 2σ (``SIGMAS``) (pitch, height,
  the height error on level ground ``level_error_m``; the roll only from hard ground), the
  fix being the ``[mounts.lidar]`` lines of configured − x;
* pass when all determined ones are within it by 2σ (the roll and the pitch or the level
  error among them) after ``MIN_SAMPLES`` samples.

Two more references, with no rut offset, judged beside it (each fails on its own, its value
the fix): the lidar against itself where it reads the same ground from two places
(:mod:`.lidar_overlap`: pitch and roll, ``OVERLAP_TOL_DEG``) and the silo's side walls
(:mod:`.lidar_walls`: the yaw, ``YAW_TOL_DEG``).
"""

from __future__ import annotations

import math
from typing import Callable, Iterable

import numpy as np

from ..config import MountConfig, TractorConfig
from ..messages import Event, FixType, LidarScan, Pose, Severity
from .lidar_overlap import WINDOW_S as OVERLAP_WINDOW_S
from .lidar_overlap import OverlapSamples, fit_overlap
from .lidar_walls import MAX_POSE_YAW_STD_DEG, MIN_ABOVE_TRACTOR_M, WallSamples, fit_walls
from .pose_history import PoseHistory

CELL_M = 0.2  # contact-height map cell: a tyre track is 0.65 m wide
TRACK_BAND_M = 0.2  # lidar returns within this of a rear track's centre line
WINDOW_S = 60.0  # a contact this old or older is no reference (new layers, settling)
#: a calibration drive on hard ground: its figure of eight comes back over its lines after a lap
CALIBRATE_WINDOW_S = 600.0
AHEAD_MIN_M = 4.6  # returns nearer than this ahead of the rear axle are the tractor's own front
MAX_UP_M = 1.5  # returns further than this from the tractor's ground plane are no ground
MAX_RESIDUAL_M = 1.0  # a sample further off than this is a load tipped into the track meanwhile
MIN_POINTS = 5  # returns of a track in one scan that make a sample
MAX_CONTACT_STD_UP_M = 0.05  # contacts of poses less certain in height than this are not kept
MAX_SAMPLES = 20000  # the fit's window (two samples a scan: 4 min of overlap at 40 scans/s)
MIN_SAMPLES = 400  # samples (scan x track) before a verdict: 5 s of overlap
#: consecutive samples share their contact cells and the ground's texture: the fit's σ counts
#: this many samples as one independent sample (about 0.5 s of scans: 1.4 cm per scan at 5 km/h)
CORRELATED_SAMPLES = 20
LEVEL_ERROR_TOL_M = 0.04  # height error on level hard ground from the mount that fails the check
PITCH_TOL_DEG = 0.3
SIGMAS = 2.0  # beyond (fail) or within (pass) its tolerance by this many sigma
ROLL_TOL_DEG = 1.0
HEIGHT_TOL_M = 0.05
#: the same on forage: the tyres bridge the ruts the lidar sees afterwards (docs/mapping.md):
#: in the simulator the height reads 4-7 cm high and a fresh loose layer tilts the pitch by 1.4°
PITCH_FORAGE_TOL_DEG = 1.6
HEIGHT_FORAGE_TOL_M = 0.15
HARD_SHARE = 0.8  # the hard-ground tolerances when this share of the samples is on hard ground
LEVEL_ERROR_FORAGE_TOL_M = 0.15
DETERMINED_PITCH_STD_DEG = 0.4  # a parameter counts as determined by the drive below this 1-sigma
DETERMINED_ROLL_STD_DEG = 0.3
DETERMINED_HEIGHT_STD_M = 0.03
DETERMINED_LEVEL_STD_M = 0.013
#: calibrate prints a lidar parameter only when the drive determined it this well (1σ): the
#: commissioning target is 0.2° and 2 cm (issue 17)
CALIBRATE_PITCH_STD_DEG = 0.1
CALIBRATE_ROLL_STD_DEG = 0.1
CALIBRATE_HEIGHT_STD_M = 0.01
PRIOR_PITCH_DEG = 10.0  # 1-sigma priors of the error (configured - true)
PRIOR_ROLL_DEG = 10.0
PRIOR_HEIGHT_M = 0.05  # the installer measured the height with a tape
HUBER_M = 0.03  # residual scale of the robust fit (sinking, ruts, noise)
SOLVE_EVERY = 40  # samples between fits (the fit costs ~1 ms at MAX_SAMPLES)
#: the live check samples every 4th scan of a lidar (10 of 40 per second): consecutive scans
#: are 2.5 cm apart at 1 m/s and see the same ground and contact cells (CORRELATED_SAMPLES:
#: 20 scans count as one independent sample), so the skipped ones add next to no information;
#: the sample counts above are scaled by the same factor, the fit's σ and the time to a verdict
#: stay what they are with every scan (tests/unit/test_lidar_mount.py). ``calibrate`` takes every scan.
SCAN_EVERY = 4
SOFT_ABOVE_FLOOR_M = 0.1  # a contact this far above the floor stands on forage
#: the lidar against itself (lidar_overlap.py: no rut offset, so tight on forage too): a pitch
#: or roll beyond this by 2σ fails; the fit counts once it has this many samples and σ below
#: ``OVERLAP_DETERMINED_DEG``. On the simulator's filling day a correct mount reads 0.2 ± 0.15°
#: of roll and 0.2 ± 0.2° of pitch after 90 s (docs/mapping.md)
OVERLAP_TOL_DEG = 0.5
OVERLAP_MIN_SAMPLES = 60
OVERLAP_DETERMINED_DEG = 0.6
#: the yaw from the side walls (lidar_walls.py): beyond this by 2σ fails
YAW_TOL_DEG = 1.2  # the filter's heading error reads as the lidar's yaw: on the filling day a correct mount read -0.95 ± 0.28° at 40 s, a height error -1.3°
WALLS_MIN_SAMPLES = 60
WALLS_DETERMINED_DEG = 0.4

OVERLAP_SEEN_BY = "its own readings of the same ground from two places"
NOT_SEPARATED = (" (level ground so far: the lidar cannot tell pitch from height; if the pitch was measured, "
                 "measure the lidar's height instead, or drive up the heap's ramp and read the fix again)")
TITLE = "Lidar mount (ground under the tyres)"
WAITING = "Waiting for the lidar to see tyre tracks the tractor has driven (drive forwards and reverse over the same track)."


def mount_jacobian(mount: MountConfig, p_V: np.ndarray) -> np.ndarray:
    """∂p_V/∂(pitch_rad, roll_rad, z_m) of vehicle-frame points ``p_V`` (N, 3) -> (N, 3, 3)
    [point, axis, parameter] (module docstring)."""
    cy, sy = math.cos(math.radians(mount.yaw_deg)), math.sin(math.radians(mount.yaw_deg))
    cp, sp = math.cos(math.radians(mount.pitch_deg)), math.sin(math.radians(mount.pitch_deg))
    a_pitch = np.array([-sy, cy, 0.0])
    a_roll = np.array([cy * cp, sy * cp, -sp])
    v = np.asarray(p_V, dtype=float) - mount.position_m()
    J = np.empty(v.shape + (3,))
    J[:, :, 0] = np.cross(a_pitch, v)
    J[:, :, 1] = np.cross(a_roll, v)
    J[:, :, 2] = (0.0, 0.0, 1.0)
    return J


class ContactHeights:
    """Heights and times of the rear tyres' contacts on a coarse map (site x, y cells)."""

    def __init__(self, cell_m: float = CELL_M, window_ns: int = int(WINDOW_S * 1e9)):
        self.cell_m = cell_m
        self.window_ns = window_ns
        self._cells: dict[tuple[int, int], tuple[int, float, bool]] = {}
        self._pruned_ns = 0

    def __len__(self) -> int:
        return len(self._cells)

    def _keys(self, xy: np.ndarray) -> np.ndarray:
        return np.floor(np.asarray(xy, dtype=float) / self.cell_m).astype(np.int64)

    def add(self, t_ns: int, xyz: np.ndarray, soft: np.ndarray) -> None:
        for (i, j), z, s in zip(self._keys(xyz[:, :2]).tolist(), xyz[:, 2].tolist(), soft.tolist()):
            self._cells[(i, j)] = (t_ns, z, s)
        if t_ns - self._pruned_ns > self.window_ns:  # bounded: drop what no scan may use
            old = t_ns - self.window_ns
            self._cells = {k: v for k, v in self._cells.items() if v[0] >= old}
            self._pruned_ns = t_ns

    def lookup(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(t_ns, z, soft) of each point's cell; t_ns = -1 and z = NaN where no tyre stood."""
        keys = self._keys(xy).tolist()
        t = np.full(len(keys), -1, dtype=np.int64)
        z = np.full(len(keys), np.nan)
        soft = np.zeros(len(keys), dtype=bool)
        get = self._cells.get
        for n, k in enumerate(keys):
            hit = get((k[0], k[1]))
            if hit is not None:
                t[n], z[n], soft[n] = hit
        return t, z, soft


class LidarMountCheck:
    """The mount check of one lidar (``name``: its config section, ``lidar`` or ``lidar2``)."""

    def __init__(self, mount: MountConfig, tractor: TractorConfig | None = None, name: str = "lidar", *,
                 floor_z: Callable[[np.ndarray], np.ndarray] | None = None, window_s: float = WINDOW_S,
                 scan_every: int = SCAN_EVERY, inner: Callable[[np.ndarray], np.ndarray] | None = None,
                 walls=None):
        self.mount = mount
        self._floor_z = floor_z  # site (E, N) -> floor height: contacts above it stand on forage
        # site (E, N) -> inside the walls, off their faces: where two readings of the ground are compared
        self._inner = inner
        # the lidar against itself (lidar_overlap.py); as long a memory as the contacts' where that is longer
        self.overlap = OverlapSamples(window_s=max(OVERLAP_WINDOW_S, window_s))
        self._overlap_est: dict | None = None
        # the side walls of this silo grid (a geo.SiloGrid; None: none to see): the yaw (lidar_walls.py)
        self.walls = WallSamples(walls) if walls is not None else None
        self._walls_est: dict | None = None
        self.name = name
        self.test_name = f"{name}_mount"
        tr = tractor or TractorConfig()
        self._half_track = 0.5 * tr.rear_track_m
        self._contacts = ContactHeights(window_ns=int(window_s * 1e9))
        self._R_VL = mount.rotation()
        self._t_L = mount.position_m()
        self._dirs: tuple | None = None  # (n, angle0, step) -> beam directions, vehicle frame
        self.scan_every = max(1, int(scan_every))  # the sample counts scale with it (SCAN_EVERY)
        self._offered = 0  # scans offered (on_scan)
        self._max_samples = MAX_SAMPLES // self.scan_every
        self._min_samples = MIN_SAMPLES // self.scan_every
        self._solve_every = max(1, SOLVE_EVERY // self.scan_every)
        self._J = np.zeros((self._max_samples, 4))
        self._r = np.zeros(self._max_samples)
        self._n = 0  # samples ever taken (ring index = n % _max_samples)
        self._since_solve = 0
        self._est: dict | None = None
        self._last: dict | None = None
        self._bad: list[str] = []  # what a failed check found off
        self._seen_by: list[str] = []  # what showed the failed check's error (the message)
        self._from_overlap: set[str] = set()  # of them, what the overlap of passes found (its value is the fix)
        self.scans_used = 0
        self._res = {"name": self.test_name, "title": TITLE if name == "lidar" else f"{TITLE} ({name})",
                     "state": "pending", "message": WAITING, "fix": ""}

    # ------------------------------------------------------------------ inputs

    def on_pose(self, pose: Pose) -> None:
        if pose.fix < FixType.RTK_FIXED or not (float(pose.pos_std_m[2]) <= MAX_CONTACT_STD_UP_M):
            return
        R = _rotation(pose.quat_wxyz)
        off = np.array([[0.0, self._half_track, 0.0], [0.0, -self._half_track, 0.0]])
        c = np.asarray(pose.position_m, dtype=float) + off @ R.T
        soft = (c[:, 2] - self._floor_z(c[:, :2]) > SOFT_ABOVE_FLOOR_M) if self._floor_z is not None else np.zeros(2, bool)
        self._contacts.add(int(pose.t_ns), c, soft)
        self.overlap.on_contacts(int(pose.t_ns), c[:, :2])

    def on_scan(self, scan: LidarScan, poses: PoseHistory, out: list) -> None:
        """One scan of this lidar, the pose history covering it (the mapper's)."""
        self._offered += 1
        n = scan.n_beams
        if (self._offered - 1) % self.scan_every or n == 0 or len(self._contacts) == 0:
            return
        d = self._beam_dirs(n, scan.angle0_rad, scan.angle_step_rad)
        r = np.asarray(scan.range_m, dtype=float)
        with np.errstate(invalid="ignore"):
            p = self._t_L + r[:, None] * d
            ground = np.isfinite(r) & (p[:, 0] > AHEAD_MIN_M) & (np.abs(p[:, 2]) < MAX_UP_M)
            wall = (np.isfinite(r) & (p[:, 0] > self._t_L[0]) & (p[:, 2] > MIN_ABOVE_TRACTOR_M)
                    if self.walls is not None and (self._offered - 1) % SCAN_EVERY == 0 else np.zeros(n, bool))
        gidx = np.flatnonzero(ground | wall)
        if np.count_nonzero(ground) < 2 * MIN_POINTS:
            return
        p_V = p[gidx]
        t = scan.t_ns + np.round(scan.beam_dt_ns * gidx).astype(np.int64)
        smp = poses.sample(t)
        if not smp.valid.all():
            return
        p_S = smp.position_m + np.einsum("nij,nj->ni", smp.rotation, p_V)
        w = wall[gidx]
        if np.any(w):
            self.walls.add_scan(p_S[w], p_V[w], smp.rotation[w], self._t_L, float(np.max(smp.att_std_rad[w, 2])))
        g = ground[gidx]
        p_V, p_S, t, R = p_V[g], p_S[g], t[g], smp.rotation[g]
        J = np.einsum("nj,njk->nk", R[:, 2, :], mount_jacobian(self.mount, p_V))  # site-z rows
        inner = self._inner(p_S[:, :2]) if self._inner is not None else np.ones(len(p_S), bool)
        # the same ground from two places: only from poses whose heading is known (as the walls'):
        # a standing start's magnetic heading, a few degrees off, turns the scan line on the heap
        # and read as a lidar roll of 1.7° on a correct installation (bench/installations.py)
        heading_known = float(np.max(smp.att_std_rad[g, 2])) <= math.radians(MAX_POSE_YAW_STD_DEG)
        if heading_known and np.any(inner) and (self._offered - 1) % SCAN_EVERY == 0:  # every scan adds next to nothing (lidar_overlap.py)
            self.overlap.add_scan(int(scan.t_ns), p_S[inner], J[inner], p_V[inner, 1], float(np.median(smp.pos_std_m[g, 2])))
        track = np.abs(np.abs(p_V[:, 1]) - self._half_track) < TRACK_BAND_M
        if np.count_nonzero(track) < 2 * MIN_POINTS:
            return
        p_V, p_S, J, t = p_V[track], p_S[track], J[track], t[track]
        t_c, z_c, soft = self._contacts.lookup(p_S[:, :2])
        ok = (t_c >= 0) & (t_c < t) & (t - t_c <= self._contacts.window_ns)
        if np.count_nonzero(ok) < MIN_POINTS:
            return
        res = p_S[:, 2] - z_c
        took = False
        for side in (p_V[:, 1] > 0, p_V[:, 1] < 0):
            k = ok & side
            if np.count_nonzero(k) < MIN_POINTS:
                continue
            rk = float(np.median(res[k]))
            if abs(rk) > MAX_RESIDUAL_M:
                continue
            self._add(np.append(J[k].mean(axis=0), np.mean(soft[k])), rk)
            took = True
        if took:
            self.scans_used += 1
        if self._since_solve >= self._solve_every:
            self._since_solve = 0
            self.estimate()  # one fit; the verdict reads it (self._last)
            if self._res["state"] == "pending":
                self._decide(int(scan.t_ns), out)
            elif self._res["state"] == "fail":
                self._refresh_fix()

    def _beam_dirs(self, n: int, angle0: float, step: float) -> np.ndarray:
        key = (n, angle0, step)
        if self._dirs is None or self._dirs[0] != key:
            th = angle0 + step * np.arange(n)
            self._dirs = (key, np.stack([np.cos(th), np.sin(th), np.zeros(n)], axis=-1) @ self._R_VL.T)
        return self._dirs[1]

    def _add(self, J: np.ndarray, r: float) -> None:
        i = self._n % self._max_samples
        self._J[i] = J
        self._r[i] = r
        self._n += 1
        self._since_solve += 1

    # ------------------------------------------------------------------ the fit

    def _solve(self) -> None:
        J, r = self.overlap.samples()
        self._overlap_est = fit_overlap(J, r, blocks=self.overlap.pose_blocks()) if len(r) >= OVERLAP_MIN_SAMPLES else None
        if self.walls is not None:
            J, r = self.walls.samples()
            self._walls_est = (fit_walls(J, r, pose_yaw_std_rad=self.walls.pose_yaw_std_rad())
                               if len(r) >= WALLS_MIN_SAMPLES else None)
        m = min(self._n, self._max_samples)
        if m < 3:
            return
        self._est = fit_mount_error(self._J[:m], self._r[:m], self.scan_every)

    def estimate(self) -> dict | None:
        self._solve()
        self._last = self._estimate()
        return self._last

    def _estimate(self) -> dict | None:
        """The mount as the lidar sees it: configured and estimated pitch, roll and height with
        1-sigma, which of them the drive determined, the height error of the map the
        difference makes on level ground and its 1-sigma, the samples used (None before any);
        JSON-ready."""
        e = self._est
        if e is None:
            return None
        m = self.mount
        x, sd = e["x"], e["sd"]
        return {
            "lidar": self.name,
            "configured": {"pitch_deg": m.pitch_deg, "roll_deg": m.roll_deg, "z_m": m.z_m},
            "pitch_deg": round(m.pitch_deg - math.degrees(x[0]), 3), "pitch_std_deg": round(math.degrees(sd[0]), 3),
            "roll_deg": round(m.roll_deg - math.degrees(x[1]), 3), "roll_std_deg": round(math.degrees(sd[1]), 3),
            "z_m": round(m.z_m - float(x[2]), 4), "z_std_m": round(float(sd[2]), 4),
            "level_error_m": round(e["level_error_m"], 4), "level_error_std_m": round(e["level_error_std_m"], 4),
            "level_dz_dpitch_m": round(e["level_dz_dpitch_m"], 3), "level_on_hard_ground": e["n_hard"] >= self._min_samples,
            "determined": e["determined"], "samples": e["n"], "samples_hard": e["n_hard"],
            "overlap": self._overlap_estimate(),
            "walls": self._walls_estimate(),
        }

    def _walls_estimate(self) -> dict | None:
        """The yaw the side walls give (lidar_walls.py), with 1σ, whether determined, and the
        sideways offset fitted with it; None before ``WALLS_MIN_SAMPLES``."""
        w = self._walls_est
        if w is None:
            return None
        sd = math.degrees(w["sd"][0])
        return {"yaw_deg": round(self.mount.yaw_deg - math.degrees(w["x"][0]), 3), "yaw_std_deg": round(sd, 3),
                "determined": sd < WALLS_DETERMINED_DEG, "offset_m": round(float(w["x"][1]), 3),
                "samples": w["n"], "rms_m": round(w["rms_m"], 4)}

    def _overlap_estimate(self) -> dict | None:
        """The pitch and roll the lidar's readings of the same ground from different places
        give (lidar_overlap.py), with 1σ and which of them are determined; None before
        ``OVERLAP_MIN_SAMPLES``."""
        o = self._overlap_est
        if o is None:
            return None
        m = self.mount
        sd = [math.degrees(v) for v in o["sd"]]
        return {"pitch_deg": round(m.pitch_deg - math.degrees(o["x"][0]), 3), "pitch_std_deg": round(sd[0], 3),
                "roll_deg": round(m.roll_deg - math.degrees(o["x"][1]), 3), "roll_std_deg": round(sd[1], 3),
                "determined": {"pitch": sd[0] < OVERLAP_DETERMINED_DEG, "roll": sd[1] < OVERLAP_DETERMINED_DEG},
                "samples": o["n"], "rms_m": round(o["rms_m"], 4)}

    # ------------------------------------------------------------------ verdict

    def fix_lines(self, e: dict | None = None, bad: list[str] | None = None) -> str:
        """The ``[mounts.NAME]`` lines that fix what is off (``bad``, of :meth:`_verdicts`; all of
        pitch, roll and height without): the estimate of each; a level error with the pitch not
        yet told from the height goes to the pitch (the height was measured)."""
        e = e or self.estimate()
        if e is None:
            return ""
        m = self.mount
        bad = ["pitch", "roll", "height"] if bad is None else bad
        vals = {}
        o = e.get("overlap")
        if "pitch" in bad or "level" in bad:
            p = e["pitch_deg"]
            if "pitch" in self._from_overlap and o is not None:
                p = o["pitch_deg"]  # the lidar against itself: no rut offset
            elif "pitch" not in bad and not e["determined"]["pitch"] and e["level_dz_dpitch_m"]:
                p = m.pitch_deg - math.degrees(e["level_error_m"] / e["level_dz_dpitch_m"])
            vals["pitch_deg"] = f"{p:.1f}"
        if "roll" in bad:
            r = o["roll_deg"] if "roll" in self._from_overlap and o is not None else e["roll_deg"]
            vals["roll_deg"] = f"{r:.1f}"
        if "yaw" in bad and e.get("walls"):
            vals["yaw_deg"] = f"{e['walls']['yaw_deg']:.1f}"
        if "height" in bad:
            vals["z_m"] = f"{e['z_m']:.2f}"
        if not vals:
            return ""
        return f"set [mounts.{self.name}] " + ", ".join(f"{k} = {v}" for k, v in vals.items())

    def _verdicts(self, e: dict) -> tuple[list[str], bool]:
        """(what is beyond its tolerance, whether everything the drive determined is within)."""
        m, det = self.mount, e["determined"]
        hard = e["samples_hard"] >= HARD_SHARE * e["samples"]  # on forage: only gross errors (module constants)
        tests = [("roll", abs(m.roll_deg - e["roll_deg"]), e["roll_std_deg"], ROLL_TOL_DEG, det["roll"]),
                 ("pitch", abs(m.pitch_deg - e["pitch_deg"]), e["pitch_std_deg"],
                  PITCH_TOL_DEG if hard else PITCH_FORAGE_TOL_DEG, det["pitch"]),
                 ("height", abs(m.z_m - e["z_m"]), e["z_std_m"], HEIGHT_TOL_M if hard else HEIGHT_FORAGE_TOL_M,
                  det["height"]),
                 ("level", abs(e["level_error_m"]), e["level_error_std_m"],
                  LEVEL_ERROR_TOL_M if hard else LEVEL_ERROR_FORAGE_TOL_M, det["level"])]
        bad = [n for n, v, sd, tol, ok in tests if ok and v - SIGMAS * sd > tol]
        seen_by = ["the ground where the tyres stood"] if bad else []
        o = e.get("overlap")
        if o is not None:  # the lidar against itself (no rut offset): pitch and roll on forage too
            for n in ("pitch", "roll"):
                off = abs(getattr(m, f"{n}_deg") - o[f"{n}_deg"])
                if o["determined"][n] and off - SIGMAS * o[f"{n}_std_deg"] > OVERLAP_TOL_DEG:
                    if n not in bad or not hard:  # its value is the fix (on hard ground the tyres' is as good)
                        self._from_overlap.add(n)
                    if n not in bad:
                        bad.append(n)
                    if OVERLAP_SEEN_BY not in seen_by:
                        seen_by.append(OVERLAP_SEEN_BY)
        wl = e.get("walls")
        if wl is not None and wl["determined"] and abs(m.yaw_deg - wl["yaw_deg"]) - SIGMAS * wl["yaw_std_deg"] > YAW_TOL_DEG:
            bad.append("yaw")
            seen_by.append("the side walls (turned against the GNSS track)")
        self._seen_by = seen_by
        good = det["roll"] and (det["pitch"] or det["level"]) and all(  # roll: seen on hard ground
            v + SIGMAS * sd <= tol for n, v, sd, tol, ok in tests if ok)
        return bad, good

    def _decide(self, t_ns: int, out: list) -> None:
        e = self._last
        if e is None or e["samples"] < self._min_samples:
            if e is not None:
                self._res["message"] = WAITING + f" {e['samples']} of {self._min_samples} samples."
            return
        m = self.mount
        bad, good = self._verdicts(e)
        data = {k: e[k] for k in ("pitch_deg", "pitch_std_deg", "roll_deg", "roll_std_deg", "z_m", "z_std_m",
                                  "level_error_m", "samples")}
        seen = (f"pitch {e['pitch_deg']:.1f}° ± {e['pitch_std_deg']:.1f}, roll {e['roll_deg']:.1f}° ± "
                f"{e['roll_std_deg']:.1f}, height {e['z_m']:.2f} ± {e['z_std_m']:.2f} m")
        self._bad = bad
        if bad:
            fix = self.fix_lines(e, bad)
            if not e["determined"]["pitch"] and "pitch" not in self._from_overlap and ("pitch" in bad or "level" in bad):
                fix += NOT_SEPARATED
            msg = (f"The lidar does not fit {' nor '.join(self._seen_by or ['the ground'])} ({', '.join(bad)} off): "
                   f"[mounts.{self.name}] is wrong (configured pitch {m.pitch_deg:g}°, roll {m.roll_deg:g}°, "
                   f"height {m.z_m:g} m; the lidar says {seen}).")
            self._set(False, t_ns, msg, fix, out, data)
        elif good:
            self._set(True, t_ns, f"The lidar sees the ground where the tyres stood: lidar mount plausible ({seen}).",
                      "", out, data)
        else:
            self._res["message"] = WAITING + f" Not decided yet ({seen})."

    def _refresh_fix(self) -> None:
        """A failed check's fix follows the estimate as the drive adds geometry (the ramp tells
        pitch from height); the verdict itself stays."""
        e = self._last
        if e is None:
            return
        bad, _ = self._verdicts(e)
        self._bad = sorted(set(self._bad) | set(bad))  # what was off stays named
        fix = self.fix_lines(e, self._bad)
        if not e["determined"]["pitch"] and "pitch" not in self._from_overlap and ("pitch" in self._bad or "level" in self._bad):
            fix += NOT_SEPARATED
        self._res = {**self._res, "fix": fix}

    def _set(self, ok: bool, t_ns: int, message: str, fix: str, out: list, data: dict) -> None:
        self._res = {**self._res, "state": "pass" if ok else "fail", "message": message, "fix": fix}
        out.append(Event(int(t_ns), "selftest", f"lidar_mount_{'ok' if ok else 'failed'}",
                         Severity.INFO if ok else Severity.ERROR, message + (f" Fix: {fix}" if fix else ""),
                         {"test": self.test_name, "fix": fix, **data}))

    def results(self) -> list[dict]:
        """The check in the self-tests' shape, with ``estimate`` (the last :meth:`estimate`, None
        before one); read from any thread (dicts replaced whole, never changed in place)."""
        return [{**self._res, "estimate": self._last}]


def fit_mount_error(J: np.ndarray, r: np.ndarray, scan_every: int = 1) -> dict:
    """Robust least squares of r = J·x, x = (pitch rad, roll rad, height m: configured − true;
    the forage offset m), with the module's priors. Returns x, its 1-sigma, which parameters
    the data determined, and the height error the mount part makes on level ground (the
    samples on hard ground, or all) with its σ. ``scan_every``: the samples are of every so
    many scans (SCAN_EVERY: fewer samples, each less correlated with the next)."""
    min_samples = MIN_SAMPLES // scan_every
    correlated = CORRELATED_SAMPLES / scan_every
    prior = np.array([math.radians(PRIOR_PITCH_DEG), math.radians(PRIOR_ROLL_DEG), PRIOR_HEIGHT_M])
    P = np.diag(1.0 / prior ** 2)
    hard = J[:, 3] < 0.5
    J = J[:, :3]
    w = np.ones(r.size)
    x = np.zeros(3)
    s2 = HUBER_M ** 2
    for _ in range(5):  # iteratively reweighted (Huber)
        A = (J * w[:, None]).T @ J
        x = np.linalg.solve(A / s2 + P, (J * w[:, None]).T @ r / s2)
        e = r - J @ x
        s2 = max(float(np.sum(w * e * e) / max(np.sum(w), 1.0)), HUBER_M ** 2)
        a = np.abs(e) / (1.5 * math.sqrt(s2))
        w = np.where(a <= 1.0, 1.0, 1.0 / np.maximum(a, 1e-12))
    cov = np.linalg.inv(A / s2 / correlated + P)
    sd = np.sqrt(np.diag(cov))
    n_hard = int(np.count_nonzero(hard))
    Jm = (J[hard] if n_hard >= min_samples else J).mean(axis=0)
    level = float(Jm @ x)
    level_sd = float(math.sqrt(max(Jm @ cov @ Jm, 0.0)))
    # the roll from hard ground only: on forage the two tracks sink unequally (the gullies by
    # the walls, a lane beside a ridge) and would read as a roll of the lidar by up to 4°
    roll_ok = False
    if n_hard >= min_samples and n_hard < r.size:
        h = fit_mount_error(np.column_stack([J[hard], np.zeros(n_hard)]), r[hard], scan_every)
        x[1], sd[1], roll_ok = h["x"][1], h["sd"][1], h["determined"]["roll"]
    elif n_hard == r.size:
        roll_ok = bool(sd[1] < math.radians(DETERMINED_ROLL_STD_DEG))
    determined = {"pitch": bool(sd[0] < math.radians(DETERMINED_PITCH_STD_DEG)),
                  "roll": roll_ok,
                  "height": bool(sd[2] < DETERMINED_HEIGHT_STD_M),
                  "level": bool(level_sd < DETERMINED_LEVEL_STD_M)}
    return {"x": x, "sd": sd, "level_error_m": level, "level_error_std_m": level_sd, "level_dz_dpitch_m": float(Jm[0]),
            "n": int(r.size),
            "n_hard": n_hard, "determined": determined}


def _rotation(q) -> np.ndarray:
    w, x, y, z = (float(v) for v in q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def estimate_lidar_mount(messages: Iterable, mount: MountConfig, tractor: TractorConfig | None = None,
                         name: str = "lidar", *, floor_z: Callable[[np.ndarray], np.ndarray] | None = None,
                         events: list | None = None, window_s: float = CALIBRATE_WINDOW_S,
                         scan_every: int = 1, inner: Callable[[np.ndarray], np.ndarray] | None = None,
                         walls=None) -> dict | None:
    """`symeterd calibrate`'s lidar mount from a drive: ``messages`` are the recording's
    :class:`Pose` s and :class:`LidarScan` s (of lidar ``name``) in time order; the estimate
    (:meth:`LidarMountCheck.estimate`) plus the check's verdict, or None when the lidar never
    saw a track the tyres had driven. ``scan_every``: every scan (offline), or as the live check."""
    check = LidarMountCheck(mount, tractor, name, floor_z=floor_z, window_s=window_s, scan_every=scan_every,
                            inner=inner, walls=walls)
    poses = PoseHistory(8192)
    waiting: list[LidarScan] = []
    out: list = [] if events is None else events

    def ready(upto: int | None) -> None:
        keep = []
        for s in waiting:
            t_last = int(s.t_ns + round(s.beam_dt_ns * max(s.n_beams - 1, 0)))
            if upto is None or t_last <= upto:
                if poses.covers(int(s.t_ns), t_last):
                    check.on_scan(s, poses, out)
            else:
                keep.append(s)
        waiting[:] = keep

    for m in messages:
        if isinstance(m, Pose):
            if m.fix >= FixType.RTK_FLOAT and poses.add(m):
                check.on_pose(m)
                ready(int(m.t_ns))
        elif isinstance(m, LidarScan) and m.lidar == name:
            waiting.append(m)
    ready(poses.latest_t_ns)
    est = check.estimate()
    if est is None:
        return None
    if check.results()[0]["state"] == "pending":
        check._decide(poses.latest_t_ns or 0, out)  # on the estimate just made
    elif check.results()[0]["state"] == "fail":
        check._refresh_fix()
    r = check.results()[0]
    return {**est, "state": r["state"], "message": r["message"], "fix": r["fix"], "lines": calibrate_lines(est, mount)}


def calibrate_lines(est: dict, mount: MountConfig) -> list[str]:
    """``calibrate``'s ``[mounts.NAME]`` lines of an estimate: each parameter the drive
    determined to the commissioning target (1σ ≤ ``CALIBRATE_PITCH_STD_DEG`` /
    ``CALIBRATE_ROLL_STD_DEG`` / ``CALIBRATE_HEIGHT_STD_M``), with its 1σ; on level ground
    (pitch and height not told apart, the level error determined) the pitch that cancels the
    level error with the height as measured, said so; the rest left as configured, said so."""
    det = est["determined"]
    lines, left = [], []
    pitch_ok = det["pitch"] and est["pitch_std_deg"] <= CALIBRATE_PITCH_STD_DEG
    if pitch_ok:
        lines.append(f"pitch_deg = {est['pitch_deg']:.2f}    # ± {est['pitch_std_deg']:.2f}")
    elif det["level"] and est["level_dz_dpitch_m"]:
        sd = math.degrees(est["level_error_std_m"] / abs(est["level_dz_dpitch_m"]))
        if sd <= CALIBRATE_PITCH_STD_DEG:
            p = mount.pitch_deg - math.degrees(est["level_error_m"] / est["level_dz_dpitch_m"])
            lines += ["# level ground: pitch and height not told apart; the pitch with the height as measured (z_m)",
                      f"pitch_deg = {p:.2f}    # ± {sd:.2f}"]
        else:
            left.append("pitch_deg")
    else:
        left.append("pitch_deg")
    o = est.get("overlap")
    if (o is not None and o["roll_std_deg"] <= CALIBRATE_ROLL_STD_DEG
            and not (det["roll"] and est["roll_std_deg"] <= o["roll_std_deg"])):
        # the lidar against itself: every cell read from two places, not only the tyre tracks
        lines.append(f"roll_deg = {o['roll_deg']:.2f}    # ± {o['roll_std_deg']:.2f} (the same ground read twice)")
    elif det["roll"] and est["roll_std_deg"] <= CALIBRATE_ROLL_STD_DEG:
        lines.append(f"roll_deg = {est['roll_deg']:.2f}    # ± {est['roll_std_deg']:.2f}")
    else:
        left.append("roll_deg")
    if pitch_ok and det["height"] and est["z_std_m"] <= CALIBRATE_HEIGHT_STD_M:
        lines.append(f"z_m = {est['z_m']:.3f}    # ± {est['z_std_m']:.3f}")
    else:
        left.append("z_m")
    if left:
        lines.append(f"# {', '.join(left)}: not determined by this drive, left as configured")
    return lines


__all__ = ["SCAN_EVERY", "ContactHeights", "LidarMountCheck", "calibrate_lines", "estimate_lidar_mount", "fit_mount_error", "mount_jacobian"]
