"""The aiding measurements of the error-state filter (docs/localization.md): levelling from
gravity at rest, zero-velocity updates, the non-holonomic constraint, the IMU's own attitude,
GNSS position and course over ground.

Each is a Kalman update of :class:`~.eskf_core.ErrorStateFilter`, gated (but for the course)
by its normalised innovation squared against ``[localization] *_chi2_gate``:

* ZUPT at rest: v = 0 and ω_m − b_g − Rᵀ ω_ie = 0 (6 DOF);
* NHC while moving: no lateral speed of the rear axle in the vehicle frame (1 DOF);
* apron pitch: on the hard yard in front of the silo (:class:`Apron`) no vertical speed of the
  rear axle in the vehicle frame either (1 DOF): the body's pitch against the GNSS-tracked
  velocity, which an accelerometer bias cannot imitate (on straight runs the accelerometer
  alone cannot tell a bias b from a tilt of b / g);
* IMU attitude: roll/pitch (2 DOF) and the magnetic heading (1 DOF) of the MTi's output;
* GNSS position: p_ant = p + R l − v_ant Δt_late (3 DOF), the lever arm applied, the variance
  of a wandering (non-RTK-fixed) solution inflated by 2τ/Δt;
* course over ground while driving straight: the heading of the rear axle's velocity.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .. import geo
from ..messages import FixType, GnssFix, Severity
from .eskf_core import S_PER_NS, IBA, IBG, IL, IP, ITH, IV, ErrorStateFilter

#: a ZUPT needs the window's mean horizontal kinematic acceleration below this (m/s²) at least
ZUPT_ACC_MPS2 = 0.1
LEVER_XY_STD_M = 0.5  # prior 1-sigma of the estimated lever arm, horizontal ...
LEVER_Z_STD_M = 0.03  # ... and vertical (measured with a tape; unobservable on level ground)
#: the apron-pitch update needs this rear-axle speed (m/s): its information on the pitch grows
#: with the speed (a pitch error δ reads δ × speed of vertical speed)
APRON_MIN_SPEED_MPS = 0.5
#: ... and a climb below this (°) + 3 sigma of the filter's tilt: a larger one is a bracket
#: pitched against [mounts.imu] (the
#: rear axle climbs by the bracket's error), which the update would force into the attitude and
#: the accelerometer bias and so hide from the imu_tilt self-test that measures the same climb;
#: with a settled tilt that is about the self-test's 0.7° tolerance (selftest.TILT_TOL_DEG)
APRON_MAX_CLIMB_DEG = 0.5


@dataclass(frozen=True)
class Apron:
    """The hard yard in front of the silo's open end: in the site frame (ENU at the datum, the
    centre of the open end on the floor) where the along-axis coordinate u = p · axis is below
    ``u_max_m`` (−``[silo] margin_m``: beyond the grid, whose margin a forage ramp may cover).
    The whole tractor must stand there: the rear axle and the front axle ``wheelbase_m`` ahead
    (on the ramp's foot the front axle climbs first and the rear axle leaves the body's plane)."""

    axis_e: float
    axis_n: float
    u_max_m: float
    wheelbase_m: float

    @classmethod
    def of(cls, silo, tractor) -> "Apron":
        a = math.radians(silo.axis_azimuth_deg)
        return cls(math.sin(a), math.cos(a), -float(silo.margin_m), float(tractor.wheelbase_m))

    def holds(self, origin_enu, R: np.ndarray) -> bool:
        """Both axles of a tractor with its rear-axle centre at ``origin_enu`` and attitude R on the apron."""
        u_rear = origin_enu[0] * self.axis_e + origin_enu[1] * self.axis_n
        u_front = u_rear + self.wheelbase_m * (R[0, 0] * self.axis_e + R[1, 0] * self.axis_n)
        return max(u_rear, u_front) < self.u_max_m


class AidedInertialFilter(ErrorStateFilter):
    """:class:`ErrorStateFilter` with its levelling and aiding measurements."""

    apron: Apron | None = None  # where the apron-pitch update holds (None: nowhere)

    @property
    def imu_attitude(self) -> np.ndarray | None:
        """The IMU's latest orientation output as vehicle -> site (None without one)."""
        if self._q_imu_raw is None:
            return None
        if self._q_imu_cache is None:
            self._q_imu_cache = geo.quat_normalize(geo.quat_product(np.array(self._q_imu_raw), self._q_m_conj))
        return self._q_imu_cache

    # ------------------------------------------------------------------ levelling at rest

    def _count_static(self) -> bool:
        """The standstill rule's verdict on the last sample (:mod:`.standstill`) for the levelling:
        and the window's mean specific force must be gravity (else the accelerometer output is
        not calibrated m/s², which the gravity self-test names)."""
        st = self._still
        if not st.still:
            return False
        fx, fy, fz = st.mean_f
        if abs(math.sqrt(fx * fx + fy * fy + fz * fz) - self.cfg.gravity_mps2) >= 0.5:
            st.reset_run()
            return False
        return True

    def _level_stds(self, n: int) -> tuple[float, float]:
        """(tilt, gyro bias) 1-sigma of a levelling over n static samples: the spread of the
        last window (engine vibration included) gives the standard error of the means."""
        c = self.cfg
        d2r = math.pi / 180
        sw = self._still.spread_w
        sf = self._still.spread_f
        tilt_std = max(c.init_acc_bias_std_mps2 / c.gravity_mps2, sf / math.sqrt(n) / c.gravity_mps2, 1e-4)
        bg_std = max(c.gyro_noise_dps_rthz * d2r / math.sqrt(n * 0.01), sw / math.sqrt(n), 0.02 * d2r)
        return tilt_std, bg_std

    def _refine_level(self) -> None:
        """Once, if the standstill of the levelling lasts ``level_refine_s``: roll, pitch and
        gyro bias again from its longer means (the quick levelling lets poses start early)."""
        c = self.cfg
        if not self._count_static():
            self._refined = True  # it moved: the filter refines the tilt from here on
            return
        st = self._still
        if st.run_n < int(c.level_refine_s * 100):
            return
        self._refined = True
        self._flush_cov()
        n = st.run_n
        fm = np.array(st.run_mean_f)  # the tilt/acc-bias split is not observable at rest: as at the start
        self.ba = np.zeros(3)
        _, _, yaw = geo.quat_to_euler(self.q)
        self.q = geo.euler_to_quat(math.atan2(fm[1], fm[2]), math.atan2(-fm[0], math.hypot(fm[1], fm[2])), float(yaw))
        R = geo.unit_quat_to_matrix(self.q)
        self.bg = np.array(st.run_mean_w) - R.T @ self._w_ie
        tilt_std, bg_std = self._level_stds(n)
        P = self.P
        for i, sd in ((ITH, tilt_std), (ITH + 1, tilt_std)) + tuple((IBG + k, bg_std) for k in range(3)) + tuple(
                (IBA + k, c.init_acc_bias_std_mps2) for k in range(3)):
            P[i, :] = 0.0
            P[:, i] = 0.0
            P[i, i] = sd * sd
        self._std_cache = None

    def _try_level(self, t: int, out: list) -> None:
        """Roll/pitch from gravity while static (heading from the IMU orientation output)."""
        c = self.cfg
        if self._first_imu_ns is None:
            self._first_imu_ns = t
        still = self._count_static()
        st = self._still
        need = max(10, int(c.init_static_s * 100))
        d2r = math.pi / 180
        if still and st.run_n >= need:
            fm = np.array(st.run_mean_f)
            roll = math.atan2(fm[1], fm[2])
            pitch = math.atan2(-fm[0], math.hypot(fm[1], fm[2]))
            if self.imu_attitude is not None:
                _, _, yaw = geo.quat_to_euler(self.imu_attitude)
                yaw, yaw_std = float(yaw), c.init_heading_std_deg * d2r
            else:
                yaw, yaw_std = 0.0, math.pi  # heading comes from the course over ground
            self.q = geo.euler_to_quat(roll, pitch, yaw)
            R = geo.unit_quat_to_matrix(self.q)
            self.bg = np.array(st.run_mean_w) - R.T @ self._w_ie
            tilt_std, bg_std = self._level_stds(st.run_n)
            self._refined = c.level_refine_s <= c.init_static_s
            self._set_att_cov(tilt_std, yaw_std, bg_std)
        elif t - self._first_imu_ns > 3e9 and self.imu_attitude is not None:
            self.q = self.imu_attitude.copy()  # moving at start-up: take the IMU's own attitude
            self._refined = True
            self._set_att_cov(math.radians(c.imu_tilt_std_deg), c.init_heading_std_deg * d2r,
                              c.init_gyro_bias_std_dps * d2r)
        else:
            return
        self._att_ready = True
        self._t = t
        self._yaw_known = self.imu_attitude is not None

    def _set_att_cov(self, tilt_std: float, yaw_std: float, bg_std: float) -> None:
        c = self.cfg
        P = np.zeros((self.n, self.n))
        P[ITH, ITH] = P[ITH + 1, ITH + 1] = tilt_std ** 2
        P[ITH + 2, ITH + 2] = yaw_std ** 2
        P[IBG:IBG + 3, IBG:IBG + 3] = np.eye(3) * bg_std ** 2
        P[IBA:IBA + 3, IBA:IBA + 3] = np.eye(3) * c.init_acc_bias_std_mps2 ** 2
        P[IP:IP + 3, IP:IP + 3] = np.eye(3) * 100.0
        P[IV:IV + 3, IV:IV + 3] = np.eye(3) * 1.0
        if self.n > 15:
            # horizontal: unknown within half a metre; the height is not observable on level
            # ground (it trades against the IMU point's height), so it keeps the tape measure's
            # value within LEVER_Z_STD_M
            P[IL, IL] = P[IL + 1, IL + 1] = LEVER_XY_STD_M ** 2
            P[IL + 2, IL + 2] = LEVER_Z_STD_M ** 2
        self.P = P

    # ------------------------------------------------------------------ motion constraints and IMU attitude

    def _zupt_or_nhc(self) -> None:
        c = self.cfg
        R = geo.unit_quat_to_matrix(self.q)
        fix_speed = None
        if self._last_fix is not None and self._t - self._last_fix_ns < 0.15e9 and math.isfinite(self._last_fix.speed_mps):
            fix_speed = self._last_fix.speed_mps
        vx, vy, vz = self.v.tolist()
        speed = math.sqrt(vx * vx + vy * vy + vz * vz)
        if fix_speed is not None:
            slow = fix_speed < c.zupt_speed_mps and speed < 3 * c.zupt_speed_mps + 0.05
        else:
            # no GNSS speed (an outage): the standstill rule's IMU evidence, and a filter speed
            # that its own uncertainty does not tell from zero (dead reckoning drifts it)
            P = self.P
            sv = math.sqrt(max(P[IV, IV], P[IV + 1, IV + 1], P[IV + 2, IV + 2], 0.0))
            slow = speed < c.zupt_speed_mps + 3.0 * sv
        quiet = False
        if slow and c.zupt_speed_mps > 0 and self._still.still:  # the standstill rule (.standstill) says rest
            wm = np.array(self._still.mean_w)
            a_mean = R @ (np.array(self._still.mean_f) - self.ba) + self._g  # mean kinematic acceleration over the window
            # and the filter's own state agrees: no horizontal acceleration beyond what the
            # vibration leaves in the window mean
            quiet = float(np.linalg.norm(a_mean[:2])) < self._still.mean_tolerance_mps2(ZUPT_ACC_MPS2)
        n = self.n
        if slow and quiet:
            self.counters["zupt"] += 1
            H = np.zeros((6, n))
            H[0:3, IV:IV + 3] = np.eye(3)
            H[3:6, IBG:IBG + 3] = np.eye(3)
            r = np.concatenate([-self.v, wm - R.T @ self._w_ie - self.bg])
            s_w = math.radians(max(c.gyro_noise_dps_rthz * 3.0, 0.02))
            Rm = np.diag([c.zupt_std_mps ** 2] * 3 + [s_w ** 2] * 3)
            self._correct(r, H, Rm, gate=c.zupt_chi2_gate)
            return
        if c.nhc_std_mps <= 0:
            return
        # rear axle has no lateral / vertical speed in the vehicle frame
        # (lateral only: on a ramp's onset the front axle climbs first and the rear axle moves
        # along the body's z axis, so a vertical constraint would be wrong)
        w, r = self._w_last, self._r_imu
        vb = R.T @ self.v - np.array([w[1] * r[2] - w[2] * r[1], w[2] * r[0] - w[0] * r[2], w[0] * r[1] - w[1] * r[0]])
        H = np.zeros((1, n))
        H[0, IV:IV + 3] = R.T[1]
        H[0, ITH:ITH + 3] = (R.T @ geo.skew(self.v))[1]
        Rm = np.array([[c.nhc_std_mps ** 2]])
        ok, _ = self._correct(-vb[1:2], H, Rm, gate=c.nhc_chi2_gate)
        if ok:
            self.counters["nhc"] += 1
        if self.apron is not None and c.apron_climb_std_deg > 0 and abs(vb[0]) >= APRON_MIN_SPEED_MPS:
            self._apron_pitch_update(R, vb)

    def _apron_pitch_update(self, R: np.ndarray, vb: np.ndarray) -> None:
        """On the apron the rear axle has no vertical speed in the vehicle frame: its climb
        angle against the body's x axis is zero within ``apron_climb_std_deg``."""
        if not self.apron.holds(self.p - R @ self._r_imu, R):
            return
        tilt_sd = math.degrees(math.sqrt(max(self.P[ITH, ITH], self.P[ITH + 1, ITH + 1], 0.0)))
        if abs(math.degrees(math.atan2(float(vb[2]), abs(float(vb[0]))))) > APRON_MAX_CLIMB_DEG + 3.0 * tilt_sd:
            return  # a bracket pitched against [mounts.imu]: the imu_tilt self-test's to name, not this to absorb
        c = self.cfg
        H = np.zeros((1, self.n))
        H[0, IV:IV + 3] = R.T[2]
        H[0, ITH:ITH + 3] = (R.T @ geo.skew(self.v))[2]
        s = abs(float(vb[0])) * math.tan(math.radians(c.apron_climb_std_deg))
        ok, _ = self._correct(-vb[2:3], H, np.array([[s * s]]), gate=c.nhc_chi2_gate)
        if ok:
            self.counters["apron_pitch"] += 1

    def _imu_attitude_update(self, t: int, out: list) -> None:
        c = self.cfg
        R = geo.unit_quat_to_matrix(self.q)
        Rz = geo.unit_quat_to_matrix(self.imu_attitude)
        e = geo.matrix_to_rotvec(Rz @ R.T)  # site-frame attitude residual
        n = self.n
        H = np.zeros((2, n))
        H[0, ITH] = H[1, ITH + 1] = 1.0
        st = math.radians(c.imu_tilt_std_deg)
        ok, _ = self._correct(e[0:2], H, np.eye(2) * st * st, gate=c.imu_tilt_chi2_gate)
        if ok:
            self.counters["imu_att_used"] += 1
        H = np.zeros((1, n))
        H[0, ITH + 2] = 1.0
        sh = math.radians(c.imu_heading_std_deg)
        ok, nis = self._correct(e[2:3], H, np.array([[sh * sh]]), gate=c.imu_heading_chi2_gate)
        if not ok:
            self.counters["imu_heading_rejected"] += 1
            self._ev.make(t, "imu_heading_rejected", Severity.INFO,
                          f"IMU (magnetic) heading disagrees with the filter by {math.degrees(e[2]):.1f}°; not used "
                          "(steel walls nearby?)", out, residual_deg=round(math.degrees(e[2]), 2))


    # ------------------------------------------------------------------ GNSS

    def _reject_gnss(self, t: int, out: list, kind: str, message: str, **data) -> None:
        self.counters["gnss_rejected"] += 1
        self._ev.make(t, kind, Severity.WARNING, message, out, **data)

    def _apply_fix(self, f: GnssFix, out: list) -> None:
        c = self.cfg
        t = int(f.t_ns)
        self._flush_cov()
        back = (self._t - t) * S_PER_NS
        if back > c.gnss_max_age_s:
            self._reject_gnss(t, out, "gnss_late", f"GNSS fix arrived {back:.2f} s late; ignored", late_s=back)
            return
        p_ant = np.asarray(self.site.geodetic_to_enu(f.lat_deg, f.lon_deg, f.height_m), dtype=float)
        std = self._sigmas.of(f)
        R = geo.unit_quat_to_matrix(self.q)
        Rl = R @ self.lever
        if not self._initialised:
            if not self._yaw_known:
                if not (math.isfinite(f.speed_mps) and f.speed_mps > c.cog_min_speed_mps):
                    return
                r_, p_, _ = geo.quat_to_euler(self.q)
                yaw = geo.azimuth_to_enu_yaw_rad(f.course_deg)  # assume driving forward at start-up
                self.q = geo.euler_to_quat(float(r_), float(p_), yaw)
                self.P[ITH + 2, ITH + 2] = math.radians(10.0) ** 2
                self._yaw_known = True
                R = geo.unit_quat_to_matrix(self.q)
                Rl = R @ self.lever
            self.p = p_ant - Rl
            self.v = np.zeros(3)
            if math.isfinite(f.speed_mps) and math.isfinite(f.course_deg):
                a = math.radians(f.course_deg)
                self.v = np.array([f.speed_mps * math.sin(a), f.speed_mps * math.cos(a), 0.0])
            self.P[0:6, :] = 0.0  # position and velocity were unknown: no correlations yet
            self.P[:, 0:6] = 0.0
            self.P[IP:IP + 3, IP:IP + 3] = np.diag(std ** 2) + 1e-4
            self.P[IV:IV + 3, IV:IV + 3] = np.eye(3) * 0.1 ** 2
            if self.n > 15:
                # p = p_ant − R l: an uncertain lever arm makes the IMU point as uncertain, and
                # correlated with it (else the first fixes would "measure" the lever arm at rest)
                Pll = self.P[IL:IL + 3, IL:IL + 3]
                self.P[IP:IP + 3, IP:IP + 3] += R @ Pll @ R.T
                self.P[IP:IP + 3, IL:IL + 3] = -R @ Pll
                self.P[IL:IL + 3, IP:IP + 3] = -(R @ Pll).T
            self._initialised = True
            self._fix_type = f.fix
            self._last_fix_ns, self._last_fix, self._last_std = t, f, std
            self._ev.always(t, "localization_ready", Severity.INFO,
                            f"Localization ready ({f.fix.label}); poses are being produced", out, fix=f.fix.label)
            return
        h = self._antenna_at(t)  # where the filter had the antenna at the fix's time
        if h is None:  # before the history (a start) or after the IMU: straight back from now
            v_ant = self.v + R @ np.cross(self._w_last, self.lever)
            h = self.p + Rl - v_ant * back
        r = p_ant - h
        n = self.n
        H = np.zeros((3, n))
        H[:, IP:IP + 3] = np.eye(3)
        H[:, ITH:ITH + 3] = -geo.skew(Rl)
        if n > 15:
            H[:, IL:IL + 3] = R
        Rm = np.diag(std ** 2)
        if f.fix != FixType.RTK_FIXED and c.gnss_error_corr_s > 0:
            # float / DGPS / single errors wander (a Gauss-Markov error of correlation time τ),
            # not white: fused as white noise at 10 Hz the filter would average them in and
            # follow the wander. Variance × 2τ/Δt gives a correlated error's information rate.
            dt_fix = min(max((t - self._last_fix_ns) * S_PER_NS, 0.05), 1.0)
            Rm = Rm * max(1.0, 2.0 * c.gnss_error_corr_s / dt_fix)
        if f.fix != self._fix_type and self._last_std is not None and f.fix != self._reanchored_for:
            # a new solution type re-anchors: the old one's error is a bias (RTK float drifts by
            # decimetres for seconds), which its white-noise sigma hid from P. Its sigma is
            # added back, so float -> fixed is a correction, not a rejected jump.
            self.P[IP:IP + 3, IP:IP + 3] += np.diag(self._last_std ** 2)
            self._reanchored_for = f.fix
            self.counters["gnss_fix_type_changes"] += 1
        ok, nis = self._correct(r, H, Rm, gate=c.gnss_chi2_gate)
        if not ok:
            self.counters["gnss_jumps"] += 1
            self._rejects.append(r)
            if self._consistent_offset():
                # a persistent offset (e.g. RTK fixed -> float re-anchoring): accept it
                off = np.mean(np.array(self._rejects), axis=0)
                self.P[IP:IP + 3, IP:IP + 3] += np.diag(off ** 2 + std ** 2)
                self._correct(r, H, Rm)
                self.counters["gnss_offsets_accepted"] += 1
                self._ev.always(t, "gnss_offset_accepted", Severity.WARNING,
                                f"GNSS position moved {float(np.linalg.norm(off)):.2f} m and stayed there "
                                f"({len(self._rejects)} fixes); accepted as the new reference", out,
                                offset_m=[round(float(x), 3) for x in off])
                self._rejects = []
            elif len(self._rejects) >= 5 * c.gnss_confirm_count:
                self._ev.always(t, "gnss_reinit", Severity.WARNING,
                                "GNSS fixes have disagreed with the filter for too long; localization re-initialised", out)
                self._reinit(t, out)
            else:
                self.counters["gnss_rejected"] += 1
                self._ev.make(t, "gnss_jump", Severity.WARNING,
                              f"GNSS position jumped {float(np.linalg.norm(r)):.2f} m from the prediction "
                              f"(chi² {nis:.0f} > {c.gnss_chi2_gate:g}); fix ignored", out,
                              jump_m=round(float(np.linalg.norm(r)), 3), nis=round(nis, 1))
            return
        self._rejects = []
        self.counters["gnss_used"] += 1
        self._check_tilt(t, out)
        self._nis_recent.append(nis)
        if len(self._nis_recent) > 100:
            del self._nis_recent[0]
        if self._in_outage:
            self._in_outage = False
            self._ev.always(t, "gnss_recovered", Severity.INFO,
                            f"GNSS fix back ({f.fix.label}) after {(t - self._last_fix_ns) * S_PER_NS:.1f} s", out)
        if f.fix != self._fix_type:
            self._fix_type = f.fix
        self._last_fix_ns, self._last_fix, self._last_std = t, f, std
        self._reanchored_for = None
        self._course_update(f)

    def _consistent_offset(self) -> bool:
        k = self.cfg.gnss_confirm_count
        if len(self._rejects) < k:
            return False
        rs = np.array(self._rejects[-k:])
        return float(np.max(np.linalg.norm(rs - rs.mean(axis=0), axis=1))) < 0.25 + 0.2 * float(np.linalg.norm(rs.mean(axis=0)))

    def _course_update(self, f: GnssFix) -> None:
        """Heading from the course over ground while driving straight, until it is well known."""
        c = self.cfg
        if not (math.isfinite(f.speed_mps) and math.isfinite(f.course_deg)) or f.speed_mps < c.cog_min_speed_mps:
            return
        if self.P[ITH + 2, ITH + 2] < math.radians(1.0) ** 2 or abs(self._w_last[2]) > math.radians(2.0):
            return
        R = geo.unit_quat_to_matrix(self.q)
        a = math.radians(f.course_deg)
        v_ant = np.array([f.speed_mps * math.sin(a), f.speed_mps * math.cos(a), 0.0])
        v_o = v_ant - R @ np.cross(self._w_last, self.lever + self._r_imu)
        yaw_v = math.atan2(v_o[1], v_o[0])
        yaw = math.atan2(R[1, 0], R[0, 0])
        if math.cos(yaw_v - yaw) < 0:  # reversing: the course is behind the vehicle
            yaw_v += math.pi
        r = geo.wrap_rad(yaw_v - yaw)
        H = np.zeros((1, self.n))
        H[0, ITH + 2] = 1.0
        s = math.atan2(0.03, f.speed_mps) + math.radians(0.5)
        ok, _ = self._correct(np.array([r]), H, np.array([[s * s]]))
        if ok:
            self.counters["cog"] += 1



__all__ = ["AidedInertialFilter", "Apron", "LEVER_XY_STD_M", "LEVER_Z_STD_M"]
