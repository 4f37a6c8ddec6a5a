"""The inertial core of the error-state Kalman filter (DESIGN §6; docs/localization.md has the
equations and tuning): nominal state, strapdown mechanisation, covariance propagation, the
Kalman update and the injection of the error state.

Nominal state: position ``p`` and velocity ``v`` of the IMU point (site ENU), attitude ``q``
vehicle -> site, gyro bias ``bg`` and accelerometer bias ``ba`` (vehicle frame), and with
``estimate_lever_arm`` the antenna lever arm ``l`` (vehicle frame). Error state
``[δp, δv, δθ, δbg, δba(, δl)]`` with the attitude error in the site frame:
``R_true = Exp(δθ) R``.

Mechanisation over one IMU interval Δt (ENU, local level), with ω_ie the Earth rate:

    ω = ω_m − b_g − Rᵀ ω_ie,   a = R (f_m − b_a) + g − 2 ω_ie × v
    p ← p + v Δt + ½ a Δt²,    v ← v + a Δt,    q ← q ⊗ Exp(ω Δt)

Covariance: P ← Φ P Φᵀ + Q Δt, Φ = I + F Δt, batched every ``COV_DT_S``.
Update: K = P Hᵀ (H P Hᵀ + R)⁻¹, P ← (I − K H) P (I − K H)ᵀ + K R Kᵀ (Joseph form), with
the normalised innovation squared rᵀ S⁻¹ r tested against the measurement's χ² gate.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from .. import geo
from ..config import GnssConfig, LocalizationConfig, MountsConfig
from ..messages import FixType, GnssFix, Severity
from ._events import EventLimiter
from .gnss_fix import FixSigmas
from .standstill import StandstillDetector

S_PER_NS = 1e-9  # nanoseconds to seconds

# error-state indices
IP, IV, ITH, IBG, IBA, IL = 0, 3, 6, 9, 12, 15
COV_DT_S = 0.05  # covariance propagation batch (s)
# divergence: beyond these the state is no tractor's any more (re-initialised)
DIVERGED_SPEED_MPS = 30.0
DIVERGED_GYRO_BIAS_RAD = math.radians(10.0)
DIVERGED_ACC_BIAS_MPS2 = 2.0
DIVERGED_POS_VAR_M2 = 1e6


#: IMU steps of predicted antenna positions kept for fixes that arrive late (0.64 s at 100 Hz:
#: beyond ``gnss_max_age_s``); see :meth:`ErrorStateFilter._antenna_at`
ANTENNA_HISTORY_STEPS = 64


class ErrorStateFilter:
    """State, mechanisation, covariance and Kalman update of the error-state filter (the
    aiding measurements are in :class:`~.eskf_aiding.AidedInertialFilter`)."""

    def __init__(self, mounts: MountsConfig, site: geo.SiteFrame, *, gnss: GnssConfig | None = None,
                 loc: LocalizationConfig | None = None):
        self.mounts = mounts
        self.site = site
        self.cfg = c = loc or LocalizationConfig()
        self._sigmas = FixSigmas(gnss or GnssConfig())
        # an outage is a missed epoch, not the gap between two: a 1 Hz receiver's fixes are 1 s apart
        self._outage_after_s = max(1.0, 2.0 / float((gnss or GnssConfig()).rate_hz))
        q_m = mounts.imu.quat()
        self._q_m = q_m  # IMU sensor -> vehicle
        self._q_m_conj = geo.quat_conj(q_m)
        self._R_m = mounts.imu.rotation()
        self._r_imu = mounts.imu.position_m()
        self._r_imu_t = (float(mounts.imu.x_m), float(mounts.imu.y_m), float(mounts.imu.z_m))
        self._l_cfg = mounts.gnss.position_m()
        lat = math.radians(site.lat_deg)
        self._w_ie = (geo.EARTH_RATE_RADPS * np.array([0.0, math.cos(lat), math.sin(lat)])) if c.earth_rate else np.zeros(3)
        self._g = np.array([0.0, 0.0, -c.gravity_mps2])
        self.n = 18 if c.estimate_lever_arm else 15
        d2r = math.pi / 180.0
        self._q_gyro = (c.gyro_noise_dps_rthz * d2r) ** 2
        self._q_acc = c.acc_noise_mps2_rthz ** 2
        self._q_bg = (c.gyro_bias_rw_dps_rts * d2r) ** 2
        self._q_ba = c.acc_bias_rw_mps2_rts ** 2
        self._I3 = np.eye(3)
        self._R_m_t = tuple(tuple(float(x) for x in row) for row in self._R_m)
        self._w_ie_t = tuple(float(x) for x in self._w_ie)
        self._gmag = float(c.gravity_mps2)
        self._diag_idx = np.arange(IV, IBA + 3)
        self._q_diag = np.repeat([self._q_acc, self._q_gyro, self._q_bg, self._q_ba], 3)
        self._ev = EventLimiter("localization")
        self.counters: dict[str, int] = {}

    def _init_state(self) -> None:
        n = self.n
        self.p = np.zeros(3)
        self.v = np.zeros(3)
        self.q = np.array([1.0, 0.0, 0.0, 0.0])
        self.bg = np.zeros(3)
        self.ba = np.zeros(3)
        self._tilt_settled_said: bool | None = None  # the last tilt state an event reported
        self.lever = self._l_cfg - self._r_imu  # IMU point -> antenna, vehicle frame
        self.P = np.zeros((n, n))
        self._Phi = np.eye(n)
        self._Phi_dt = 0.0
        self._fn_dt = [0.0, 0.0, 0.0]
        self._q_extra = np.zeros(n)
        self._std_cache: tuple[np.ndarray, np.ndarray] | None = None
        self._att_ready = False
        self._initialised = False
        self._t: int | None = None  # filter time
        self._prev_w: np.ndarray | None = None
        self._prev_f: np.ndarray | None = None
        self._still = StandstillDetector.from_config(self.cfg)  # a new start learns the vibration floor again
        self._refined = False
        self._first_imu_ns: int | None = None
        self._q_imu_raw: list | None = None  # latest IMU orientation output (S -> site), unnormalised
        self._q_imu_cache: np.ndarray | None = None
        self._pending: list[GnssFix] = []
        # (t_ns, x, y, z): the antenna where the filter put it at each IMU step, less the sum of
        # the corrections made since (``_ant_shift``): a late fix is compared with the antenna at
        # its own time, not a straight-line extrapolation back from now (the tractor accelerates
        # and turns in between: 0.1 s late, 3 % of the fixes failed the gate at 10 Hz)
        self._ant_hist: deque[tuple[int, float, float, float]] = deque(maxlen=ANTENNA_HISTORY_STEPS)
        self._ant_shift = [0.0, 0.0, 0.0]
        self._last_fix_ns: int | None = None
        self._last_fix: GnssFix | None = None
        self._last_std: np.ndarray | None = None  # sigmas of the last accepted fix
        self._reanchored_for: FixType | None = None  # P already widened for this new fix type
        self._fix_type = FixType.NONE
        self._rejects: list[np.ndarray] = []
        self._in_outage = False
        self._n_imu_since = 0
        self._next_att_ns = 0
        self._w_last = np.zeros(3)
        self._nis_recent: list[float] = []


    @property
    def initialised(self) -> bool:
        return self._initialised

    def covariance(self) -> np.ndarray:
        """The error-state covariance P, propagated to the filter's time."""
        self._flush_cov()
        return self.P

    def lever_arm_estimate(self) -> tuple[np.ndarray, np.ndarray]:
        """(antenna position in the vehicle frame, its 1-sigma) as the filter knows it now; the
        1-sigma is zero unless ``estimate_lever_arm`` (the configured lever arm is taken as exact)."""
        P = self.covariance()
        sd = np.sqrt(np.maximum(np.diag(P)[IL:IL + 3], 0.0)) if self.n > 15 else np.zeros(3)
        return self.lever + self._r_imu, sd

    def acc_bias_cov(self) -> np.ndarray:
        """The 3x3 covariance of the accelerometer-bias estimate ``ba`` (vehicle frame, (m/s²)²)."""
        return self.covariance()[IBA:IBA + 3, IBA:IBA + 3].copy()

    def tilt_settled(self) -> bool | None:
        """Whether the accelerometer bias is known well enough along the vehicle's x and y
        (1-sigma ≤ ``tilt_settled_acc_bias_std_mps2``): the roll/pitch error it leaves is about
        that / g. On straight runs the bias and a tilt look alike; a heading change of ~180° or
        more (a turn) tells them apart, the filter's covariance says when (docs/localization.md,
        "Tilt settled"). None before the filter runs."""
        if not self._initialised:
            return None
        sd = math.sqrt(max(float(max(self.P[IBA, IBA], self.P[IBA + 1, IBA + 1])), 0.0))
        return sd <= self.cfg.tilt_settled_acc_bias_std_mps2

    def _check_tilt(self, t: int, out: list) -> None:
        settled = self.tilt_settled()
        if settled is None or settled == self._tilt_settled_said:
            return
        if settled:
            self._ev.always(t, "tilt_settled", Severity.INFO,
                            "Tilt settled: the IMU's accelerometer bias is learnt; heights far ahead are trustworthy", out)
        else:
            self._ev.always(t, "tilt_unsettled", Severity.WARNING,
                            "Tilt not settled: drive one full turn (a circle on the apron) so the IMU's accelerometer "
                            "bias is learnt; until then heights 10 m ahead can be 2 cm off and the density is provisional",
                            out)
        self._tilt_settled_said = settled

    def _propagate(self, dt: float, w, f) -> None:
        """Mechanisation of one IMU interval in plain float arithmetic (3-vectors and a
        quaternion: numpy's per-call overhead would dominate); the covariance is propagated in
        batches of ``COV_DT_S`` s by :meth:`_flush_cov` with the mean specific force."""
        qw, qx, qy, qz = self.q.tolist()
        px, py, pz = self.p.tolist()
        vx, vy, vz = self.v.tolist()
        bgx, bgy, bgz = self.bg.tolist()
        bax, bay, baz = self.ba.tolist()
        r00 = 1 - 2 * (qy * qy + qz * qz); r01 = 2 * (qx * qy - qw * qz); r02 = 2 * (qx * qz + qw * qy)  # noqa: E702
        r10 = 2 * (qx * qy + qw * qz); r11 = 1 - 2 * (qx * qx + qz * qz); r12 = 2 * (qy * qz - qw * qx)  # noqa: E702
        r20 = 2 * (qx * qz - qw * qy); r21 = 2 * (qy * qz + qw * qx); r22 = 1 - 2 * (qx * qx + qy * qy)  # noqa: E702
        ex, ey, ez = self._w_ie_t
        wx = w[0] - bgx - (r00 * ex + r10 * ey + r20 * ez)
        wy = w[1] - bgy - (r01 * ex + r11 * ey + r21 * ez)
        wz = w[2] - bgz - (r02 * ex + r12 * ey + r22 * ez)
        fx, fy, fz = f[0] - bax, f[1] - bay, f[2] - baz
        nx = r00 * fx + r01 * fy + r02 * fz
        ny = r10 * fx + r11 * fy + r12 * fz
        nz = r20 * fx + r21 * fy + r22 * fz
        # a = R f + g − 2 ω_ie × v
        ax = nx - 2.0 * (ey * vz - ez * vy)
        ay = ny - 2.0 * (ez * vx - ex * vz)
        az = nz - self._gmag - 2.0 * (ex * vy - ey * vx)
        h = 0.5 * dt * dt
        self.p = np.array((px + vx * dt + h * ax, py + vy * dt + h * ay, pz + vz * dt + h * az))
        self.v = np.array((vx + ax * dt, vy + ay * dt, vz + az * dt))
        tx, ty, tz = wx * dt, wy * dt, wz * dt
        a = math.sqrt(tx * tx + ty * ty + tz * tz)
        if a < 1e-12:
            cw, sk = 1.0, 0.5
        else:
            cw, sk = math.cos(0.5 * a), math.sin(0.5 * a) / a
        bw, bx, by, bz = cw, sk * tx, sk * ty, sk * tz
        q0 = qw * bw - qx * bx - qy * by - qz * bz
        q1 = qw * bx + qx * bw + qy * bz - qz * by
        q2 = qw * by - qx * bz + qy * bw + qz * bx
        q3 = qw * bz + qx * by - qy * bx + qz * bw
        nq = 1.0 / math.sqrt(q0 * q0 + q1 * q1 + q2 * q2 + q3 * q3)
        self.q = np.array((q0 * nq, q1 * nq, q2 * nq, q3 * nq))
        self._w_last = np.array((wx, wy, wz))
        acc = self._fn_dt
        acc[0] += nx * dt
        acc[1] += ny * dt
        acc[2] += nz * dt
        self._Phi_dt += dt
        if self._Phi_dt >= COV_DT_S:
            self._flush_cov()

    def _flush_cov(self) -> None:
        """P ← Φ P Φᵀ + Q Δt over the accumulated interval Δt, Φ = I + F Δt (+ the δp–δθ
        second-order term) with the mean site-frame specific force and the current R."""
        dt = self._Phi_dt
        if dt <= 0.0:
            return
        fn = np.array(self._fn_dt) / dt
        R = geo.unit_quat_to_matrix(self.q)
        Phi = self._Phi
        Sf = geo.skew(fn)
        Phi[IP:IP + 3, IV:IV + 3] = self._I3 * dt
        Phi[IP:IP + 3, ITH:ITH + 3] = -0.5 * dt * dt * Sf
        Phi[IP:IP + 3, IBA:IBA + 3] = -0.5 * dt * dt * R
        Phi[IV:IV + 3, ITH:ITH + 3] = -Sf * dt
        Phi[IV:IV + 3, IBA:IBA + 3] = -R * dt
        Phi[ITH:ITH + 3, ITH:ITH + 3] = self._I3 - geo.skew(self._w_ie) * dt
        Phi[ITH:ITH + 3, IBG:IBG + 3] = -R * dt
        P = Phi @ self.P @ Phi.T
        P[self._diag_idx, self._diag_idx] += self._q_diag * dt
        if self._q_extra.any():
            P[np.arange(self.n), np.arange(self.n)] += self._q_extra
            self._q_extra[:] = 0.0
        self.P = P
        self._fn_dt = [0.0, 0.0, 0.0]
        self._Phi_dt = 0.0

    # ------------------------------------------------------------------ corrections

    def _correct(self, r: np.ndarray, H: np.ndarray, Rm: np.ndarray, gate: float | None = None) -> tuple[bool, float]:
        """Kalman update with residual r = z − h(x); False (nothing changed) if gated out."""
        self._flush_cov()
        self._std_cache = None
        P = self.P
        PHt = P @ H.T
        S = H @ PHt + Rm
        try:
            Si = np.linalg.inv(S)
        except np.linalg.LinAlgError:
            return False, math.inf
        nis = float(r @ Si @ r)
        if gate is not None and nis > gate:
            return False, nis
        K = PHt @ Si
        dx = K @ r
        IKH = np.eye(self.n) - K @ H
        self.P = IKH @ P @ IKH.T + K @ Rm @ K.T
        self._inject(dx)
        return True, nis

    def _antenna(self) -> tuple[float, float, float]:
        """The antenna in the site frame now: p + R l."""
        qw, qx, qy, qz = self.q.tolist()
        lx, ly, lz = self.lever.tolist()
        px, py, pz = self.p.tolist()
        return (px + (1 - 2 * (qy * qy + qz * qz)) * lx + 2 * (qx * qy - qw * qz) * ly + 2 * (qx * qz + qw * qy) * lz,
                py + 2 * (qx * qy + qw * qz) * lx + (1 - 2 * (qx * qx + qz * qz)) * ly + 2 * (qy * qz - qw * qx) * lz,
                pz + 2 * (qx * qz - qw * qy) * lx + 2 * (qy * qz + qw * qx) * ly + (1 - 2 * (qx * qx + qy * qy)) * lz)

    def _record_antenna(self, t: int) -> None:
        """One IMU step's antenna into the history (after the propagation to ``t``)."""
        a, s = self._antenna(), self._ant_shift
        self._ant_hist.append((t, a[0] - s[0], a[1] - s[1], a[2] - s[2]))

    def _antenna_at(self, t: int) -> np.ndarray | None:
        """The antenna at time ``t`` from the history, with every correction since applied
        (None: ``t`` is not inside it)."""
        h = self._ant_hist
        if len(h) < 2 or not h[0][0] <= t <= h[-1][0]:
            return None
        i = len(h) - 1
        while h[i - 1][0] > t:
            i -= 1
        t0, x0, y0, z0 = h[i - 1]
        t1, x1, y1, z1 = h[i]
        w = (t - t0) / (t1 - t0) if t1 > t0 else 1.0
        s = self._ant_shift
        return np.array((x0 + w * (x1 - x0) + s[0], y0 + w * (y1 - y0) + s[1], z0 + w * (z1 - z0) + s[2]))

    def _inject(self, dx: np.ndarray) -> None:
        a0 = self._antenna() if self._ant_hist else None
        self._inject_state(dx)
        if a0 is not None:
            # a correction moves the whole recent track with the antenna: the errors it removes
            # were there before as well (they change over seconds, the history spans 0.64 s)
            a1, s = self._antenna(), self._ant_shift
            self._ant_shift = [s[0] + a1[0] - a0[0], s[1] + a1[1] - a0[1], s[2] + a1[2] - a0[2]]

    def _inject_state(self, dx: np.ndarray) -> None:
        self.p = self.p + dx[IP:IP + 3]
        self.v = self.v + dx[IV:IV + 3]
        q = geo.quat_product(geo.quat_from_rotvec(dx[ITH:ITH + 3]), self.q)
        self.q = q / math.sqrt(float(q @ q))
        self.bg = self.bg + dx[IBG:IBG + 3]
        self.ba = self.ba + dx[IBA:IBA + 3]
        if self.n > 15:
            self.lever = self.lever + dx[IL:IL + 3]

    # ------------------------------------------------------------------ output and health

    def _check_divergence(self, t: int, out: list) -> bool:
        bad = not (np.all(np.isfinite(self.p)) and np.all(np.isfinite(self.v)) and np.all(np.isfinite(self.P)))
        bad = bad or float(np.linalg.norm(self.v)) > DIVERGED_SPEED_MPS or float(np.linalg.norm(self.bg)) > DIVERGED_GYRO_BIAS_RAD
        bad = bad or float(np.linalg.norm(self.ba)) > DIVERGED_ACC_BIAS_MPS2 or float(np.trace(self.P[0:3, 0:3])) > DIVERGED_POS_VAR_M2
        if bad:
            self.counters["diverged"] += 1
            self._ev.always(t, "localization_diverged", Severity.ERROR,
                            "Localization diverged (implausible velocity, biases or covariance); re-initialising", out)
            self._reinit(t, out)
        return bad

    def _reinit(self, t: int, out: list, count: bool = True) -> None:
        if count:
            self.counters["reinit"] += 1
        self._init_state()


__all__ = ["ErrorStateFilter", "IBA", "IBG", "IL", "IP", "ITH", "IV"]
