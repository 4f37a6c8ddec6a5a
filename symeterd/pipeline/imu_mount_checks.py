"""The IMU mount's finer checks on live data, apart from what the ground and the site do
(DESIGN §5; docs/localization.md, "Self-tests"): :class:`TiltCheck` (the bracket's roll and
pitch apart from the ground's slope) and :class:`DeclinationCheck` (the IMU output's heading
error apart from the yaw mount). Pure; :class:`~.selftest.SelfTests` feeds and judges them.
"""

from __future__ import annotations

import math
from collections import deque
from typing import Protocol

import numpy as np

from .. import geo
from ..messages import GnssFix, ImuSample

#: the declination apart from the yaw mount (:class:`DeclinationCheck`): velocity increments over
#: this many GNSS epochs, straight ones only (no antenna lever term), ...
DECL_WINDOW_FIXES = 10
DECL_MAX_RATE_DPS = 3.0
DECL_MIN_DV_MPS = 0.2  # ... a window counts when the GNSS velocity changed this much (accelerating, braking)
DECL_MIN_WINDOWS = 20
DECL_MAX_STD_DEG = 3.0  # the increments' angle must be this well determined to name a declination (2° typical at 15 s)
#: a heading offset is the declination's when the yaw mount, with the declination taken off, is within this
DECL_MOUNT_TOL_DEG = 3.0

#: the IMU tilt test (:class:`TiltCheck`)
#: a bracket tilt beyond this fails: the estimate's floor on a correct mount is 0.05° ± 0.1°, but
#: a lever arm 0.6 m wrong tilts the filter itself by 0.5° (docs/localization.md, "Self-tests")
TILT_TOL_DEG = 0.7
TILT_MIN_SPEED_MPS = 0.8  # the velocity's direction is measured to ~1° per epoch above this
TILT_MAX_PITCH_RATE_DPS = 1.0  # the body pitching (a ramp's foot or top): the rear axle leaves the body's x axis
TILT_NHC_S = 20.0  # seconds of driving (whatever the receiver's rate: 200 fixes at 10 Hz, 400 at 20 Hz)
#: fixes closer than this are not independent errors (the filter's velocity): the σ counts one per 0.1 s
TILT_NHC_INDEPENDENT_S = 0.1
TILT_NHC_KEPT = 3000  # the newest epochs (5 min at 10 Hz): a test left pending all day stays bounded
TILT_BINS = 12  # heading bins of 30° for the opposite-heading roll
TILT_BIN_S = 1.0  # seconds of driving in a bin (and in the opposite one)
TILT_MAX_GROUND_DEG = 6.0  # the opposite-heading roll uses level-ish ground only (not the ramp)
TILT_ROLL_WAIT_S = 30.0  # a pitch error waits this long for the roll, so the fix names both
TILT_UNVERIFIED_S = 150.0  # no roll after this much driving: a warning (needs a turn)
#: the tilt is measured on RTK fixed only, from this long after the fix came (back): an RTK float
#: error drifts over ~10 s and twice as much vertically (the walls' multipath), and the filter's
#: climb that follows it reads as a bracket pitch (+0.9° on a correct mount by the wall)
TILT_FIXED_SETTLE_S = 2.0
#: a lever arm wrong by 1 m tilts the main filter by ~1–2° (docs/localization.md, "Self-tests"); the shadow
#: filter, which estimates the lever arm, is not tilted by it. A tilt the shadow does not share is the
#: lever arm's once the two differ by this much (and by 3σ) and the shadow's is within TILT_TOL_DEG
TILT_LEVER_DIFF_DEG = 0.5


class MainFilter(Protocol):
    """What the heading, tilt and innovation tests read from the main filter (``EskfLocalizer``)."""

    counters: dict

    @property
    def imu_attitude(self) -> np.ndarray | None: ...

    @property
    def yaw_rate_radps(self) -> float: ...

    @property
    def body_rate_radps(self) -> np.ndarray: ...

    @property
    def vehicle_attitude(self) -> np.ndarray | None: ...

    def body_velocity_mps(self) -> np.ndarray | None: ...

    def recent_nis(self) -> list[float]: ...


def tilt_is_lever_arm(pitch_deg: float, pitch_sd_deg: float, shadow_pitch_deg: float, shadow_pitch_sd_deg: float,
                      roll_deg: float | None = None, shadow_roll_deg: float | None = None) -> bool:
    """Whether a tilt the main filter shows (beyond ``TILT_TOL_DEG``) is a wrong lever arm's: the
    shadow filter, which estimates the lever arm, does not share it. A bracket tilt tilts both
    alike (filling day: 1° pitch, main 0.97°, shadow 0.97°; 3.5°/3.5°: 3.10°/3.41°), a lever arm
    1 m wrong the main one only (main −1.67°, shadow +0.06°; main +1.21°, shadow −0.02°)."""
    d_sd = 3.0 * math.hypot(pitch_sd_deg, shadow_pitch_sd_deg)
    pitch_lever = (abs(shadow_pitch_deg) <= TILT_TOL_DEG
                   and abs(pitch_deg - shadow_pitch_deg) > max(TILT_LEVER_DIFF_DEG, d_sd))
    if abs(pitch_deg) > TILT_TOL_DEG and not pitch_lever:
        return False  # the shadow is pitched as well: the bracket
    if roll_deg is not None and abs(roll_deg) > TILT_TOL_DEG:
        if shadow_roll_deg is None:
            return pitch_lever
        if not (abs(shadow_roll_deg) <= TILT_TOL_DEG and abs(roll_deg - shadow_roll_deg) > TILT_LEVER_DIFF_DEG):
            return False
        return True
    return pitch_lever


class TiltCheck:
    """The IMU bracket's tilt apart from the ground's slope, from the main filter's state.

    With the mount error E = R_configured R_trueᵀ the filter's vehicle frame is the true one
    turned by Eᵀ, whatever the ground does:

    * pitch: the rear axle moves along the vehicle's x axis (no wheel slips sideways or
      lifts: the non-holonomic constraint), so its velocity in the filter's vehicle frame is
      along E e_x; a pitch error δ gives v_z ≈ v sin δ, on a ramp as on the level. Epochs
      while the body pitches (a ramp's foot or top, where the rear axle's path and the body
      part) are left out; the median of atan2(v_z, v_x) over ``TILT_NHC_S`` of driving (up to
      the newest ``TILT_NHC_KEPT`` epochs) is the error. Each epoch counts for the time since
      the previous one: a 20 Hz receiver's epochs are not twice the evidence (200 of them, 10 s,
      failed a correct mount at +0.7° and paused the map).
    * roll: the velocity says nothing about a rotation about x; the ground's cross slope
      changes sign with the heading and the bracket's roll does not, so the mean of the
      filter's roll over opposite headings (a turn on level ground, standstills facing both
      ways) is the bracket's roll error. The filter's pitch there checks the first estimate.
    """

    def __init__(self):
        self._nhc: deque[float] = deque(maxlen=TILT_NHC_KEPT)  # bounded: the test may stay pending all day
        self._nhc_s = 0.0  # driving time behind them
        self._bins = np.zeros((TILT_BINS, 3))  # n, Σ roll, Σ pitch (deg) per heading bin

    def add(self, f: GnssFix, est: MainFilter, dt_s: float = 0.1) -> bool:
        """One GNSS epoch, ``dt_s`` after the previous one; True if it counted (driving above
        ``TILT_MIN_SPEED_MPS``)."""
        vb = est.body_velocity_mps() if hasattr(est, "body_velocity_mps") else None
        q = est.vehicle_attitude if vb is not None else None
        if q is None or not (math.isfinite(f.speed_mps) and f.speed_mps > TILT_MIN_SPEED_MPS):
            return False
        w = est.body_rate_radps
        if abs(float(w[1])) < math.radians(TILT_MAX_PITCH_RATE_DPS) and abs(float(vb[0])) > 0.5 * TILT_MIN_SPEED_MPS:
            s = 1.0 if vb[0] > 0 else -1.0  # reversing: the velocity is along -x
            self._nhc.append(math.degrees(math.atan2(s * float(vb[2]), s * float(vb[0]))))
            self._nhc_s += dt_s
        roll, pitch, yaw = (math.degrees(float(x)) for x in geo.quat_to_euler(q))
        if abs(roll) < TILT_MAX_GROUND_DEG and abs(pitch) < TILT_MAX_GROUND_DEG:
            k = int((yaw % 360.0) / (360.0 / TILT_BINS)) % TILT_BINS
            self._bins[k] += (dt_s, roll * dt_s, pitch * dt_s)
        return True

    def pitch_error_deg(self) -> tuple[float, float] | None:
        """(true − configured pitch, its 1-sigma) in degrees, None before ``TILT_NHC_S``."""
        if self._nhc_s < TILT_NHC_S - 1e-6:
            return None
        x = np.array(self._nhc)
        med = float(np.median(x))
        mad = 1.4826 * float(np.median(np.abs(x - med)))
        n_independent = min(len(x), max(1.0, self._nhc_s / TILT_NHC_INDEPENDENT_S))
        return med, 1.2533 * mad / math.sqrt(n_independent)

    def roll_error_deg(self) -> tuple[float, float, int] | None:
        """(true − configured roll, pitch) in degrees from opposite headings and the number of
        bin pairs, None before one pair has ``TILT_BIN_S`` each way."""
        b = self._bins
        h = TILT_BINS // 2
        pairs = [(i, i + h) for i in range(h) if b[i, 0] >= TILT_BIN_S - 1e-6 and b[i + h, 0] >= TILT_BIN_S - 1e-6]
        if not pairs:
            return None
        r = [0.5 * (b[i, 1] / b[i, 0] + b[j, 1] / b[j, 0]) for i, j in pairs]
        p = [0.5 * (b[i, 2] / b[i, 0] + b[j, 2] / b[j, 0]) for i, j in pairs]
        return float(np.mean(r)), float(np.mean(p)), len(pairs)


class DeclinationCheck:
    """How far the IMU's (magnetic) heading output is off true north, apart from the yaw mount.

    The heading test compares the output's heading, turned into the vehicle frame by
    ``[mounts.imu]``, with the GNSS course: a yaw mount error and a declination error add up
    there. The output's orientation turns the *sensor's* specific force into the site frame
    without the mount, so velocity increments (``DECL_WINDOW_FIXES`` epochs) of that force
    against those of the GNSS velocity differ by the output's heading error alone (the
    declination's, plus the unit's own and the walls'): the angle between the two sets,
    atan2(Σ Δv_imu × Δv_gnss, Σ Δv_imu · Δv_gnss), as ``symeterd calibrate`` measures it
    (pipeline/calibrate.py) but on straight driving only (no antenna lever term in turns). The
    tilt comes from the main filter (the output's own roll/pitch tilt under acceleration); its
    heading from the output: f_site = Rz(ψ_output − ψ_filter) R_filter f_vehicle."""

    def __init__(self):
        self._v = np.zeros(2)  # the specific force's horizontal integral (m/s), site frame
        self._t_ns: int | None = None
        self._fixes: list[tuple[float, float, float, float, float]] = []  # v_imu e, n; v_gnss e, n; |yaw rate|
        self.cross = 0.0
        self.dot = 0.0
        self._parts: list[tuple[float, float]] = []  # (cross, dot) per window, for the spread

    def add_imu(self, s: ImuSample, r_mount: np.ndarray, est: MainFilter) -> None:
        q_f, q_o = est.vehicle_attitude, est.imu_attitude
        t = int(s.t_ns)
        if q_f is None or q_o is None or s.acc_mps2 is None:
            self._t_ns = None
            return
        dt = (t - self._t_ns) * 1e-9 if self._t_ns is not None else 0.0
        self._t_ns = t
        if not 0.0 < dt < 0.1:
            return
        r_f, r_o = geo.quat_to_matrix(q_f), geo.quat_to_matrix(q_o)
        d = math.atan2(r_o[1, 0], r_o[0, 0]) - math.atan2(r_f[1, 0], r_f[0, 0])
        f = r_f @ (r_mount @ np.asarray(s.acc_mps2, dtype=float))
        c, sn = math.cos(d), math.sin(d)
        self._v += dt * np.array([c * f[0] - sn * f[1], sn * f[0] + c * f[1]])

    def add_fix(self, f: GnssFix, yaw_rate_radps: float) -> None:
        if not (math.isfinite(f.speed_mps) and math.isfinite(f.course_deg)) or self._t_ns is None:
            self._fixes = []  # a gap: windows do not span it
            return
        c = math.radians(f.course_deg)
        self._fixes.append((float(self._v[0]), float(self._v[1]), f.speed_mps * math.sin(c), f.speed_mps * math.cos(c),
                            abs(float(yaw_rate_radps))))
        if len(self._fixes) <= DECL_WINDOW_FIXES:
            return
        a, b = self._fixes[0], self._fixes[-1]
        del self._fixes[0]
        if max(a[4], b[4]) > math.radians(DECL_MAX_RATE_DPS):
            return
        dvi = np.array([b[0] - a[0], b[1] - a[1]])
        dvg = np.array([b[2] - a[2], b[3] - a[3]])
        if float(np.hypot(*dvg)) < DECL_MIN_DV_MPS:
            return
        cr, dt_ = float(dvi[0] * dvg[1] - dvi[1] * dvg[0]), float(dvi @ dvg)
        self.cross += cr
        self.dot += dt_
        self._parts.append((cr, dt_))

    def heading_error_deg(self) -> tuple[float, float] | None:
        """(the output's heading error, ENU yaw, degrees: the site's declination minus the
        configured one, plus the unit's and the walls'; its 1-sigma), None before
        ``DECL_MIN_WINDOWS`` windows. The rotation from the IMU's increments to the GNSS's is
        minus the output's error. 1-sigma by a 5-block jackknife (the windows overlap)."""
        n = len(self._parts)
        if n < DECL_MIN_WINDOWS:
            return None
        err = -math.atan2(self.cross, self.dot)
        parts = np.array(self._parts)
        blocks = np.array_split(np.arange(n), 5)
        loo = np.array([-math.atan2(self.cross - parts[b, 0].sum(), self.dot - parts[b, 1].sum()) for b in blocks])
        sd = math.sqrt(4.0 / 5.0 * float(np.sum((loo - loo.mean()) ** 2)))
        return math.degrees(err), math.degrees(sd)
