"""Start-up self-tests of the frame contract on live data (DESIGN §5; docs/localization.md).

Pure: fed the same messages as the localization filter (``update(msg, estimator, out)``),
they append :class:`Event` s (source ``"selftest"``) and keep a result per test for the
dashboard (``results()``). A failing test names the mount and the config line that fixes it.

* ``gravity``: while static (1 s by the standstill rule the filter uses, :mod:`.standstill`;
  while waiting, the result says what the rule still sees moving), the accelerometer's mean
  specific force, turned into the vehicle frame by ``[mounts.imu]``, must point up (within ``GRAVITY_TOL_DEG``; a tractor on
  a ramp is tilted by a few degrees, a wrong mount by tens). The roll/pitch that would make
  it point up are computed from the sensor-frame vector f: roll = atan2(f_y, f_z),
  pitch = atan2(−f_x, √(f_y² + f_z²)) (R = Rz Ry Rx, f = Rᵀ (0, 0, g) for a level vehicle).
* ``heading``: while driving straight (speed > ``HEADING_MIN_SPEED``, yaw rate small) the
  IMU's orientation heading, turned into the vehicle frame, must match the GNSS course over
  ground modulo 180° (reversing is normal driving, so a 180° error cannot be told apart from
  reversing here; the lever-arm test catches it in turns).
* ``lever_arm``: the configured antenna position is plausible (above the IMU's ground, less
  than 8 m from the rear axle) and, once driving with turns, a shadow filter that estimates
  the horizontal lever arm (``lever_arm_filter``, made by the factory the owner passes in:
  ``eskf.lever_arm_filter``; fed the same messages until the verdict) agrees with it: a difference beyond ``max(LEVER_TOL_M, 4σ)``
  fails, naming the lines to set. The GNSS innovations of the main filter are reported
  alongside (mean normalised innovation squared per fix; 3 expected for a 3-D position), and
  a mean beyond ``NIS_MAX_MEAN`` fails at once (a grossly wrong lever arm or IMU mount). A
  lever-arm error is invisible while driving straight or on a steady circle (there it equals
  a constant acceleration bias); it shows when the turn rate changes, and its forward part
  on ramps (the antenna's height then depends on it). Each horizontal axis is judged once its
  σ is below ``LEVER_DECIDE_STD_M``: an axis off by more than ``max(LEVER_TOL_M, 4σ)`` fails at
  once; an axis still unobserved after ``LEVER_UNVERIFIED_S`` of driving leaves the test
  pending with a ``warning`` ("cannot be verified without a turn"). It never passes while the
  main filter rejects more than ``REJECT_MAX_FRACTION`` of the fixes or has diverged, and
  fails when it rejects more than ``REJECT_FAIL_FRACTION`` of them.
* ``imu_tilt``: the bracket's tilt, which the 15° gravity test cannot see (a 3° bracket error
  tilts the map by decimetres across the silo), told apart from the slope of the ground (see
  :class:`TiltCheck`). Within ``TILT_TOL_DEG`` it passes.

Fixes are rotations: the mount that makes a test pass is computed as a rotation matrix (the
configured one corrected by the rotation the test measured) and printed as the Euler angles
of the config's convention (:func:`~symeterd.geo.rotation_to_mount_euler`), so near-singular
mounts (x up, z sideways) get a fix that, applied, passes. Every result carries
``pending_since_ns`` / ``elapsed_s`` (how long the test has waited) and ``warning`` (why a
pending test may never decide on the present driving, else "").
"""

from __future__ import annotations

import math
from typing import Callable

import numpy as np

from .. import geo
from ..config import LocalizationConfig
from ..messages import Event, FixType, GnssFix, ImuSample, Severity
# the tilt and declination checks and the lever-arm steps live in their own modules; their
# names are this module's too (the tests, the bench and eskf_aiding's notes import them here)
from .imu_mount_checks import (  # noqa: F401
    DECL_MAX_RATE_DPS, DECL_MAX_STD_DEG, DECL_MIN_DV_MPS, DECL_MIN_WINDOWS, DECL_MOUNT_TOL_DEG, DECL_WINDOW_FIXES,
    TILT_BIN_S, TILT_BINS, TILT_FIXED_SETTLE_S, TILT_LEVER_DIFF_DEG, TILT_MAX_GROUND_DEG, TILT_MAX_PITCH_RATE_DPS,
    TILT_MIN_SPEED_MPS, TILT_NHC_INDEPENDENT_S, TILT_NHC_KEPT, TILT_NHC_S, TILT_ROLL_WAIT_S, TILT_TOL_DEG,
    TILT_UNVERIFIED_S, DeclinationCheck, MainFilter, TiltCheck, tilt_is_lever_arm)
from .lever_arm_checks import (  # noqa: F401
    LEVER_DECIDE_STD_M, LEVER_GIVE_UP_S, LEVER_TILT_M, LEVER_TOL_M, LEVER_UNVERIFIED_S, LeverArmChecks, LeverArmFilter)
from .standstill import StandstillDetector

GRAVITY_TOL_DEG = 15.0
GRAVITY_STILL_SAMPLES = 100  # 1 s at the MTi's 100 Hz
# an accelerometer in g or raw counts reads far off; a calibrated one within a few per cent
GRAVITY_MAGNITUDE_TOL_MPS2 = 0.8
# steel-reinforced walls turn the magnetic heading by up to ~6° at the face (the lanes run
# 0.35 m off them): only a gross yaw mount error is named here; calibrate measures small ones
HEADING_TOL_DEG = 10.0
HEADING_MIN_SPEED = 0.5  # the course to ~2° per epoch with RTK (feed-out shuttles on the apron below 1 m/s)
HEADING_EPOCHS = 50  # straight epochs (not necessarily one run: the packing pattern's S-bends break runs)
#: scans wait for the heading (the start-up hold): an offset well inside the tolerance passes after
#: 1 s of straight driving (the gross errors it guards against are tens of degrees), the rest after 5 s
HEADING_QUICK_EPOCHS = 10
HEADING_QUICK_TOL_DEG = 5.0
#: the filter's heading is the output's until the GNSS course corrects it, within ~2 s of the first
#: straight epoch (−8.9° declination: −7.2° standing, −2.4° at 0.6 m/s, +0.1° 2 s later): scans
#: held from before then are dropped when the heading was found that far off (``discard_held``)
HEADING_SETTLE_S = 2.0
HEADING_DECL_WAIT_S = 60.0  # an offset beyond the tolerance waits this much driving for the increments ...
DECL_MAX_DEG = 20.0  # ... if a declination could be it (farmland's reach ±20°; the bench draws ±15°)
NIS_FIXES = 200
NIS_MAX_MEAN = 12.0  # 4x the expectation of a chi-square with 3 degrees of freedom
#: the main filter's rejected share of the GNSS fixes above which no mount test may pass ...
REJECT_MAX_FRACTION = 0.05
#: ... and above which the lever-arm test fails (single-epoch jumps are a few per cent at most)
REJECT_FAIL_FRACTION = 0.25
REJECT_WINDOW_FIXES = 100


#: what the dashboard calls each test, and what a pending one waits for
TITLES = {"gravity": "IMU mount (gravity at rest)", "heading": "IMU heading vs GNSS course",
          "lever_arm": "Antenna lever arm", "imu_tilt": "IMU bracket tilt (roll, pitch)"}
WAITING = {"gravity": "Waiting for 1 s standing still.",
           "heading": f"Waiting for {HEADING_EPOCHS / 10:.0f} s of straight driving above {HEADING_MIN_SPEED:g} m/s.",
           "lever_arm": "Waiting for driving (reversals, ramps or turns).",
           "imu_tilt": "Waiting for driving above 0.8 m/s."}
TEST_NAMES = ("gravity", "heading", "lever_arm", "imu_tilt")


def level_mount_from_gravity(f_s) -> tuple[float, float]:
    """(roll_deg, pitch_deg) of a mount that makes sensor-frame specific force ``f_s`` point up."""
    f = np.asarray(f_s, dtype=float)
    return math.degrees(math.atan2(f[1], f[2])), math.degrees(math.atan2(-f[0], math.hypot(f[1], f[2])))


def gravity_fix_rotation(f_s, r_mount) -> np.ndarray:
    """The mount (sensor -> vehicle rotation) closest to ``r_mount`` that turns the specific
    force at rest ``f_s`` (sensor frame) to the vehicle's up axis: the configured mount
    corrected by the smallest rotation that levels it; beyond 135° (upside down) first the half
    turn about the sensor's configured forward axis (a flipped bracket keeps its heading)."""
    r_mount = np.asarray(r_mount, dtype=float)
    f_v = r_mount @ np.asarray(f_s, dtype=float)
    c0 = np.eye(3)
    if f_v[2] < -math.cos(math.radians(45.0)) * float(np.linalg.norm(f_v)):
        # the half turn about the sensor's forward (else left) axis as configured, levelled
        for axis in (r_mount[:, 0], r_mount[:, 1]):
            h = np.array([axis[0], axis[1], 0.0])
            if np.linalg.norm(h) > 0.5:
                h /= np.linalg.norm(h)
                c0 = 2.0 * np.outer(h, h) - np.eye(3)
                break
    c = geo.rotation_between(c0 @ f_v, [0.0, 0.0, 1.0]) @ c0
    return c @ np.asarray(r_mount, dtype=float)


def mount_fix_text(section: str, r, yaw_deg: float) -> tuple[str, tuple[float, float, float]]:
    """"set [mounts.X] roll_deg = .., pitch_deg = .., yaw_deg = .." for the rotation ``r``."""
    e = geo.rotation_to_mount_euler(r, prefer_yaw_deg=yaw_deg)
    return (f"set [mounts.{section}] roll_deg = {e[0]:g}, pitch_deg = {e[1]:g}, yaw_deg = {e[2]:g}", e)


def median_mod_180_deg(offsets_deg) -> float:
    """The median of heading offsets known modulo 180° (in [−90, 90)), taken about their
    doubled-angle circular mean: offsets near ±90° (an IMU turned 90°) wrap from one end to the
    other, and a plain median of them can land anywhere, 0° among it."""
    x = np.radians(np.asarray(offsets_deg, dtype=float))
    c = 0.5 * math.atan2(float(np.sum(np.sin(2 * x))), float(np.sum(np.cos(2 * x))))
    r = (x - c + math.pi / 2) % math.pi - math.pi / 2
    m = math.degrees(c + float(np.median(r)))
    return (m + 90.0) % 180.0 - 90.0


def describe_up_axis(f_s) -> str:
    """Which sensor axis points up, in words ("+z", "-z", ...)."""
    f = np.asarray(f_s, dtype=float)
    i = int(np.argmax(np.abs(f)))
    return ("+" if f[i] > 0 else "-") + "xyz"[i]


class SelfTests(LeverArmChecks):
    """The four tests on ``[mounts]``. ``loc`` gives the gravity expected at rest (nominal
    without it) and the standstill rule's limits; ``lever_arm_filter`` makes the shadow filter
    of the lever-arm test (without it the test judges by the main filter's innovations alone)."""

    def __init__(self, mounts, loc=None, *, lever_arm_filter: Callable[[], LeverArmFilter] | None = None,
                 declination_deg: float = 0.0):
        self.mounts = mounts
        self._declination_cfg_deg = float(declination_deg)  # [imu] magnetic_declination_deg, for its fix
        self._decl = DeclinationCheck()
        self._gravity_mps2 = loc.gravity_mps2 if loc is not None else geo.GRAVITY_MPS2
        self._still = StandstillDetector.from_config(loc or LocalizationConfig())
        self._shadow = lever_arm_filter() if lever_arm_filter is not None else None
        self._moving_s = 0.0
        self._last_fix_t: int | None = None
        self._R_m = mounts.imu.rotation()
        self._res: dict[str, dict] = {k: self._pending(k, WAITING[k]) for k in TEST_NAMES}
        self._t0_ns: int | None = None
        self._t_ns: int | None = None
        self._head: list[float] = []
        self._head_first_ns: int | None = None  # the first straight epoch: the course starts correcting the heading
        self._nis_seen = 0
        self._nis_last: float | None = None
        self._lever_config_checked = False
        self._tilt = TiltCheck()
        self._tilt_shadow = TiltCheck()  # the same on the shadow filter, which estimates the lever arm
        self._tilt_s = 0.0
        self._fix_dt_s = 0.0  # time since the fix before the present one
        self._fixed_since_ns: int | None = None  # RTK fixed without a break since then
        self._health: list[tuple[int, int, int]] = []  # per fix: (used, rejected, diverged) deltas
        self._counts_last: tuple[int, int, int] | None = None

    @staticmethod
    def _pending(name: str, message: str, warning: str = "") -> dict:
        return {"name": name, "title": TITLES[name], "state": "pending", "message": message, "fix": "", "warning": warning}

    def results(self) -> list[dict]:
        res = [dict(v) for v in self._res.values()]
        t0 = self._t0_ns
        for r in res:
            if r["name"] == "gravity" and r["state"] == "pending":
                r["message"] = self._gravity_waiting()
            r["pending_since_ns"] = t0
            end = r.get("t_ns") if r["state"] != "pending" else self._t_ns
            r["elapsed_s"] = round((end - t0) * 1e-9, 1) if t0 is not None and end is not None else 0.0
        return res

    def _gravity_waiting(self) -> str:
        """Why the gravity test still waits, from the standstill rule's view of the last sample."""
        st = self._still
        if st.n == 0:
            return WAITING["gravity"] + " No IMU data yet."
        if st.still:
            return WAITING["gravity"] + f" Standing still for {st.run_n / GRAVITY_STILL_SAMPLES:.1f} s."
        return f"The IMU has not been still for 1 s: {st.why()}."

    def _set(self, name: str, ok: bool, t: int, message: str, fix: str, out: list, **data) -> None:
        self._res[name] = {"name": name, "title": TITLES[name], "state": "pass" if ok else "fail", "message": message,
                           "fix": fix, "warning": "", "t_ns": int(t),
                           **{k: data[k] for k in ("discard_held", "lever_estimated") if data.get(k)}}
        if data.get("discard_held") and self._head_first_ns is not None:
            # only what was held before the course had set the filter's heading is dropped
            self._res[name]["held_trusted_since_ns"] = self._head_first_ns + int(HEADING_SETTLE_S * 1e9)
        out.append(Event(int(t), "selftest", f"{name}_{'ok' if ok else 'failed'}",
                         Severity.INFO if ok else Severity.ERROR, message + (f" Fix: {fix}" if fix else ""),
                         {"test": name, "fix": fix, **data}))

    def _warn(self, name: str, t: int, message: str, warning: str, out: list) -> None:
        """A pending test that the present driving cannot decide: said once, as a warning."""
        if self._res[name].get("warning"):
            return
        self._res[name] = self._pending(name, message, warning)
        out.append(Event(int(t), "selftest", f"{name}_unverified", Severity.WARNING, f"{message} {warning}",
                         {"test": name, "warning": warning}))

    def update(self, msg, est: MainFilter | None, out: list) -> None:
        t = int(msg.t_ns) if hasattr(msg, "t_ns") else None
        if t is not None:
            self._t0_ns = t if self._t0_ns is None else self._t0_ns
            self._t_ns = t
        if self._shadow is not None:
            self._shadow.update(msg)
        if isinstance(msg, ImuSample):
            if self._res["gravity"]["state"] == "pending":
                self._gravity(msg, out)
            if self._res["heading"]["state"] == "pending" and est is not None:
                self._decl.add_imu(msg, self._R_m, est)
        elif isinstance(msg, GnssFix):
            self._still.add_speed(msg.t_ns, msg.speed_mps)
            # the epoch's share of time (≤ 1 s: a gap is no driving seen)
            self._fix_dt_s = min(max((msg.t_ns - self._last_fix_t) * 1e-9, 0.0), 1.0) if self._last_fix_t is not None else 0.0
            if self._last_fix_t is not None and math.isfinite(msg.speed_mps) and msg.speed_mps > 0.5:
                self._moving_s += (msg.t_ns - self._last_fix_t) * 1e-9
            self._last_fix_t = msg.t_ns
            if msg.fix != FixType.RTK_FIXED:
                self._fixed_since_ns = None
            elif self._fixed_since_ns is None:
                self._fixed_since_ns = msg.t_ns
            self._track_health(est)
            if not self._lever_config_checked:
                self._lever_config(msg.t_ns, out)
            if self._res["heading"]["state"] == "pending":
                if est is not None:
                    self._decl.add_fix(msg, est.yaw_rate_radps)
                self._heading(msg, est, out)
            if self._res["lever_arm"]["state"] == "pending":
                self._innovations(msg, est, out)
            if self._res["lever_arm"]["state"] == "pending":
                self._shadow_lever(msg, out)
            elif self._res["lever_arm"]["state"] == "fail" and not self._res["lever_arm"].get("lever_estimated"):
                self._lever_refine(msg, out)
            lev = self._res["lever_arm"]
            if lev["state"] == "pass" or (lev["state"] == "fail" and (lev.get("lever_estimated")
                                                                      or self._res["imu_tilt"]["state"] != "pending")):
                # decided: stop paying for it (failed on the innovations, it may still name the lever arm)
                self._shadow = None
            if (self._res["imu_tilt"]["state"] == "pending" and self._shadow is not None and self._shadow.initialised
                    and self._fixed_since_ns is not None and msg.t_ns - self._fixed_since_ns >= TILT_FIXED_SETTLE_S * 1e9):
                self._tilt_shadow.add(msg, self._shadow, self._fix_dt_s)  # on the same epochs as the main filter's (RTK fixed)
            if self._res["imu_tilt"]["state"] == "pending" and est is not None:
                self._imu_tilt(msg, est, out)

    # ---------------------------------------------------------------- the main filter's health

    def _track_health(self, est: MainFilter | None) -> None:
        c = getattr(est, "counters", None)
        if not c:
            return
        now = (int(c.get("gnss_used", 0)), int(c.get("gnss_jumps", 0)), int(c.get("diverged", 0)) + int(c.get("reinit", 0)))
        if self._counts_last is not None:
            self._health.append(tuple(a - b for a, b in zip(now, self._counts_last)))
            if len(self._health) > REJECT_WINDOW_FIXES:
                del self._health[0]
        self._counts_last = now

    def _rejected(self) -> tuple[float, int, bool]:
        """(rejected share of the fixes, fixes judged, diverged) over the last window."""
        used = sum(h[0] for h in self._health)
        rej = sum(h[1] for h in self._health)
        n = used + rej
        return (rej / n if n else 0.0), n, any(h[2] for h in self._health)

    def _filter_healthy(self) -> bool:
        frac, n, div = self._rejected()
        return n >= REJECT_WINDOW_FIXES // 2 and frac <= REJECT_MAX_FRACTION and not div

    # ---------------------------------------------------------------- gravity

    def _gravity(self, s: ImuSample, out: list) -> None:
        if s.acc_mps2 is None or s.gyro_radps is None:
            return
        a = np.asarray(s.acc_mps2, dtype=float)
        w = np.asarray(s.gyro_radps, dtype=float)
        if not (np.all(np.isfinite(a)) and np.all(np.isfinite(w))):
            return
        # the standstill rule in the configured vehicle frame, as the filter applies it (a wrong
        # mount turns the axes, not the rest)
        R = self._R_m
        st = self._still
        if not st.add_imu(s.t_ns, (R @ w).tolist(), (R @ a).tolist()) or st.run_n < GRAVITY_STILL_SAMPLES:
            return
        f_s = R.T @ np.array(st.run_mean_f)
        g = float(np.linalg.norm(f_s))
        t = s.t_ns
        if abs(g - self._gravity_mps2) > GRAVITY_MAGNITUDE_TOL_MPS2:
            self._set("gravity", False, t, f"Accelerometer reads {g:.2f} m/s² at rest instead of {self._gravity_mps2:g}: the IMU output "
                      "is not calibrated data in m/s².", "configure the MTi-28A output mode to calibrated data", out)
            return
        f_v = self._R_m @ f_s
        ang = math.degrees(math.acos(max(-1.0, min(1.0, f_v[2] / g))))
        m = self.mounts.imu
        if ang <= GRAVITY_TOL_DEG:
            self._set("gravity", True, t, f"Gravity points {ang:.1f}° from the vehicle's up axis at rest: IMU mount plausible.",
                      "", out, angle_deg=round(ang, 2))
            return
        fix, (roll, pitch, yaw) = mount_fix_text("imu", gravity_fix_rotation(f_s, self._R_m), m.yaw_deg)
        up = describe_up_axis(f_s)
        what = "upside down" if ang > 150 else f"rotated by {ang:.0f}° (its {up} axis points up)"
        self._set("gravity", False, t, f"IMU appears mounted {what}: gravity is {ang:.0f}° from the vehicle's up axis "
                  "with the configured [mounts.imu].", fix, out, angle_deg=round(ang, 1), up_axis=up,
                  roll_deg=roll, pitch_deg=pitch, yaw_deg=yaw)

    # ---------------------------------------------------------------- heading

    def _heading(self, f: GnssFix, est: MainFilter | None, out: list) -> None:
        q = est.imu_attitude if est is not None else None
        if q is None or not (math.isfinite(f.speed_mps) and math.isfinite(f.course_deg)) or f.speed_mps < HEADING_MIN_SPEED:
            return
        if abs(est.yaw_rate_radps) > math.radians(1.5):
            return  # straight driving only (the epochs need not be one run)
        _, _, yaw = geo.quat_to_euler(q)
        course_yaw = geo.azimuth_to_enu_yaw_rad(f.course_deg)
        d = math.degrees(float(yaw) - course_yaw)
        d = (d + 90.0) % 180.0 - 90.0  # modulo 180: reversing
        self._head.append(d)
        if self._head_first_ns is None:
            self._head_first_ns = int(f.t_ns)
        med = median_mod_180_deg(self._head)
        if len(self._head) < HEADING_EPOCHS and not (len(self._head) >= HEADING_QUICK_EPOCHS
                                                     and abs(med) <= HEADING_QUICK_TOL_DEG):
            return
        m = self.mounts.imu
        decl = self._declination_explains(med)
        if (decl is None and HEADING_TOL_DEG < abs(med) <= DECL_MAX_DEG and self._decl.heading_error_deg() is None
                and self._moving_s < HEADING_DECL_WAIT_S):
            # a declination or a yaw mount: the increments tell them apart once the tractor has
            # accelerated and braked a few times (nothing is fused meanwhile: the start-up hold)
            self._res["heading"]["message"] = (f"IMU heading is {med:.0f}° off the GNSS course: telling the magnetic "
                                               "declination from the yaw mount (waiting for speed changes).")
            return
        if decl is not None:
            err, sd = decl
            new = geo.wrap_deg(self._declination_cfg_deg + err)
            fix = f"set [imu] magnetic_declination_deg = {new:.1f}"
            # a pass: the yaw mount is right, and the filter's heading comes from the GNSS course once
            # driving (the output's heading only starts it): what was held before is dropped
            self._set("heading", True, f.t_ns, f"IMU heading is {med:.0f}° off the GNSS course, but the IMU's yaw mount agrees "
                      f"(within {abs(med - err):.1f}°): the magnetic declination is {err:+.1f}° (± {sd:.1f}°) off "
                      "[imu] magnetic_declination_deg (the map is not affected once driving).", fix, out,
                      offset_deg=round(med, 1), declination_error_deg=round(err, 2), declination_error_std_deg=round(sd, 2),
                      discard_held=True)
        elif abs(med) <= HEADING_TOL_DEG:
            e = self._decl.heading_error_deg()
            if e is not None and abs(e[0]) >= max(5.0, 3.0 * e[1]) and abs(med - e[0]) <= max(DECL_MOUNT_TOL_DEG, 2.0 * e[1]):
                new = geo.wrap_deg(self._declination_cfg_deg + e[0])  # within the tolerance, but a declination worth fixing
                self._set("heading", True, f.t_ns, f"IMU heading matches the GNSS course within {abs(med):.1f}° while driving "
                          f"straight; the magnetic declination looks {e[0]:+.1f}° (± {e[1]:.1f}°) off.",
                          f"set [imu] magnetic_declination_deg = {new:.1f}", out, offset_deg=round(med, 2),
                          declination_error_deg=round(e[0], 2), declination_error_std_deg=round(e[1], 2), discard_held=True)
                return
            # beyond the quick tolerance the filter's first heading (the output's, until the course takes
            # over) was that far off: the scans held from before the course set it are dropped (5°
            # puts a return 5.4 m ahead 0.47 m sideways)
            self._set("heading", True, f.t_ns, f"IMU heading matches the GNSS course within {abs(med):.1f}° while driving straight.",
                      "", out, offset_deg=round(med, 2), discard_held=abs(med) > HEADING_QUICK_TOL_DEG)
        else:
            # the mount turned about the vehicle's up axis by the offset (a rotation, not yaw_deg + offset:
            # for a tilted or flipped mount the two differ)
            fix, _ = mount_fix_text("imu", geo.quat_to_matrix(geo.mount_quat(0.0, 0.0, med)) @ self._R_m, m.yaw_deg)
            if abs(med) > 45.0:  # modulo 180°: the other candidate, if the test ran while reversing
                alt, _ = mount_fix_text("imu", geo.quat_to_matrix(geo.mount_quat(0.0, 0.0, med + 180.0)) @ self._R_m, m.yaw_deg)
                fix += f" (or {alt.removeprefix('set [mounts.imu] ')} if the tractor was reversing)"
            fix += "; or check imu.magnetic_declination_deg"
            self._set("heading", False, f.t_ns, f"IMU heading is {med:.0f}° off the GNSS course while driving straight: "
                      "the IMU's yaw mount (or the magnetic declination) is wrong.", fix, out, offset_deg=round(med, 1))

    def _declination_explains(self, offset_deg: float) -> tuple[float, float] | None:
        """(the output's heading error, its 1σ) when a heading offset beyond the tolerance is the
        declination's: the increments determine the output's error well, the filter is healthy
        and the yaw mount, with that error taken off, is within ``DECL_MOUNT_TOL_DEG``."""
        if abs(offset_deg) <= HEADING_TOL_DEG or abs(offset_deg) > DECL_MAX_DEG:
            return None
        e = self._decl.heading_error_deg()
        frac, n, div = self._rejected()
        if e is None or div or frac > REJECT_MAX_FRACTION:
            return None
        err, sd = e
        # the output's error well determined, clearly not zero, and the mount with it taken off within tolerance
        if sd > DECL_MAX_STD_DEG or abs(err) < 3.0 * sd or abs(offset_deg - err) > max(DECL_MOUNT_TOL_DEG, 2.0 * sd):
            return None
        return err, sd

    # ---------------------------------------------------------------- IMU tilt

    def _imu_tilt(self, f: GnssFix, est: MainFilter, out: list) -> None:
        tc = self._tilt
        blocked = [n for n in ("gravity", "heading") if self._res[n]["state"] == "fail"]
        if self._res["lever_arm"]["state"] == "fail" and self._res["lever_arm"].get("lever_estimated"):
            blocked.append("lever_arm")  # the main filter tilts with a wrong lever arm
        frac, n, div = self._rejected()
        if blocked or div or (n >= REJECT_WINDOW_FIXES // 2 and frac > REJECT_MAX_FRACTION):
            # a filter misled by a gross mount error has no tilt worth measuring
            why = f"the {' and '.join(blocked)} check fails" if blocked else "the main filter rejects GNSS fixes"
            self._res["imu_tilt"]["message"] = f"Waiting: {why}; the tilt is measured once that is fixed."
            return
        if self._fixed_since_ns is None or f.t_ns - self._fixed_since_ns < TILT_FIXED_SETTLE_S * 1e9:
            if self._tilt.pitch_error_deg() is None:
                self._res["imu_tilt"]["message"] = "Waiting for RTK fixed: the tilt is measured on it only."
            return
        if self._last_fix_t is not None and tc.add(f, est, self._fix_dt_s):
            self._tilt_s += self._fix_dt_s
        p = tc.pitch_error_deg()
        if p is None:
            return
        pitch, pitch_sd = p
        r = tc.roll_error_deg()
        roll = r[0] if r is not None else None
        bad = abs(pitch) > TILT_TOL_DEG or (roll is not None and abs(roll) > TILT_TOL_DEG)
        t = f.t_ns
        m = self.mounts.imu
        data = {"pitch_error_deg": round(pitch, 2), "pitch_error_std_deg": round(pitch_sd, 3),
                "roll_error_deg": None if roll is None else round(roll, 2)}
        if bad:
            if roll is None and self._tilt_s < TILT_ROLL_WAIT_S:
                return  # a moment for the roll, so that the fix names both
            cause = self._tilt_cause(pitch, pitch_sd, roll)
            if cause == "wait":
                return
            if cause == "lever_arm":
                self._lever_from_tilt(f, pitch, roll, out)
                return
            err = geo.quat_to_matrix(geo.mount_quat(roll or 0.0, pitch, 0.0))
            fix, e = mount_fix_text("imu", err @ self._R_m, m.yaw_deg)
            what = f"pitched {pitch:+.1f}°" + ("" if roll is None else f" and rolled {roll:+.1f}°")
            if roll is None:
                fix += " (the roll is not verified yet: it needs a turn on level ground)"
            self._set("imu_tilt", False, t, f"The IMU bracket is {what} more than [mounts.imu] says (the tractor's own "
                      "slope removed): the map would tilt.", fix, out, **data, roll_deg=e[0], pitch_deg=e[1], yaw_deg=e[2])
        elif roll is not None:
            if not self._filter_healthy():
                return
            self._set("imu_tilt", True, t, f"IMU bracket tilt within {TILT_TOL_DEG:g}° of [mounts.imu] (pitch "
                      f"{pitch:+.2f}°, roll {roll:+.2f}°).", "", out, **data)
        elif self._tilt_s > TILT_UNVERIFIED_S:
            self._warn("imu_tilt", t, f"IMU pitch agrees with [mounts.imu] ({pitch:+.2f}°).",
                       "The roll cannot be verified without a turn: drive a full circle on level ground (or stand "
                       "still facing the opposite way on the same spot).", out)

    def _tilt_cause(self, pitch: float, pitch_sd: float, roll: float | None) -> str:
        """"bracket", "lever_arm" or "wait": whether the shadow filter (the lever arm among its
        states) shares the main filter's tilt (:func:`tilt_is_lever_arm`)."""
        if self._shadow is None:
            return "bracket"  # the lever arm is verified (or given up): a tilt is the bracket's
        sp = self._tilt_shadow.pitch_error_deg()
        if sp is None:
            return "wait"
        sr = self._tilt_shadow.roll_error_deg()
        return "lever_arm" if tilt_is_lever_arm(pitch, pitch_sd, sp[0], sp[1], roll, None if sr is None else sr[0]) else "bracket"

    # ---------------------------------------------------------------- lever arm

    def _innovations(self, f: GnssFix, est: MainFilter | None, out: list) -> None:
        frac, n, div = self._rejected()
        if est is not None and n >= REJECT_WINDOW_FIXES and (frac > REJECT_FAIL_FRACTION or div):
            what = "diverged" if div else f"rejects {frac * 100:.0f} % of the GNSS fixes"
            self._set("lever_arm", False, f.t_ns, f"The main filter {what} while driving: the IMU mount or the antenna "
                      "lever arm is wrong (fix the failing IMU checks first).",
                      "run `symeterd calibrate` on a recorded drive and copy its [mounts.gnss] / [mounts.imu] lines", out,
                      rejected_fraction=round(frac, 3))
            return
        nis = est.recent_nis() if est is not None else None
        if not nis or not (math.isfinite(f.speed_mps) and f.speed_mps > 0.5):
            return
        self._nis_seen += 1
        if self._nis_seen < NIS_FIXES:
            return
        mean = float(np.mean(nis[-NIS_FIXES // 2:]))
        self._nis_last = mean
        if mean <= NIS_MAX_MEAN:
            if self._shadow is None and self._filter_healthy():  # no shadow filter: the innovations are the verdict
                self._set("lever_arm", True, f.t_ns, f"GNSS innovations agree with the receiver's accuracy (mean χ² {mean:.1f} "
                          "per fix, 3 expected): lever arm plausible.", "", out, mean_nis=round(mean, 2))
        else:
            self._set("lever_arm", False, f.t_ns, f"GNSS innovations are {mean / 3:.0f}× larger than the receiver's accuracy "
                      "while driving: the antenna lever arm or the IMU mount is wrong.",
                      "run `symeterd calibrate` on a recorded drive and copy its [mounts.gnss] / [mounts.imu] lines", out,
                      mean_nis=round(mean, 2))
