"""Vehicle pose in the site frame from the IMU orientation and GNSS positions (DESIGN §5, §6).

This is the first, deliberately simple filter; the error-state Kalman filter of DESIGN §6
replaces it behind the same interface (:class:`PoseEstimator`): ``update(msg)`` takes
:class:`ImuSample` / :class:`GnssFix` and returns the :class:`Pose` and :class:`Event`
messages it produced.

Equations (quaternions (w, x, y, z), Hamilton, "A -> B" maps vectors from A to B):

* attitude   q_site_vehicle = q_site_S ⊗ conj(q_vehicle_S),  q_vehicle_S = mount_quat(mounts.imu)
  (the IMU adapter already delivers q_site_S in ENU / true north);
* position   p_vehicle = p_antenna − R_site_vehicle · l_gnss,  l_gnss = (x, y, z) of mounts.gnss,
  p_antenna = site.geodetic_to_enu(lat, lon, alt_msl + geoid_sep), R taken at the fix time;
* velocity   v_k = v_{k−1} + α (Δp/Δt − v_{k−1}),  α = 1 − exp(−Δt/τ)  (first-order low-pass
  of successive vehicle-origin positions, so body rotation does not leak in through the lever);
* between fixes, at every IMU sample:  p(t) = p_fix + v · (t − t_fix),
  σ_h(t)² = σ_fix² + (σ_v · |t − t_fix|)²  — dead-reckoning for at most ``max_dead_reckoning_s``.

Also :class:`PoseHistory`, the ring buffer the mapper interpolates per beam.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from .. import geo
from ..config import GnssConfig, LocalizationConfig, MountsConfig
from ..messages import Event, FixType, GnssFix, ImuSample, Pose, Severity
from ._events import EventLimiter

_NS = 1e-9


class PoseEstimator(Protocol):
    """What the localization worker needs from any pose filter."""

    def update(self, msg: object) -> list[Pose | Event]: ...

    def status(self) -> dict: ...

    def reset(self) -> None: ...


def _finite_vec(a: np.ndarray | None, n: int) -> bool:
    return a is not None and np.shape(a) == (n,) and bool(np.all(np.isfinite(a)))


class Localizer:
    """IMU attitude + GNSS position with constant-velocity propagation between fixes.

    Parameters beyond ``mounts`` and ``site`` are tuning with physical meaning:

    * ``gnss``: per-fix-type default 1-sigma used when a fix carries NaN std fields;
    * ``att_std_rad``: 1-sigma (roll, pitch, yaw) reported with each pose. The MTi-28A's
      short-term orientation noise, not its slowly varying dynamic bias (which a per-point
      weight cannot represent);
    * ``velocity_tau_s``: time constant τ of the velocity low-pass;
    * ``velocity_std_mps``: σ_v, growth of position std while dead-reckoning;
    * ``max_dead_reckoning_s``: no poses are emitted further than this from the last fix;
    * ``max_speed_mps``: fixes implying a faster jump than this (beyond their std) are rejected;
    * ``reinit_after``: that many consecutive rejected jumps re-initialise on the new position
      (a genuine relocation, e.g. after a long outage, must not lock the filter out forever);
    * ``max_site_distance_m``: fixes further from the silo datum are absurd (wrong datum or a
      corrupted sentence) and rejected.
    """

    def __init__(
        self,
        mounts: MountsConfig,
        site: geo.SiteFrame,
        *,
        gnss: GnssConfig | None = None,
        att_std_rad: tuple[float, float, float] = (math.radians(0.1), math.radians(0.1), math.radians(0.5)),
        velocity_tau_s: float = 0.3,
        velocity_std_mps: float = 0.2,
        max_dead_reckoning_s: float = 1.0,
        max_speed_mps: float = 15.0,
        reinit_after: int = 5,
        max_site_distance_m: float = 20_000.0,
        max_attitude_age_s: float = 0.5,
    ):
        self.mounts = mounts
        self.site = site
        g = gnss or GnssConfig()
        self._default_std_h = {
            FixType.RTK_FIXED: g.std_rtk_fixed_m,
            FixType.RTK_FLOAT: g.std_rtk_float_m,
            FixType.DGPS: g.std_dgps_m,
            FixType.SINGLE: g.std_single_m,
        }
        self._vertical_factor = g.vertical_factor
        self.att_std_rad = np.asarray(att_std_rad, dtype=float)
        self.velocity_tau_s = float(velocity_tau_s)
        self.velocity_std_mps = float(velocity_std_mps)
        self.max_dr_ns = int(max_dead_reckoning_s * 1e9)
        self.max_speed_mps = float(max_speed_mps)
        self.reinit_after = int(reinit_after)
        self.max_site_distance_m = float(max_site_distance_m)
        self.max_attitude_age_ns = int(max_attitude_age_s * 1e9)

        self._q_S_vehicle = geo.quat_conj(geo.mount_quat(mounts.imu.roll_deg, mounts.imu.pitch_deg, mounts.imu.yaw_deg))
        self._lever_gnss = np.array([mounts.gnss.x_m, mounts.gnss.y_m, mounts.gnss.z_m])
        self._ev = EventLimiter("localization")
        self.counters: dict[str, int] = {}
        self.reset()

    # ------------------------------------------------------------------ public

    def reset(self) -> None:
        """Forget all state (a new session, or the ESKF's divergence recovery)."""
        # recent attitudes, to take R at a fix's own time (IMU and GNSS arrive interleaved)
        self._att_t = np.zeros(64, dtype=np.int64)
        self._att_q = np.zeros((64, 4))
        self._att_n = 0
        self._att_i = 0
        self._last_imu_ns: int | None = None
        self._last_gnss_ns: int | None = None
        self._fix_t_ns: int | None = None  # last accepted fix
        self._fix_p: np.ndarray | None = None  # vehicle origin at the last fix (site ENU)
        self._fix_std = np.zeros(3)
        self._fix_type = FixType.NONE
        self._pending_antenna: tuple[int, np.ndarray, np.ndarray, FixType] | None = None
        self._vel = np.zeros(3)
        self._rejected_in_row = 0
        self._initialised = False
        self._in_outage = False
        for k in ("imu", "gnss", "poses", "imu_rejected", "gnss_rejected", "gnss_no_fix", "gnss_jumps",
                  "reinit", "dead_reckoning_exceeded"):
            self.counters[k] = 0

    @property
    def initialised(self) -> bool:
        return self._initialised

    def status(self) -> dict:
        return {
            "state": "tracking" if self._initialised and not self._in_outage else ("outage" if self._initialised else "waiting"),
            "ok": self._initialised and not self._in_outage,
            "fix": self._fix_type.label,
            "counters": dict(self.counters),
        }

    def update(self, msg: object) -> list[Pose | Event]:
        out: list[Pose | Event] = []
        if isinstance(msg, ImuSample):
            self._on_imu(msg, out)
        elif isinstance(msg, GnssFix):
            self._on_gnss(msg, out)
        return out

    # ------------------------------------------------------------------ IMU

    def _on_imu(self, s: ImuSample, out: list) -> None:
        self.counters["imu"] += 1
        t = int(s.t_ns)
        if self._last_imu_ns is not None and t <= self._last_imu_ns:
            self._reject_imu(t, out, "imu_time_backwards",
                             f"IMU sample time went backwards by {(self._last_imu_ns - t) * 1e-6:.1f} ms; sample ignored",
                             dt_ms=(t - self._last_imu_ns) * 1e-6)
            return
        q = s.quat_enu_wxyz
        if q is None:
            self._reject_imu(t, out, "imu_no_orientation",
                             "IMU samples carry no orientation; configure the MTi output to quaternion or Euler")
            return
        q = np.asarray(q, dtype=float)
        bad = not _finite_vec(q, 4)
        for v in (s.acc_mps2, s.gyro_radps):
            if v is not None and not _finite_vec(np.asarray(v, dtype=float), 3):
                bad = True
        if bad:
            self._reject_imu(t, out, "imu_invalid", "IMU sample with NaN/inf values ignored (check the serial link)")
            return
        n = float(np.linalg.norm(q))
        if abs(n - 1.0) > 0.05:
            self._reject_imu(t, out, "imu_invalid", f"IMU orientation is not a unit quaternion (norm {n:.3f}); ignored", norm=n)
            return
        self._last_imu_ns = t
        q_site_vehicle = geo.quat_mul(q / n, self._q_S_vehicle)
        if q_site_vehicle[0] < 0:  # one hemisphere, so slerp between neighbours takes the short way
            q_site_vehicle = -q_site_vehicle
        self._att_t[self._att_i] = t
        self._att_q[self._att_i] = q_site_vehicle
        self._att_i = (self._att_i + 1) % len(self._att_t)
        self._att_n = min(self._att_n + 1, len(self._att_t))

        if self._pending_antenna is not None:  # a fix came before any attitude
            ft, p_ant, std, fix = self._pending_antenna
            self._pending_antenna = None
            self._accept_fix(ft, p_ant, std, fix, out, first=True)
        if not self._initialised:
            return
        dt_ns = t - self._fix_t_ns
        if dt_ns > self.max_dr_ns:
            if not self._in_outage:
                self._in_outage = True
                self.counters["dead_reckoning_exceeded"] += 1
                self._ev.always(t, "gnss_outage", Severity.WARNING,
                                f"No usable GNSS fix for {dt_ns * _NS:.1f} s; poses paused until the fix returns", out)
            return
        dt = dt_ns * _NS
        pos = self._fix_p + self._vel * dt
        dr = self.velocity_std_mps * abs(dt)
        std = np.sqrt(self._fix_std**2 + np.array([dr * dr, dr * dr, dr * dr]))
        self.counters["poses"] += 1
        out.append(Pose(t, pos, q_site_vehicle, self._vel.copy(), std, self.att_std_rad.copy(), self._fix_type))

    def _reject_imu(self, t: int, out: list, kind: str, message: str, **data) -> None:
        self.counters["imu_rejected"] += 1
        self._ev.make(t, kind, Severity.WARNING, message, out, **data)

    def _attitude_at(self, t_ns: int) -> np.ndarray | None:
        if self._att_n == 0:
            return None
        ts = self._att_t[: self._att_n] if self._att_n < len(self._att_t) else self._att_t
        k = int(np.argmin(np.abs(ts - t_ns)))
        if abs(int(ts[k]) - t_ns) > self.max_attitude_age_ns:
            return None
        return self._att_q[k]

    # ------------------------------------------------------------------ GNSS

    def _on_gnss(self, f: GnssFix, out: list) -> None:
        self.counters["gnss"] += 1
        t = int(f.t_ns)
        if self._last_gnss_ns is not None and t <= self._last_gnss_ns:
            self._reject_gnss(t, out, "gnss_time_backwards",
                              f"GNSS fix time went backwards by {(self._last_gnss_ns - t) * 1e-6:.1f} ms; fix ignored")
            return
        if f.fix == FixType.NONE:
            self.counters["gnss_no_fix"] += 1
            self._last_gnss_ns = t
            return
        vals = (f.lat_deg, f.lon_deg, f.alt_msl_m, f.geoid_sep_m)
        if not all(math.isfinite(v) for v in vals) or abs(f.lat_deg) > 90 or abs(f.lon_deg) > 180 or abs(f.height_m) > 10_000:
            self._reject_gnss(t, out, "gnss_invalid", "GNSS fix with NaN/inf or impossible coordinates ignored",
                              lat=f.lat_deg, lon=f.lon_deg, alt=f.alt_msl_m)
            return
        p_ant = np.asarray(self.site.geodetic_to_enu(f.lat_deg, f.lon_deg, f.height_m), dtype=float)
        dist = float(np.linalg.norm(p_ant))
        if dist > self.max_site_distance_m:
            self._reject_gnss(t, out, "gnss_far_from_site",
                              f"GNSS position is {dist / 1000:.1f} km from the silo datum; check the silo datum in the config",
                              distance_m=dist)
            return
        self._last_gnss_ns = t
        std = self._std_of(f)
        if self._att_n == 0:
            self._pending_antenna = (t, p_ant, std, f.fix)
            return
        self._accept_fix(t, p_ant, std, f.fix, out, first=not self._initialised)

    def _std_of(self, f: GnssFix) -> np.ndarray:
        d = self._default_std_h.get(f.fix, self._default_std_h[FixType.SINGLE])
        e = f.std_east_m if math.isfinite(f.std_east_m) and f.std_east_m > 0 else d
        n = f.std_north_m if math.isfinite(f.std_north_m) and f.std_north_m > 0 else d
        u = f.std_up_m if math.isfinite(f.std_up_m) and f.std_up_m > 0 else self._vertical_factor * max(e, n)
        return np.array([e, n, u], dtype=float)

    def _accept_fix(self, t: int, p_ant: np.ndarray, std: np.ndarray, fix: FixType, out: list, first: bool) -> None:
        q = self._attitude_at(t)
        if q is None:  # attitude too old to place the lever arm: use the newest one
            q = self._att_q[(self._att_i - 1) % len(self._att_t)]
        p = p_ant - geo.quat_rotate(q, self._lever_gnss)
        if first:
            self._init_at(t, p, std, fix, out, "localization_ready",
                          f"Localization ready ({fix.label}); poses are being produced")
            return
        dt = (t - self._fix_t_ns) * _NS
        # jump gate: distance from the prediction against what speed and both stds allow
        pred = self._fix_p + self._vel * dt
        sig = math.hypot(float(np.hypot(*self._fix_std[:2])), float(np.hypot(*std[:2])))
        jump = float(np.hypot(*(p - pred)[:2]))
        allowed = self.max_speed_mps * dt + 5.0 * sig + 0.5
        if jump > allowed:
            self._rejected_in_row += 1
            self.counters["gnss_jumps"] += 1
            if self._rejected_in_row >= self.reinit_after:
                self._init_at(t, p, std, fix, out, "gnss_reinit",
                              f"GNSS position moved {jump:.1f} m and stayed there; localization re-initialised")
                return
            self._reject_gnss(t, out, "gnss_jump",
                              f"GNSS position jumped {jump:.1f} m (allowed {allowed:.1f} m); fix ignored",
                              jump_m=jump, allowed_m=allowed)
            return
        self._rejected_in_row = 0
        if 0.0 < dt <= 2.0:
            alpha = 1.0 - math.exp(-dt / self.velocity_tau_s)
            self._vel = self._vel + alpha * ((p - self._fix_p) / dt - self._vel)
        else:  # too long since the last fix for a difference to mean a velocity
            self._vel = np.zeros(3)
        if self._in_outage:
            self._in_outage = False
            self._ev.always(t, "gnss_recovered", Severity.INFO, f"GNSS fix back ({fix.label}); poses resumed", out)
        self._fix_t_ns, self._fix_p, self._fix_std, self._fix_type = t, p, std, fix

    def _init_at(self, t: int, p: np.ndarray, std: np.ndarray, fix: FixType, out: list, kind: str, message: str) -> None:
        if kind == "gnss_reinit":
            self.counters["reinit"] += 1
        self._fix_t_ns, self._fix_p, self._fix_std, self._fix_type = t, p, std, fix
        self._vel = np.zeros(3)
        self._rejected_in_row = 0
        self._initialised = True
        self._in_outage = False
        self._ev.always(t, kind, Severity.INFO if kind == "localization_ready" else Severity.WARNING, message, out,
                        fix=fix.label)

    def _reject_gnss(self, t: int, out: list, kind: str, message: str, **data) -> None:
        self.counters["gnss_rejected"] += 1
        self._ev.make(t, kind, Severity.WARNING, message, out, **data)


# ---------------------------------------------------------------------------- pose history


@dataclass(frozen=True, eq=False)
class PoseSamples:
    """Poses interpolated at N times (``valid`` False where the history does not cover a time;
    the other arrays hold NaN there)."""

    valid: np.ndarray  # (N,) bool
    position_m: np.ndarray  # (N, 3)
    rotation: np.ndarray  # (N, 3, 3) vehicle -> site
    pos_std_m: np.ndarray  # (N, 3)
    att_std_rad: np.ndarray  # (N, 3)


def _slerp_many(q0: np.ndarray, q1: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Vectorised slerp q(f) = sin((1−f)θ)/sinθ · q0 + sin(fθ)/sinθ · q1, nlerp when θ is tiny."""
    d = np.sum(q0 * q1, axis=-1)
    q1 = np.where((d < 0)[:, None], -q1, q1)
    d = np.abs(d)
    f = f[:, None]
    near = d > 0.9995
    th = np.arccos(np.clip(d, -1.0, 1.0))[:, None]
    s = np.sin(th)
    s = np.where(s < 1e-12, 1.0, s)
    w0 = np.where(near[:, None], 1.0 - f, np.sin((1.0 - f) * th) / s)
    w1 = np.where(near[:, None], f, np.sin(f * th) / s)
    q = w0 * q0 + w1 * q1
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def _quat_to_matrix_unit(q: np.ndarray) -> np.ndarray:
    """(N, 4) unit quaternions -> (N, 3, 3) rotation matrices (geo.quat_to_matrix without the
    re-normalisation and the generic reshaping, for the per-beam hot path)."""
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    m = np.empty((q.shape[0], 3, 3))
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz, wx, wy, wz = x * y, x * z, y * z, w * x, w * y, w * z
    m[:, 0, 0] = 1 - 2 * (yy + zz)
    m[:, 0, 1] = 2 * (xy - wz)
    m[:, 0, 2] = 2 * (xz + wy)
    m[:, 1, 0] = 2 * (xy + wz)
    m[:, 1, 1] = 1 - 2 * (xx + zz)
    m[:, 1, 2] = 2 * (yz - wx)
    m[:, 2, 0] = 2 * (xz - wy)
    m[:, 2, 1] = 2 * (yz + wx)
    m[:, 2, 2] = 1 - 2 * (xx + yy)
    return m


class PoseHistory:
    """Ring buffer of poses with O(log n) interpolation (lerp position, slerp attitude).

    Storage is a linear buffer of twice the capacity; when it fills, the newest ``capacity``
    entries are moved to the front (amortised O(1) per add). The live window is therefore
    always one contiguous, sorted slice, which ``np.searchsorted`` needs.

    Interpolation is refused (None / ``valid`` False) outside [oldest, latest] and across gaps
    longer than ``max_gap_ns`` (a GNSS outage must not be bridged by a straight line).
    """

    def __init__(self, capacity: int = 4096, max_gap_ns: int = 200_000_000):
        self.capacity = int(capacity)
        self.max_gap_ns = int(max_gap_ns)
        n = 2 * self.capacity
        self._t = np.zeros(n, dtype=np.int64)
        # one packed row per pose (position, quaternion, velocity, pos std, att std) so a
        # vectorised lookup gathers each bracket once
        self._d = np.zeros((n, 16))
        self._p = self._d[:, 0:3]
        self._q = self._d[:, 3:7]
        self._v = self._d[:, 7:10]
        self._ps = self._d[:, 10:13]
        self._as = self._d[:, 13:16]
        self._fix = np.zeros(n, dtype=np.int8)
        self._a = 0  # live window is [_a, _b)
        self._b = 0

    def __len__(self) -> int:
        return self._b - self._a

    def clear(self) -> None:
        self._a = self._b = 0

    @property
    def latest_t_ns(self) -> int | None:
        return int(self._t[self._b - 1]) if self._b > self._a else None

    @property
    def oldest_t_ns(self) -> int | None:
        return int(self._t[self._a]) if self._b > self._a else None

    def add(self, pose: Pose) -> bool:
        """Append a pose; False (and nothing stored) unless its time is after the latest."""
        t = int(pose.t_ns)
        if self._b > self._a and t <= self._t[self._b - 1]:
            return False
        if self._b == len(self._t):
            keep = self.capacity - 1
            src = slice(self._b - keep, self._b)
            for arr in (self._t, self._d, self._fix):
                arr[:keep] = arr[src]
            self._a, self._b = 0, keep
        elif self._b - self._a >= self.capacity:
            self._a += 1
        i = self._b
        q = np.asarray(pose.quat_wxyz, dtype=float)
        q = q / np.linalg.norm(q)
        if self._b > self._a and np.dot(q, self._q[i - 1]) < 0:
            q = -q  # keep neighbours in one hemisphere
        self._t[i] = t
        self._p[i] = pose.position_m
        self._q[i] = q
        self._v[i] = pose.velocity_mps
        self._ps[i] = pose.pos_std_m
        self._as[i] = pose.att_std_rad
        self._fix[i] = int(pose.fix)
        self._b += 1
        return True

    def latest(self) -> Pose | None:
        if self._b == self._a:
            return None
        return self._pose_at_index(self._b - 1)

    def _pose_at_index(self, i: int) -> Pose:
        return Pose(int(self._t[i]), self._p[i].copy(), self._q[i].copy(), self._v[i].copy(), self._ps[i].copy(),
                    self._as[i].copy(), FixType(int(self._fix[i])))

    def covers(self, t0_ns: int, t1_ns: int) -> bool:
        """True if [t0, t1] lies inside the history (gaps are checked per sample)."""
        return self._b > self._a and self._t[self._a] <= t0_ns and t1_ns <= self._t[self._b - 1]

    def _bracket(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Indices i0, i1 (absolute), fraction f and validity for times t (int64 ns)."""
        ts = self._t[self._a : self._b]
        n = len(ts)
        if n == 0:
            z = np.zeros(t.shape, dtype=np.int64)
            return z, z, np.zeros(t.shape), np.zeros(t.shape, dtype=bool)
        k = np.searchsorted(ts, t, side="right") - 1  # ts[k] <= t < ts[k+1]
        valid = (k >= 0) & (t <= ts[-1])
        k = np.clip(k, 0, n - 1)
        k1 = np.minimum(k + 1, n - 1)
        dt = (ts[k1] - ts[k]).astype(np.float64)
        f = np.where(dt > 0, (t - ts[k]) / np.where(dt > 0, dt, 1.0), 0.0)
        valid &= dt <= self.max_gap_ns
        return k + self._a, k1 + self._a, f, valid

    def at(self, t_ns: int) -> Pose | None:
        """The pose at ``t_ns`` interpolated between its neighbours, None if not covered."""
        i0, i1, f, ok = self._bracket(np.array([int(t_ns)], dtype=np.int64))
        if not ok[0]:
            return None
        i0, i1, fr = int(i0[0]), int(i1[0]), float(f[0])
        if i0 == i1 or fr == 0.0:
            p = self._pose_at_index(i0)
            return p if p.t_ns == t_ns else Pose(int(t_ns), p.position_m, p.quat_wxyz, p.velocity_mps, p.pos_std_m,
                                                  p.att_std_rad, p.fix)
        lerp = lambda a: (1.0 - fr) * a[i0] + fr * a[i1]  # noqa: E731
        q = _slerp_many(self._q[i0][None], self._q[i1][None], np.array([fr]))[0]
        fix = FixType(int(min(self._fix[i0], self._fix[i1])))
        return Pose(int(t_ns), lerp(self._p), q, lerp(self._v), lerp(self._ps), lerp(self._as), fix)

    def sample(self, t_ns: np.ndarray) -> PoseSamples:
        """Vectorised interpolation at many times (per-beam de-skew)."""
        t = np.asarray(t_ns, dtype=np.int64)
        i0, i1, f, ok = self._bracket(t)
        fc = f[:, None]
        d0, d1 = self._d[i0], self._d[i1]
        d = d0 + fc * (d1 - d0)  # lerp of every column; the quaternion part is the nlerp numerator
        pos, ps, ast = d[:, 0:3], d[:, 10:13], d[:, 13:16]
        q0, q1 = d0[:, 3:7], d1[:, 3:7]
        if np.min(np.sum(q0 * q1, axis=1)) > 0.9995:  # neighbours 10 ms apart: nlerp is exact to 1e-7 rad
            q = d[:, 3:7]
            q = q / np.sqrt(np.sum(q * q, axis=1))[:, None]
        else:
            q = _slerp_many(q0, q1, f)
        rot = _quat_to_matrix_unit(q)
        if not ok.all():
            bad = ~ok
            pos[bad] = np.nan
            rot[bad] = np.nan
            ps[bad] = np.nan
            ast[bad] = np.nan
        return PoseSamples(ok, pos, rot, ps, ast)

    def positions_and_rotations_at(self, t_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(positions (N, 3), rotations vehicle -> site (N, 3, 3)); NaN where not covered."""
        s = self.sample(t_ns)
        return s.position_m, s.rotation


# ---------------------------------------------------------------------------- the error-state filter

EARTH_RATE_RADPS = 7.2921150e-5  # WGS84 (NIMA TR8350.2)


def _skew(v) -> np.ndarray:
    x, y, z = v
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def _rot(q) -> np.ndarray:
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def _qexp(th) -> np.ndarray:
    """Quaternion of the rotation vector th (exact)."""
    a = math.sqrt(th[0] * th[0] + th[1] * th[1] + th[2] * th[2])
    if a < 1e-12:
        return np.array([1.0, 0.5 * th[0], 0.5 * th[1], 0.5 * th[2]])
    s = math.sin(0.5 * a) / a
    return np.array([math.cos(0.5 * a), s * th[0], s * th[1], s * th[2]])


def _qmul(a, b) -> np.ndarray:
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return np.array([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw])


def _rotvec_of_matrix(m) -> np.ndarray:
    """Log map of a rotation matrix (rotation vector), robust away from 180°."""
    c = max(-1.0, min(1.0, 0.5 * (m[0, 0] + m[1, 1] + m[2, 2] - 1.0)))
    a = math.acos(c)
    v = np.array([m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1]])
    if a < 1e-9:
        return 0.5 * v
    return v * (a / (2.0 * math.sin(a)))


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


# error-state indices
IP, IV, ITH, IBG, IBA, IL = 0, 3, 6, 9, 12, 15
_COV_DT = 0.05  # covariance propagation batch (s)
LEVER_XY_STD_M = 0.5  # prior 1-sigma of the estimated lever arm, horizontal ...
LEVER_Z_STD_M = 0.03  # ... and vertical (measured with a tape; unobservable on level ground)


class EskfLocalizer:
    """Error-state Kalman filter: IMU-driven local-level ENU mechanisation, GNSS/ZUPT/NHC/
    course/IMU-orientation corrections (docs/localization.md has the equations and tuning).

    Nominal state: position ``p`` and velocity ``v`` of the IMU point (site ENU), attitude
    ``q`` vehicle -> site, gyro bias ``bg`` and accelerometer bias ``ba`` (vehicle frame), and
    with ``estimate_lever_arm`` the antenna lever arm ``l`` (vehicle frame). Error state
    ``[δp, δv, δθ, δbg, δba(, δl)]`` with the attitude error in the site frame:
    ``R_true = Exp(δθ) R``. Poses are reported for the vehicle origin, ``p − R r_imu``.
    """

    def __init__(self, mounts: MountsConfig, site: geo.SiteFrame, *, gnss: GnssConfig | None = None,
                 loc: LocalizationConfig | None = None):
        self.mounts = mounts
        self.site = site
        self.cfg = c = loc or LocalizationConfig()
        g = gnss or GnssConfig()
        self._default_std_h = {FixType.RTK_FIXED: g.std_rtk_fixed_m, FixType.RTK_FLOAT: g.std_rtk_float_m,
                               FixType.DGPS: g.std_dgps_m, FixType.SINGLE: g.std_single_m}
        self._vertical_factor = g.vertical_factor
        q_m = geo.mount_quat(mounts.imu.roll_deg, mounts.imu.pitch_deg, mounts.imu.yaw_deg)
        self._q_m = q_m  # IMU sensor -> vehicle
        self._q_m_conj = geo.quat_conj(q_m)
        self._R_m = geo.quat_to_matrix(q_m)
        self._r_imu = np.array([mounts.imu.x_m, mounts.imu.y_m, mounts.imu.z_m])
        self._r_imu_t = (float(mounts.imu.x_m), float(mounts.imu.y_m), float(mounts.imu.z_m))
        self._l_cfg = np.array([mounts.gnss.x_m, mounts.gnss.y_m, mounts.gnss.z_m])
        lat = math.radians(site.lat_deg)
        self._w_ie = (EARTH_RATE_RADPS * np.array([0.0, math.cos(lat), math.sin(lat)])) if c.earth_rate else np.zeros(3)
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
        self._acc_range = float(c.acc_range_mps2)
        self._gyro_range = math.radians(c.gyro_range_dps)
        self._diag_idx = np.arange(IV, IBA + 3)
        self._q_diag = np.repeat([self._q_acc, self._q_gyro, self._q_bg, self._q_ba], 3)
        self._ev = EventLimiter("localization")
        self.counters: dict[str, int] = {}
        self.selftest = None
        self.emit_poses = True  # False for a shadow filter whose state alone is used
        self.reset()

    # ------------------------------------------------------------------ public

    def reset(self) -> None:
        self._init_state()
        for k in ("imu", "gnss", "poses", "imu_rejected", "gnss_rejected", "gnss_no_fix", "gnss_jumps",
                  "gnss_offsets_accepted", "gnss_used", "zupt", "nhc", "cog", "imu_att_used", "imu_heading_rejected",
                  "imu_saturated", "gnss_fix_type_changes", "reinit", "diverged", "dead_reckoning_exceeded"):
            self.counters[k] = 0
        self._last_imu_ns: int | None = None
        self._last_gnss_ns: int | None = None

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
        self._win_w: list[np.ndarray] = []
        self._win_f: list[np.ndarray] = []
        self._static_n = 0
        self._static_sum_f = np.zeros(3)
        self._static_sum_w = np.zeros(3)
        self._refined = False
        self._first_imu_ns: int | None = None
        self._q_imu_raw: list | None = None  # latest IMU orientation output (S -> site), unnormalised
        self._q_imu_cache: np.ndarray | None = None
        self._pending: list[GnssFix] = []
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

    @property
    def _q_imu_vehicle(self) -> np.ndarray | None:
        """The IMU's latest orientation output as vehicle -> site (None without one)."""
        if self._q_imu_raw is None:
            return None
        if self._q_imu_cache is None:
            self._q_imu_cache = geo.quat_normalize(_qmul(np.array(self._q_imu_raw), self._q_m_conj))
        return self._q_imu_cache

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
        acc = [float(x) for x in s.acc_mps2]
        gyr = [float(x) for x in s.gyro_radps]
        q = None if s.quat_enu_wxyz is None else [float(x) for x in s.quat_enu_wxyz]
        if len(acc) != 3 or len(gyr) != 3 or not all(map(math.isfinite, acc + gyr)) or (
                q is not None and (len(q) != 4 or not all(map(math.isfinite, q)))):
            self._reject_imu(t, out, "imu_invalid", "IMU sample with NaN/inf values ignored (check the serial link)")
            return
        # saturation: a real sensor clips at its range; a value beyond it (a simulator or link
        # artefact) is clipped the same way, and the unknown excess is added to the covariance.
        # Beyond ten times the range it is no reading at all (a corrupted frame): rejected.
        sat = 0, 0
        ar, gr = self._acc_range, self._gyro_range
        if max(map(abs, acc)) > 10.0 * ar or max(map(abs, gyr)) > 10.0 * gr:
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
        self._win_w.append(w)
        self._win_f.append(f)
        if len(self._win_w) > 25:
            del self._win_w[0], self._win_f[0]
        if not self._att_ready:
            self._try_level(t, np.array(w), np.array(f), out)
            self._prev_w, self._prev_f = w, f
            return
        if not self._refined:
            self._refine_level(np.array(w), np.array(f))
        dt = (t - self._t) * _NS
        if dt > 0.5:  # IMU gap: integrating across it would be fiction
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
        # pending GNSS fixes whose time the IMU has now reached
        while self._pending and self._pending[0].t_ns <= t:
            self._apply_fix(self._pending.pop(0), out)
        if not self._initialised:
            return
        if self._n_imu_since % 10 == 0:
            self._zupt_or_nhc()
        if self.cfg.fuse_imu_orientation and self._q_imu_vehicle is not None and t >= self._next_att_ns:
            self._next_att_ns = t + int(1e9 / self.cfg.imu_orientation_hz)
            self._imu_attitude_update(t, out)
        if self._n_imu_since % 10 == 5 and self._check_divergence(t, out):
            return
        if self.emit_poses:
            self._emit_pose(t, out)

    def _count_static(self, w: np.ndarray, f: np.ndarray) -> bool:
        """Accumulate the standstill sums while the window is still; reset them otherwise."""
        c = self.cfg
        # window statistics only: a single sample's |f| swings by ±0.5 m/s² with the engine's
        # vibration, which would reset the standstill count every second or so
        Fw = np.array(self._win_f)
        still = (len(self._win_f) >= 10 and float(np.max(np.std(Fw, axis=0))) < c.zupt_acc_std_mps2
                 and float(np.linalg.norm(np.mean(np.array(self._win_w), axis=0))) < math.radians(max(c.zupt_gyro_dps, 0.5))
                 and abs(float(np.linalg.norm(Fw.mean(axis=0))) - c.gravity_mps2) < 0.5)
        if still:
            self._static_n += 1
            self._static_sum_f += f
            self._static_sum_w += w
        else:
            self._static_n = 0
            self._static_sum_f[:] = 0.0
            self._static_sum_w[:] = 0.0
        return still

    def _level_stds(self, n: int) -> tuple[float, float]:
        """(tilt, gyro bias) 1-sigma of a levelling over n static samples: the spread of the
        last window (engine vibration included) gives the standard error of the means."""
        c = self.cfg
        d2r = math.pi / 180
        sw = float(np.max(np.std(np.array(self._win_w), axis=0)))
        sf = float(np.max(np.std(np.array(self._win_f), axis=0)))
        tilt_std = max(c.init_acc_bias_std_mps2 / c.gravity_mps2, sf / math.sqrt(n) / c.gravity_mps2, 1e-4)
        bg_std = max(c.gyro_noise_dps_rthz * d2r / math.sqrt(n * 0.01), sw / math.sqrt(n), 0.02 * d2r)
        return tilt_std, bg_std

    def _refine_level(self, w: np.ndarray, f: np.ndarray) -> None:
        """Once, if the standstill of the levelling lasts ``level_refine_s``: roll, pitch and
        gyro bias again from its longer means (the quick levelling lets poses start early)."""
        c = self.cfg
        if not self._count_static(w, f):
            self._refined = True  # it moved: the filter refines the tilt from here on
            return
        if self._static_n < int(c.level_refine_s * 100):
            return
        self._refined = True
        self._flush_cov()
        n = self._static_n
        fm = self._static_sum_f / n  # the tilt/acc-bias split is not observable at rest: as at the start
        self.ba = np.zeros(3)
        _, _, yaw = geo.quat_to_euler(self.q)
        self.q = geo.euler_to_quat(math.atan2(fm[1], fm[2]), math.atan2(-fm[0], math.hypot(fm[1], fm[2])), float(yaw))
        R = _rot(self.q)
        self.bg = self._static_sum_w / n - R.T @ self._w_ie
        tilt_std, bg_std = self._level_stds(n)
        P = self.P
        for i, sd in ((ITH, tilt_std), (ITH + 1, tilt_std)) + tuple((IBG + k, bg_std) for k in range(3)) + tuple(
                (IBA + k, c.init_acc_bias_std_mps2) for k in range(3)):
            P[i, :] = 0.0
            P[:, i] = 0.0
            P[i, i] = sd * sd
        self._std_cache = None

    def _try_level(self, t: int, w: np.ndarray, f: np.ndarray, out: list) -> None:
        """Roll/pitch from gravity while static (heading from the IMU orientation output)."""
        c = self.cfg
        if self._first_imu_ns is None:
            self._first_imu_ns = t
        # window statistics only: a single sample's |f| swings by ±0.5 m/s² with the engine's
        # vibration, which would reset the standstill count every second or so
        self._count_static(w, f)
        need = max(10, int(c.init_static_s * 100))
        d2r = math.pi / 180
        if self._static_n >= need:
            fm = self._static_sum_f / self._static_n
            roll = math.atan2(fm[1], fm[2])
            pitch = math.atan2(-fm[0], math.hypot(fm[1], fm[2]))
            if self._q_imu_vehicle is not None:
                _, _, yaw = geo.quat_to_euler(self._q_imu_vehicle)
                yaw, yaw_std = float(yaw), c.init_heading_std_deg * d2r
            else:
                yaw, yaw_std = 0.0, math.pi  # heading comes from the course over ground
            self.q = geo.euler_to_quat(roll, pitch, yaw)
            R = _rot(self.q)
            self.bg = self._static_sum_w / self._static_n - R.T @ self._w_ie
            tilt_std, bg_std = self._level_stds(self._static_n)
            self._refined = c.level_refine_s <= c.init_static_s
            self._set_att_cov(tilt_std, yaw_std, bg_std)
        elif t - self._first_imu_ns > 3e9 and self._q_imu_vehicle is not None:
            self.q = self._q_imu_vehicle.copy()  # moving at start-up: take the IMU's own attitude
            self._refined = True
            self._set_att_cov(math.radians(c.imu_tilt_std_deg), c.init_heading_std_deg * d2r,
                              c.init_gyro_bias_std_dps * d2r)
        else:
            return
        self._att_ready = True
        self._t = t
        self._yaw_known = self._q_imu_vehicle is not None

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

    def _propagate(self, dt: float, w, f) -> None:
        """Mechanisation of one IMU interval in plain float arithmetic (3-vectors and a
        quaternion: numpy's per-call overhead would dominate); the covariance is propagated in
        batches of ``_COV_DT`` s by :meth:`_flush_cov` with the mean specific force."""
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
        if self._Phi_dt >= _COV_DT:
            self._flush_cov()

    def _flush_cov(self) -> None:
        """P ← Φ P Φᵀ + Q Δt over the accumulated interval Δt, Φ = I + F Δt (+ the δp–δθ
        second-order term) with the mean site-frame specific force and the current R."""
        dt = self._Phi_dt
        if dt <= 0.0:
            return
        fn = np.array(self._fn_dt) / dt
        R = _rot(self.q)
        Phi = self._Phi
        Sf = _skew(fn)
        Phi[IP:IP + 3, IV:IV + 3] = self._I3 * dt
        Phi[IP:IP + 3, ITH:ITH + 3] = -0.5 * dt * dt * Sf
        Phi[IP:IP + 3, IBA:IBA + 3] = -0.5 * dt * dt * R
        Phi[IV:IV + 3, ITH:ITH + 3] = -Sf * dt
        Phi[IV:IV + 3, IBA:IBA + 3] = -R * dt
        Phi[ITH:ITH + 3, ITH:ITH + 3] = self._I3 - _skew(self._w_ie) * dt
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

    def _inject(self, dx: np.ndarray) -> None:
        self.p = self.p + dx[IP:IP + 3]
        self.v = self.v + dx[IV:IV + 3]
        q = _qmul(_qexp(dx[ITH:ITH + 3]), self.q)
        self.q = q / math.sqrt(float(q @ q))
        self.bg = self.bg + dx[IBG:IBG + 3]
        self.ba = self.ba + dx[IBA:IBA + 3]
        if self.n > 15:
            self.lever = self.lever + dx[IL:IL + 3]

    def _zupt_or_nhc(self) -> None:
        c = self.cfg
        R = _rot(self.q)
        fix_speed = None
        if self._last_fix is not None and self._t - self._last_fix_ns < 0.15e9 and math.isfinite(self._last_fix.speed_mps):
            fix_speed = self._last_fix.speed_mps
        vx, vy, vz = self.v.tolist()
        speed = math.sqrt(vx * vx + vy * vy + vz * vz)
        slow = (fix_speed is not None and fix_speed < c.zupt_speed_mps and speed < 3 * c.zupt_speed_mps + 0.05) or (
            fix_speed is None and speed < c.zupt_speed_mps)
        quiet = False
        if slow and c.zupt_speed_mps > 0:  # the window statistics only when it may be a standstill
            W = np.array(self._win_w)
            Fw = np.array(self._win_f)
            wm = W.mean(axis=0)
            a_mean = R @ (Fw.mean(axis=0) - self.ba) + self._g  # mean kinematic acceleration over the window
            quiet = (float(np.linalg.norm(wm - self.bg - R.T @ self._w_ie)) < math.radians(c.zupt_gyro_dps)
                     and float(np.max(Fw.std(axis=0))) < c.zupt_acc_std_mps2
                     and float(np.linalg.norm(a_mean[:2])) < 0.1)
        n = self.n
        if slow and quiet:
            self.counters["zupt"] += 1
            H = np.zeros((6, n))
            H[0:3, IV:IV + 3] = np.eye(3)
            H[3:6, IBG:IBG + 3] = np.eye(3)
            r = np.concatenate([-self.v, wm - R.T @ self._w_ie - self.bg])
            s_w = math.radians(max(c.gyro_noise_dps_rthz * 3.0, 0.02))
            Rm = np.diag([c.zupt_std_mps ** 2] * 3 + [s_w ** 2] * 3)
            self._correct(r, H, Rm, gate=100.0)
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
        H[0, ITH:ITH + 3] = (R.T @ _skew(self.v))[1]
        Rm = np.array([[c.nhc_std_mps ** 2]])
        ok, _ = self._correct(-vb[1:2], H, Rm, gate=50.0)
        if ok:
            self.counters["nhc"] += 1

    def _imu_attitude_update(self, t: int, out: list) -> None:
        c = self.cfg
        R = _rot(self.q)
        Rz = _rot(self._q_imu_vehicle)
        e = _rotvec_of_matrix(Rz @ R.T)  # site-frame attitude residual
        n = self.n
        H = np.zeros((2, n))
        H[0, ITH] = H[1, ITH + 1] = 1.0
        st = math.radians(c.imu_tilt_std_deg)
        ok, _ = self._correct(e[0:2], H, np.eye(2) * st * st, gate=25.0)
        if ok:
            self.counters["imu_att_used"] += 1
        H = np.zeros((1, n))
        H[0, ITH + 2] = 1.0
        sh = math.radians(c.imu_heading_std_deg)
        ok, nis = self._correct(e[2:3], H, np.array([[sh * sh]]), gate=10.83)
        if not ok:
            self.counters["imu_heading_rejected"] += 1
            self._ev.make(t, "imu_heading_rejected", Severity.INFO,
                          f"IMU (magnetic) heading disagrees with the filter by {math.degrees(e[2]):.1f}°; not used "
                          "(steel walls nearby?)", out, residual_deg=round(math.degrees(e[2]), 2))

    # ------------------------------------------------------------------ GNSS

    def _reject_gnss(self, t: int, out: list, kind: str, message: str, **data) -> None:
        self.counters["gnss_rejected"] += 1
        self._ev.make(t, kind, Severity.WARNING, message, out, **data)

    def _std_of(self, f: GnssFix) -> np.ndarray:
        d = self._default_std_h.get(f.fix, self._default_std_h[FixType.SINGLE])
        e = f.std_east_m if math.isfinite(f.std_east_m) and f.std_east_m > 0 else d
        n = f.std_north_m if math.isfinite(f.std_north_m) and f.std_north_m > 0 else d
        u = f.std_up_m if math.isfinite(f.std_up_m) and f.std_up_m > 0 else self._vertical_factor * max(e, n)
        return np.array([e, n, u], dtype=float)

    def _on_gnss(self, f: GnssFix, out: list) -> None:
        self.counters["gnss"] += 1
        t = int(f.t_ns)
        if self._last_gnss_ns is not None and t <= self._last_gnss_ns:
            self._reject_gnss(t, out, "gnss_time_backwards",
                              f"GNSS fix time went backwards by {(self._last_gnss_ns - t) * 1e-6:.1f} ms; fix ignored")
            return
        if f.fix == FixType.NONE:
            self.counters["gnss_no_fix"] += 1
            self._last_gnss_ns = t
            return
        vals = (f.lat_deg, f.lon_deg, f.alt_msl_m, f.geoid_sep_m)
        if not all(math.isfinite(v) for v in vals) or abs(f.lat_deg) > 90 or abs(f.lon_deg) > 180 or abs(f.height_m) > 10_000:
            self._reject_gnss(t, out, "gnss_invalid", "GNSS fix with NaN/inf or impossible coordinates ignored")
            return
        p_ant = np.asarray(self.site.geodetic_to_enu(f.lat_deg, f.lon_deg, f.height_m), dtype=float)
        dist = float(np.linalg.norm(p_ant))
        if dist > 20_000.0:
            self._reject_gnss(t, out, "gnss_far_from_site",
                              f"GNSS position is {dist / 1000:.1f} km from the silo datum; check the silo datum in the config",
                              distance_m=dist)
            return
        self._last_gnss_ns = t
        if not self._att_ready:
            return
        if t > self._t:  # the IMU has not reached the fix's time yet
            self._pending.append(f)
            if len(self._pending) > 10:
                self._pending.pop(0)
            return
        self._apply_fix(f, out)

    def _apply_fix(self, f: GnssFix, out: list) -> None:
        c = self.cfg
        t = int(f.t_ns)
        self._flush_cov()
        back = (self._t - t) * _NS
        if back > c.gnss_max_age_s:
            self._reject_gnss(t, out, "gnss_late", f"GNSS fix arrived {back:.2f} s late; ignored", late_s=back)
            return
        p_ant = np.asarray(self.site.geodetic_to_enu(f.lat_deg, f.lon_deg, f.height_m), dtype=float)
        std = self._std_of(f)
        R = _rot(self.q)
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
                R = _rot(self.q)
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
        self.counters["gnss"] += 0
        v_ant = self.v + R @ np.cross(self._w_last, self.lever)
        h = self.p + Rl - v_ant * back
        r = p_ant - h
        n = self.n
        H = np.zeros((3, n))
        H[:, IP:IP + 3] = np.eye(3)
        H[:, ITH:ITH + 3] = -_skew(Rl)
        if n > 15:
            H[:, IL:IL + 3] = R
        Rm = np.diag(std ** 2)
        if f.fix != FixType.RTK_FIXED and c.gnss_error_corr_s > 0:
            # float / DGPS / single errors wander (a Gauss-Markov error of correlation time τ),
            # not white: fused as white noise at 10 Hz the filter would average them in and
            # follow the wander. Variance × 2τ/Δt gives a correlated error's information rate.
            dt_fix = min(max((t - self._last_fix_ns) * _NS, 0.05), 1.0)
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
                            f"GNSS fix back ({f.fix.label}) after {(t - self._last_fix_ns) * _NS:.1f} s", out)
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
        R = _rot(self.q)
        a = math.radians(f.course_deg)
        v_ant = np.array([f.speed_mps * math.sin(a), f.speed_mps * math.cos(a), 0.0])
        v_o = v_ant - R @ np.cross(self._w_last, self.lever + self._r_imu)
        yaw_v = math.atan2(v_o[1], v_o[0])
        yaw = math.atan2(R[1, 0], R[0, 0])
        if math.cos(yaw_v - yaw) < 0:  # reversing: the course is behind the vehicle
            yaw_v += math.pi
        r = _wrap(yaw_v - yaw)
        H = np.zeros((1, self.n))
        H[0, ITH + 2] = 1.0
        s = math.atan2(0.03, f.speed_mps) + math.radians(0.5)
        ok, _ = self._correct(np.array([r]), H, np.array([[s * s]]))
        if ok:
            self.counters["cog"] += 1

    # ------------------------------------------------------------------ output and health

    def _check_divergence(self, t: int, out: list) -> bool:
        bad = not (np.all(np.isfinite(self.p)) and np.all(np.isfinite(self.v)) and np.all(np.isfinite(self.P)))
        bad = bad or float(np.linalg.norm(self.v)) > 30.0 or float(np.linalg.norm(self.bg)) > math.radians(10.0)
        bad = bad or float(np.linalg.norm(self.ba)) > 2.0 or float(np.trace(self.P[0:3, 0:3])) > 1e6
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

    def _emit_pose(self, t: int, out: list) -> None:
        c = self.cfg
        age = (t - self._last_fix_ns) * _NS if self._last_fix_ns is not None else math.inf
        fix = self._fix_type
        if age > 1.0 and not self._in_outage:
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
            R = _rot(self.q)
            P = self.P  # the last propagated covariance (at most _COV_DT old)
            S = _skew(Rr)
            Pp = P[0:3, 0:3] + S @ P[6:9, 6:9] @ S.T  # origin = p − R r: δ = δp + [R r]× δθ
            pos_std = np.sqrt(np.maximum(np.diag(Pp), 0.0))
            Pb = R.T @ P[6:9, 6:9] @ R
            att_std = np.sqrt(np.array([max(Pb[0, 0], 0.0), max(Pb[1, 1], 0.0), max(P[8, 8], 0.0)]))
            self._std_cache = (pos_std, att_std)
        pos_std, att_std = self._std_cache
        q = np.array((qw, qx, qy, qz)) if qw >= 0 else np.array((-qw, -qx, -qy, -qz))
        self.counters["poses"] += 1
        out.append(Pose(t, pos, q, vel, pos_std.copy(), att_std.copy(), fix))


def make_localizer(cfg) -> "PoseEstimator":
    """The pose estimator the config asks for (``[localization] estimator``)."""
    site = geo.SiteFrame(cfg.silo.datum_lat_deg, cfg.silo.datum_lon_deg, cfg.silo.datum_h_m)
    loc = getattr(cfg, "localization", None) or LocalizationConfig()
    if loc.estimator == "simple":
        return Localizer(cfg.mounts, site, gnss=cfg.gnss)
    est = EskfLocalizer(cfg.mounts, site, gnss=cfg.gnss, loc=loc)
    if loc.selftests:
        from .selftest import SelfTests

        est.selftest = SelfTests(cfg.mounts, loc, site=site, gnss=cfg.gnss)
    return est


__all__ = ["EskfLocalizer", "Localizer", "PoseEstimator", "PoseHistory", "PoseSamples", "make_localizer"]
