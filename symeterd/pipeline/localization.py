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
from ..config import GnssConfig, MountsConfig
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


__all__ = ["Localizer", "PoseEstimator", "PoseHistory", "PoseSamples"]
