"""The error-state Kalman filter localizer, the default pose estimator (DESIGN §6;
docs/localization.md has the equations and tuning).

:class:`EskfLocalizer` takes :class:`ImuSample` / :class:`GnssFix` messages (``update(msg)``)
and returns the :class:`Pose` and :class:`Event` messages they produced: IMU samples are
screened (time order, NaN, saturation) and drive the mechanisation of
:class:`~.eskf_core.ErrorStateFilter`; GNSS fixes are screened (:mod:`.gnss_fix`), held until
the IMU reaches their time, and fused with the aiding updates of
:class:`~.eskf_aiding.AidedInertialFilter`. Poses are reported for the vehicle origin,
``p − R r_imu``, at the IMU rate.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from .. import geo
from ..config import GnssConfig, LocalizationConfig, MountsConfig
from ..messages import Event, FixType, GnssFix, ImuSample, Pose, Severity
from .eskf_aiding import AidedInertialFilter, Apron
from .eskf_core import S_PER_NS, IBA, ITH, IV
from .gnss_fix import FixRejection, screen_fix

#: the IMU's time may jump this far (s) before integrating across the gap would be fiction
MAX_IMU_GAP_S = 0.5
#: a reading beyond this multiple of the sensor's range is a corrupted frame, not a knock
ABSURD_RANGE_FACTOR = 10.0


class EskfLocalizer(AidedInertialFilter):
    """Error-state Kalman filter: IMU-driven local-level ENU mechanisation, GNSS/ZUPT/NHC/
    course/IMU-orientation corrections. ``selftest`` (the start-up self-tests, fed the same
    messages) is attached by :func:`~.localization.make_localizer`; ``emit_poses`` False
    makes a shadow filter whose state alone is used. ``apron`` (:class:`~.eskf_aiding.Apron`,
    :func:`~.localization.make_localizer` gives the silo's) turns on the apron-pitch update."""

    def __init__(self, mounts: MountsConfig, site: geo.SiteFrame, *, gnss: GnssConfig | None = None,
                 loc: LocalizationConfig | None = None, apron: Apron | None = None):
        super().__init__(mounts, site, gnss=gnss, loc=loc)
        self.apron = apron
        self._acc_range = float(self.cfg.acc_range_mps2)
        self._gyro_range = math.radians(self.cfg.gyro_range_dps)
        self.selftest = None
        self.emit_poses = True
        self.reset()

    # ------------------------------------------------------------------ public

    def reset(self) -> None:
        self._init_state()
        for k in ("imu", "gnss", "poses", "imu_rejected", "gnss_rejected", "gnss_no_fix", "gnss_jumps",
                  "gnss_offsets_accepted", "gnss_used", "zupt", "nhc", "apron_pitch", "cog", "imu_att_used", "imu_heading_rejected",
                  "imu_saturated", "gnss_fix_type_changes", "reinit", "diverged", "dead_reckoning_exceeded"):
            self.counters[k] = 0
        self._last_imu_ns: int | None = None
        self._last_gnss_ns: int | None = None

    @property
    def yaw_rate_radps(self) -> float:
        """The bias-corrected rate about the vertical of the last IMU interval."""
        return float(self._w_last[2])

    @property
    def body_rate_radps(self) -> np.ndarray:
        """The bias-corrected angular rate of the last IMU interval in the vehicle frame."""
        return np.array(self._w_last, dtype=float)

    @property
    def vehicle_attitude(self) -> np.ndarray | None:
        """The filter's vehicle -> site quaternion, None until localization is ready."""
        return self.q.copy() if self._initialised else None

    def body_velocity_mps(self) -> np.ndarray | None:
        """The rear axle's velocity in the vehicle frame (None until localization is ready): the
        non-holonomic constraint keeps it along x on the real vehicle, so a direction off x is
        the IMU mount's tilt or yaw error (the IMU tilt self-test's measurement)."""
        if not self._initialised:
            return None
        R = geo.unit_quat_to_matrix(self.q)
        return R.T @ self.v - np.cross(self._w_last, self._r_imu)

    def recent_nis(self) -> list[float]:
        """Normalised innovation squared of the last (up to 100) GNSS fixes fused."""
        return list(self._nis_recent)

    def status(self) -> dict:
        st = "tracking" if self._initialised and not self._in_outage else (
            "dead_reckoning" if self._initialised else ("levelled" if self._att_ready else "waiting"))
        out = {"state": st, "ok": self._initialised and not self._in_outage, "fix": self._fix_type.label,
               "counters": dict(self.counters), "tilt_settled": self.tilt_settled()}
        if self._initialised:
            sd = np.sqrt(np.maximum(np.diag(self.P), 0.0))
            out["pos_std_m"] = [round(float(x), 4) for x in sd[0:3]]
            out["att_std_deg"] = [round(math.degrees(float(x)), 3) for x in sd[6:9]]
            out["gyro_bias_dps"] = [round(math.degrees(float(x)), 4) for x in self.bg]
            out["acc_bias_mps2"] = [round(float(x), 4) for x in self.ba]
            out["acc_bias_std_mps2"] = [round(float(x), 4) for x in sd[IBA:IBA + 3]]
            if self.n > 15:
                out["lever_arm_m"] = [round(float(x), 4) for x in self.lever + self._r_imu]
                out["lever_arm_std_m"] = [round(float(x), 4) for x in sd[15:18]]
        if self.selftest is not None:
            out["selftests"] = self.selftest.results()
        return out

    def update(self, msg: object) -> list[Pose | Event]:
        out: list[Pose | Event] = []
        if isinstance(msg, ImuSample):
            self._on_imu(msg, out)
        elif isinstance(msg, GnssFix):
            self._on_gnss(msg, out)
        if self.selftest is not None:
            self.selftest.update(msg, self, out)
        return out

    # ------------------------------------------------------------------ IMU

    def _reject_imu(self, t: int, out: list, kind: str, message: str, **data) -> None:
        self.counters["imu_rejected"] += 1
        self._ev.make(t, kind, Severity.WARNING, message, out, **data)

    def _on_imu(self, s: ImuSample, out: list) -> None:
        self.counters["imu"] += 1
        t = int(s.t_ns)
        if self._last_imu_ns is not None and t <= self._last_imu_ns:
            self._reject_imu(t, out, "imu_time_backwards",
                             f"IMU sample time went backwards by {(self._last_imu_ns - t) * 1e-6:.1f} ms; sample ignored")
            return
        if s.acc_mps2 is None or s.gyro_radps is None:
            self._reject_imu(t, out, "imu_no_inertial",
                             "IMU samples carry no calibrated acc/gyro; configure the MTi output to calibrated data")
            return
        acc = _floats(s.acc_mps2)
        gyr = _floats(s.gyro_radps)
        q = None if s.quat_enu_wxyz is None else _floats(s.quat_enu_wxyz)
        if len(acc) != 3 or len(gyr) != 3 or not all(map(math.isfinite, acc + gyr)) or (
                q is not None and (len(q) != 4 or not all(map(math.isfinite, q)))):
            self._reject_imu(t, out, "imu_invalid", "IMU sample with NaN/inf values ignored (check the serial link)")
            return
        # saturation: a real sensor clips at its range; a value beyond it (a simulator or link
        # artefact) is clipped the same way, and the unknown excess is added to the covariance.
        # Beyond ten times the range it is no reading at all (a corrupted frame): rejected.
        sat = 0, 0
        ar, gr = self._acc_range, self._gyro_range
        if max(map(abs, acc)) > ABSURD_RANGE_FACTOR * ar or max(map(abs, gyr)) > ABSURD_RANGE_FACTOR * gr:
            self._reject_imu(t, out, "imu_invalid", "IMU sample with absurd acc/gyro values ignored",
                             acc=acc, gyro=gyr)
            return
        if max(map(abs, acc)) > ar or max(map(abs, gyr)) > gr:
            na = sum(1 for x in acc if abs(x) >= ar)
            ng = sum(1 for x in gyr if abs(x) >= gr)
            acc = [min(max(x, -ar), ar) for x in acc]
            gyr = [min(max(x, -gr), gr) for x in gyr]
            sat = na, ng
            self.counters["imu_saturated"] += 1
            self._ev.make(t, "imu_saturated", Severity.WARNING,
                          "IMU reading at its measurement range (a hard knock?); clipped and the uncertainty raised",
                          out, acc=[round(x, 1) for x in acc], gyro=[round(x, 2) for x in gyr])
        if q is not None:
            nq = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
            if abs(nq - 1.0) > 0.05:
                self._reject_imu(t, out, "imu_invalid", f"IMU orientation is not a unit quaternion (norm {nq:.3f}); ignored")
                return
            self._q_imu_raw = q  # turned into the vehicle frame only when used (_q_imu_vehicle)
            self._q_imu_cache = None
        self._last_imu_ns = t
        (m00, m01, m02), (m10, m11, m12), (m20, m21, m22) = self._R_m_t
        w = (m00 * gyr[0] + m01 * gyr[1] + m02 * gyr[2], m10 * gyr[0] + m11 * gyr[1] + m12 * gyr[2],
             m20 * gyr[0] + m21 * gyr[1] + m22 * gyr[2])
        f = (m00 * acc[0] + m01 * acc[1] + m02 * acc[2], m10 * acc[0] + m11 * acc[1] + m12 * acc[2],
             m20 * acc[0] + m21 * acc[1] + m22 * acc[2])
        self._still.add_imu(t, w, f, self.bg.tolist() if self._att_ready else None)
        if not self._att_ready:
            self._try_level(t, out)
            self._prev_w, self._prev_f = w, f
            return
        if not self._refined:
            self._refine_level()
        dt = (t - self._t) * S_PER_NS
        if dt > MAX_IMU_GAP_S:
            self._ev.always(t, "imu_gap", Severity.WARNING,
                            f"No IMU data for {dt:.1f} s; localization re-initialised", out, gap_s=dt)
            self._reinit(t, out, count=False)
            self._prev_w, self._prev_f = w, f
            return
        pw, pf = self._prev_w, self._prev_f
        self._propagate(dt, (0.5 * (w[0] + pw[0]), 0.5 * (w[1] + pw[1]), 0.5 * (w[2] + pw[2])),
                        (0.5 * (f[0] + pf[0]), 0.5 * (f[1] + pf[1]), 0.5 * (f[2] + pf[2])))
        if sat[0] or sat[1]:
            # the clipped excess is unknown: assume up to half the range again on a saturated axis
            sv = 0.5 * ar * dt
            sth = 0.5 * gr * dt
            self._q_extra[IV:IV + 3] += sat[0] * sv * sv
            self._q_extra[ITH:ITH + 3] += sat[1] * sth * sth
        self._prev_w, self._prev_f = w, f
        self._t = t
        self._n_imu_since += 1
        self._record_antenna(t)
        # pending GNSS fixes whose time the IMU has now reached
        while self._pending and self._pending[0].t_ns <= t:
            self._apply_fix(self._pending.pop(0), out)
        if not self._initialised:
            return
        if self._n_imu_since % 10 == 0:
            self._zupt_or_nhc()
        if self.cfg.fuse_imu_orientation and self.imu_attitude is not None and t >= self._next_att_ns:
            self._next_att_ns = t + int(1e9 / self.cfg.imu_orientation_hz)
            self._imu_attitude_update(t, out)
        if self._n_imu_since % 10 == 5 and self._check_divergence(t, out):
            return
        if self.emit_poses:
            self._emit_pose(t, out)

    # ------------------------------------------------------------------ GNSS

    def _on_gnss(self, f: GnssFix, out: list) -> None:
        self.counters["gnss"] += 1
        t = int(f.t_ns)
        screened = screen_fix(f, self.site, self._last_gnss_ns)
        if isinstance(screened, FixRejection):
            self._reject_gnss(t, out, screened.kind, screened.message, **screened.data)
            return
        self._last_gnss_ns = t
        self._still.add_speed(t, f.speed_mps)  # the standstill rule's GNSS evidence (NaN ignored)
        if screened.antenna_enu_m is None:
            self.counters["gnss_no_fix"] += 1
            return
        if not self._att_ready:
            return
        if t > self._t:  # the IMU has not reached the fix's time yet
            self._pending.append(f)
            if len(self._pending) > 10:
                self._pending.pop(0)
            return
        self._apply_fix(f, out)

    # ------------------------------------------------------------------ output

    def _emit_pose(self, t: int, out: list) -> None:
        c = self.cfg
        age = (t - self._last_fix_ns) * S_PER_NS if self._last_fix_ns is not None else math.inf
        fix = self._fix_type
        if age > self._outage_after_s and not self._in_outage:
            self._in_outage = True
            self._ev.always(t, "gnss_outage", Severity.WARNING,
                            "No usable GNSS fix; dead reckoning on the IMU with growing uncertainty", out)
        if age > c.max_dead_reckoning_s:
            if fix != FixType.NONE:
                self.counters["dead_reckoning_exceeded"] += 1
                self._ev.always(t, "dead_reckoning_exceeded", Severity.WARNING,
                                f"No GNSS fix for {age:.0f} s; poses are marked 'no fix' and not mapped", out)
            fix = self._fix_type = FixType.NONE
        # plain floats: this runs at the IMU rate (numpy's per-call cost would dominate)
        qw, qx, qy, qz = self.q.tolist()
        r00 = 1 - 2 * (qy * qy + qz * qz); r01 = 2 * (qx * qy - qw * qz); r02 = 2 * (qx * qz + qw * qy)  # noqa: E702
        r10 = 2 * (qx * qy + qw * qz); r11 = 1 - 2 * (qx * qx + qz * qz); r12 = 2 * (qy * qz - qw * qx)  # noqa: E702
        r20 = 2 * (qx * qz - qw * qy); r21 = 2 * (qy * qz + qw * qx); r22 = 1 - 2 * (qx * qx + qy * qy)  # noqa: E702
        rx, ry, rz = self._r_imu_t
        wx, wy, wz = self._w_last.tolist()
        cx, cy, cz = wy * rz - wz * ry, wz * rx - wx * rz, wx * ry - wy * rx  # w × r
        px, py, pz = self.p.tolist()
        vx, vy, vz = self.v.tolist()
        Rr = (r00 * rx + r01 * ry + r02 * rz, r10 * rx + r11 * ry + r12 * rz, r20 * rx + r21 * ry + r22 * rz)
        pos = np.array((px - Rr[0], py - Rr[1], pz - Rr[2]))
        vel = np.array((vx - (r00 * cx + r01 * cy + r02 * cz), vy - (r10 * cx + r11 * cy + r12 * cz),
                        vz - (r20 * cx + r21 * cy + r22 * cz)))
        if self._std_cache is None or self._n_imu_since % 5 == 0:
            R = geo.unit_quat_to_matrix(self.q)
            P = self.P  # the last propagated covariance (at most COV_DT_S old)
            S = geo.skew(Rr)
            Pp = P[0:3, 0:3] + S @ P[6:9, 6:9] @ S.T  # origin = p − R r: δ = δp + [R r]× δθ
            pos_std = np.sqrt(np.maximum(np.diag(Pp), 0.0))
            Pb = R.T @ P[6:9, 6:9] @ R
            att_std = np.sqrt(np.array([max(Pb[0, 0], 0.0), max(Pb[1, 1], 0.0), max(P[8, 8], 0.0)]))
            self._std_cache = (pos_std, att_std)
        pos_std, att_std = self._std_cache
        q = np.array((qw, qx, qy, qz)) if qw >= 0 else np.array((-qw, -qx, -qy, -qz))
        self.counters["poses"] += 1
        out.append(Pose(t, pos, q, vel, pos_std.copy(), att_std.copy(), fix))




def _floats(v) -> list:
    """``[float(x) for x in v]``; a 1-d float array through ``tolist`` (the same floats, without a
    numpy scalar per element: this runs for every IMU sample, twice with the shadow filter)."""
    if type(v) is np.ndarray and v.ndim == 1 and v.dtype.kind == "f":
        return v.tolist()
    return [float(x) for x in v]


def lever_arm_filter(mounts: MountsConfig, site: geo.SiteFrame, *, gnss: GnssConfig | None = None,
                     loc: LocalizationConfig | None = None) -> EskfLocalizer:
    """A shadow filter that estimates the antenna lever arm and emits no poses (the lever-arm
    self-test's, :class:`~.selftest.SelfTests`)."""
    sl = dataclasses.replace(loc or LocalizationConfig(), estimate_lever_arm=True, selftests=False)
    est = EskfLocalizer(mounts, site, gnss=gnss, loc=sl)
    est.emit_poses = False
    return est


__all__ = ["EskfLocalizer", "lever_arm_filter"]
