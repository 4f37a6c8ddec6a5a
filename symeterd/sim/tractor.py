"""The packing tractor: Ackermann kinematics, a packing drive plan and terrain following.

Frames (DESIGN §5): vehicle x forward, y left, z up, origin = rear-axle centre on the
ground. Internally the horizontal motion is integrated in the silo frame (u, v, heading
``psi_s`` from +u, counter-clockwise); outputs are in the site ENU frame, where the yaw is
``psi = SiloGrid.yaw_rad + psi_s``. The attitude is ``R = Rz(psi) Ry(pitch) Rx(roll)``
(vehicle -> site; positive pitch = nose down, positive roll = left side up).

Kinematics (rear-axle reference, bicycle steering angle ``phi``, wheelbase ``L``)::

    du/dt = s cos psi_s,  dv/dt = s sin psi_s,  dpsi/dt = s tan(phi) / L,   R = L / tan(phi)

with the signed speed ``s`` (negative when reversing). The front wheels of a real Ackermann
linkage turn by (track ``b``)::

    phi_left  = atan(L tan phi / (L - (b/2) tan phi))     (inner wheel of a left turn)
    phi_right = atan(L tan phi / (L + (b/2) tan phi))

Terrain following: the target height is the mean of the two rear contacts, the target
pitch ``-atan((z_front - z_rear) / L)`` (front axle centre = pendulum pivot), the target roll
``atan((z_rear_left - z_rear_right) / b_rear)`` (rigid rear axle, pendulum front axle). Body
z, pitch and roll follow their targets through second-order filters
(tyre and seat suspension, 3 Hz, zeta 0.7, with target-rate feed-forward so a steady ramp
gives no lag), which makes velocity and acceleration continuous for the IMU. Engine
vibration adds small sinusoids with exact derivatives. A contact's height is the mean of the
surface over its tyre patch (``_contact_heights``), not a point sample: tyres bridge the
small steps compaction leaves, so the IMU stays inside the MTi-28A's ranges.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..geo import SiloGrid, matrix_to_quat

#: internal integration step (s)
DT_S = 0.005
#: contact patch lengths along the rolling direction (m)
FRONT_PATCH_LENGTH_M = 0.40
REAR_PATCH_LENGTH_M = 0.50
#: surface samples along each contact patch for the terrain following (x 3 across)
PATCH_SAMPLES = 5


# ---------------------------------------------------------------------- Ackermann geometry


def turn_radius_m(wheelbase_m: float, steer_rad: float) -> float:
    """Signed turn radius of the rear-axle centre, R = L / tan(phi) (inf when straight;
    positive = turning left)."""
    t = math.tan(steer_rad)
    return math.inf if t == 0 else wheelbase_m / t


def ackermann_wheel_angles(wheelbase_m: float, track_m: float, steer_rad: float) -> tuple[float, float]:
    """(left, right) front-wheel steering angles for the bicycle angle ``steer_rad``:
    ``atan(L tan phi / (L -+ (b/2) tan phi))``. Signed; valid for left and right turns."""
    t = math.tan(steer_rad)
    L, hb = wheelbase_m, 0.5 * track_m
    return math.atan2(L * t, L - hb * t), math.atan2(L * t, L + hb * t)


def ackermann_inner_outer(wheelbase_m: float, track_m: float, steer_rad: float) -> tuple[float, float]:
    """(inner, outer) wheel angle magnitudes: arctan(L tan|phi| / (L -+ (b/2) tan|phi|))."""
    t = math.tan(abs(steer_rad))
    L, hb = wheelbase_m, 0.5 * track_m
    return math.atan2(L * t, L - hb * t), math.atan2(L * t, L + hb * t)


# ---------------------------------------------------------------------- outputs


@dataclass(frozen=True)
class TyrePatch:
    """One tyre's ground contact: a rectangle ``length_m`` along ``yaw_rad``, ``width_m`` across."""

    name: str  # "front_left", "front_right", "rear_left", "rear_right"
    centre_enu: np.ndarray  # (3,) site
    centre_uv: np.ndarray  # (2,) silo frame
    yaw_rad: float  # site ENU yaw of the rolling direction
    yaw_silo_rad: float  # same, from the silo +u axis
    width_m: float
    length_m: float


@dataclass(frozen=True)
class VehicleState:
    """Truth of the vehicle frame at one instant (site ENU, SI)."""

    t_s: float  # simulation time (s since the start)
    pos_enu: np.ndarray  # (3,) vehicle origin (rear-axle centre on the ground)
    quat_wxyz: np.ndarray  # (4,) vehicle -> site
    rot: np.ndarray  # (3, 3) vehicle -> site
    vel_enu: np.ndarray  # (3,) m/s of the origin
    acc_enu: np.ndarray  # (3,) m/s^2 of the origin (kinematic, gravity not included)
    omega_body_radps: np.ndarray  # (3,) angular rate in the vehicle frame
    alpha_body_radps2: np.ndarray  # (3,) angular acceleration in the vehicle frame
    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    speed_mps: float  # signed: < 0 reversing
    steer_rad: float
    patches: tuple[TyrePatch, ...]


# ---------------------------------------------------------------------- drive plan


@dataclass
class Leg:
    """A reference polyline in the silo frame driven forward (+1) or in reverse (-1)."""

    points: np.ndarray  # (K, 2) u, v
    direction: int
    speed_mps: float

    def __post_init__(self):
        seg = np.diff(self.points, axis=0)
        self._len = np.hypot(seg[:, 0], seg[:, 1])
        self._cum = np.concatenate([[0.0], np.cumsum(self._len)])
        self._unit = seg / self._len[:, None]
        self.length = float(self._cum[-1])

    def project(self, u: float, v: float) -> float:
        """Arc length of the closest point of the polyline (extended beyond both ends)."""
        best_d, best_s = math.inf, 0.0
        n = len(self._len)
        for i in range(n):
            p = self.points[i]
            e = self._unit[i]
            a = (u - p[0]) * e[0] + (v - p[1]) * e[1]
            lo = -math.inf if i == 0 else 0.0
            hi = math.inf if i == n - 1 else self._len[i]
            a = min(max(a, lo), hi)
            du, dv = u - (p[0] + a * e[0]), v - (p[1] + a * e[1])
            d = du * du + dv * dv
            if d < best_d:
                best_d, best_s = d, self._cum[i] + a
        return best_s

    def point_at(self, s: float) -> tuple[float, float]:
        i = int(np.searchsorted(self._cum, s, side="right")) - 1
        i = min(max(i, 0), len(self._len) - 1)
        a = s - self._cum[i]
        p, e = self.points[i], self._unit[i]
        return p[0] + a * e[0], p[1] + a * e[1]


class PackingPlan:
    """Back-and-forth packing: in from the apron, then forward up the silo on one lane, reverse
    back down the same lane, change lane on the next forward run; the lanes sweep across the
    width and back (0, 1, ..., n-1, n-2, ..., 1, 0, 1, ...). Reversing is normal."""

    def __init__(self, grid: SiloGrid, tractor_cfg, speed_mps: float, *, u_start_m: float = -2.0, lane_spacing_m: float = 1.2,
                 wall_margin_m: float = 0.35):
        self.grid = grid
        L, W = grid.length_m, grid.width_m
        half = 0.5 * max(tractor_cfg.front_track_m, tractor_cfg.rear_track_m) + 0.5 * max(
            tractor_cfg.front_tyre_width_m, tractor_cfg.rear_tyre_width_m
        )
        v_max = max(0.0, W / 2 - half - wall_margin_m)  # keep the tyres off the walls
        n = max(1, int(math.floor(2 * v_max / lane_spacing_m)) + 1)
        self.lanes = np.linspace(-v_max, v_max, n) if n > 1 else np.array([0.0])
        front_reach = tractor_cfg.wheelbase_m + 1.6  # rear axle to the front ballast
        self.u_far = max(u_start_m + 8.0, L - front_reach - 0.8)
        self.u_near = -1.0
        self.u_start = u_start_m
        self.speed = speed_mps
        self._order = self._lane_order()

    def _lane_order(self):
        n = len(self.lanes)
        seq = list(range(n)) + list(range(n - 2, 0, -1)) if n > 1 else [0]
        i = 0
        while True:
            yield seq[i % len(seq)]
            i += 1

    def _forward(self, u0: float, v0: float, v1: float) -> Leg:
        dv = abs(v1 - v0)
        run = max(6.0, 4.0 * dv)
        u_a = u0 + 1.0
        u_b = min(u_a + run, self.u_far - 1.0)
        pts = [(u0, v0), (u_a, v0)]
        if dv > 1e-6:
            pts.append((u_b, v1))
        pts.append((self.u_far, v1))
        return Leg(np.array(pts, dtype=float), +1, self.speed)

    def legs(self):
        """Infinite generator of legs."""
        lane = next(self._order)
        v = self.lanes[lane]
        yield self._forward(self.u_start, 0.0, v)
        while True:
            yield Leg(np.array([(self.u_far, v), (self.u_near, v)]), -1, self.speed)
            lane = next(self._order)
            v_next = self.lanes[lane]
            yield self._forward(self.u_near, v, v_next)
            v = v_next


class WaypointPlan:
    """A drive plan from a few waypoints: ``(u, v, direction, speed_kmh)`` in the silo frame;
    the tractor drives from each waypoint to the next (``direction`` of the target waypoint:
    +1 forwards, -1 reversing; a change of direction is a stop and reversal). With ``loop``
    the list repeats (its last waypoint should then equal the first)."""

    def __init__(self, waypoints, *, loop: bool = True, u_start_m: float | None = None, v_start_m: float | None = None):
        wp = [tuple(map(float, w)) for w in waypoints]
        if len(wp) < 2:
            raise ValueError("a waypoint plan needs at least two waypoints")
        self.waypoints = wp
        self.loop = loop
        self.u_start = wp[0][0] if u_start_m is None else u_start_m
        self.v_start = wp[0][1] if v_start_m is None else v_start_m

    def legs(self):
        wp = self.waypoints
        i = 0
        while True:
            a, b = wp[i], wp[i + 1]
            yield Leg(np.array([a[:2], b[:2]]), int(b[2]) if b[2] else 1, b[3] / 3.6)
            i += 1
            if i >= len(wp) - 1:
                if not self.loop:
                    while True:  # park at the last waypoint
                        yield Leg(np.array([b[:2], (b[0] + 1e-3, b[1])]), 1, 0.0)
                i = 0


def named_plan(name: str, grid: SiloGrid, tractor_cfg, speed_mps: float, *, lane_margin_m: float = 0.35):
    """Named drive patterns: ``packing`` (back and forth up and down the heap on lanes across
    the width, reversing down), ``survey`` (the same lanes 2.4 m apart: a quick pass to map
    an empty silo), ``wall-run`` (packing with the outer lanes ``lane_margin_m`` off the wall)."""
    if name == "packing":
        return PackingPlan(grid, tractor_cfg, speed_mps)
    if name == "survey":
        return PackingPlan(grid, tractor_cfg, speed_mps, lane_spacing_m=2.4)
    if name == "wall-run":
        return PackingPlan(grid, tractor_cfg, speed_mps, wall_margin_m=lane_margin_m)
    raise ValueError(f"unknown drive pattern {name!r}; known: packing, survey, wall-run")


# ---------------------------------------------------------------------- the tractor

# history columns
_C = {name: i for i, name in enumerate(
    "t u v psi s a psid psidd z zd zdd p pd pdd r rd rdd steer".split()
)}
_NCOL = len(_C)

# engine vibration: (amplitude, frequency Hz, phase) for z (m), pitch (rad), roll (rad)
_VIB = {
    "z": ((8e-6, 27.0, 0.3), (3e-6, 54.0, 1.1)),
    "p": ((math.radians(0.003), 13.5, 0.7),),
    "r": ((math.radians(0.003), 11.0, 2.1),),
}


def _vibration(name: str, t: np.ndarray, phase_offsets=None):
    """Sum of sines and its exact first and second time derivatives."""
    x = np.zeros_like(t)
    xd = np.zeros_like(t)
    xdd = np.zeros_like(t)
    for i, (a, f, ph) in enumerate(_VIB[name]):
        if phase_offsets is not None:
            ph = ph + phase_offsets[i]
        w = 2 * math.pi * f
        s, c = np.sin(w * t + ph), np.cos(w * t + ph)
        x += a * s
        xd += a * w * c
        xdd -= a * w * w * s
    return x, xd, xdd


class Tractor:
    """Integrates the tractor at ``DT_S`` on demand and answers pose queries by interpolation.

    ``advance_to(t_s)`` integrates up to ``t_s``; ``kinematics(t_s_array)`` and
    ``state_at(t_s)`` interpolate the stored history (the last ``history_s`` seconds).
    """

    def __init__(self, cfg, world, rng: np.random.Generator | None = None, *, plan: PackingPlan | None = None,
                 standstill_s: float = 5.0, pause_s: float = 1.5, history_s: float = 20.0, vibration: bool = True):
        self.cfg = cfg
        self.tc = cfg.tractor
        self.world = world
        self.grid: SiloGrid = world.grid
        self.rng = rng if rng is not None else np.random.default_rng(0)
        self.L = float(self.tc.wheelbase_m)
        self.plan = plan or PackingPlan(self.grid, self.tc, cfg.sim.speed_kmh / 3.6)
        self._legs = self.plan.legs()
        self._leg: Leg | None = None
        self._pause_until = standstill_s
        self.pause_s = pause_s
        self.vibration = vibration
        # the engine's phases differ from seed to seed
        self._vib_phase = {k: self.rng.uniform(0.0, 2 * math.pi, len(v)) for k, v in _VIB.items()}
        self.max_steer = math.radians(min(35.0, self.tc.max_steer_deg))
        self.steer_rate = math.radians(30.0)  # rad/s, hydraulic steering
        self.acc_max = 0.5
        self.dec_max = 0.8
        self.lookahead_m = 3.0
        self.omega_n = 2 * math.pi * 3.0
        self.zeta = 0.7
        # state
        self.t = 0.0
        self.u, self.v, self.psi = self.plan.u_start, float(getattr(self.plan, "v_start", 0.0)), 0.0
        self.s = 0.0
        self.a = 0.0
        self.steer = 0.0
        zt, pt, rt = self._targets(self.u, self.v, self.psi)
        self.z, self.zd, self.p, self.pd, self.r, self.rd = zt, 0.0, pt, 0.0, rt, 0.0
        self._tgt_prev = (zt, pt, rt)
        self._tgt_rev = None
        self._cap = int(round(history_s / DT_S))
        self._hist = np.zeros((2 * self._cap + 8, _NCOL))
        self._n = 0
        self._push(0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        self.odometer_m = 0.0

    # ------------------------------------------------------------------ terrain

    def _contacts_uv(self, u: float, v: float, psi: float) -> np.ndarray:
        """(4, 2) silo-frame contact points: front left, front right, rear left, rear right."""
        c, s = math.cos(psi), math.sin(psi)
        hf, hr = 0.5 * self.tc.front_track_m, 0.5 * self.tc.rear_track_m
        L = self.L
        pts = ((L, hf), (L, -hf), (0.0, hr), (0.0, -hr))
        return np.array([(u + x * c - y * s, v + x * s + y * c) for x, y in pts])

    def _patch_offsets(self) -> np.ndarray:
        """(4, K, 2) vehicle-frame sample points of the four contact patches (front left,
        front right, rear left, rear right), ``PATCH_SAMPLES`` along x 3 across."""
        if getattr(self, "_patch_xy", None) is None:
            tc = self.tc
            hf, hr = 0.5 * tc.front_track_m, 0.5 * tc.rear_track_m
            wheels = ((self.L, hf, FRONT_PATCH_LENGTH_M, tc.front_tyre_width_m), (self.L, -hf, FRONT_PATCH_LENGTH_M, tc.front_tyre_width_m),
                      (0.0, hr, REAR_PATCH_LENGTH_M, tc.rear_tyre_width_m), (0.0, -hr, REAR_PATCH_LENGTH_M, tc.rear_tyre_width_m))
            pts = []
            for x, y, ln, wd in wheels:
                ax, ay = np.meshgrid(np.linspace(-0.5 * ln, 0.5 * ln, PATCH_SAMPLES), np.linspace(-0.5 * wd, 0.5 * wd, 3), indexing="ij")
                pts.append(np.column_stack([x + ax.reshape(-1), y + ay.reshape(-1)]))
            self._patch_xy = np.array(pts)
        return self._patch_xy

    def _contact_heights(self, u: float, v: float, psi: float) -> np.ndarray:
        """(4,) ground height under each tyre: the mean of the surface over its contact patch
        (a tyre of ~0.7-0.9 m radius bridges the 5 cm steps that compaction leaves between
        patches; a point contact would follow each step's kink and give the IMU spikes of
        tens of m/s^2). The mean of a plane is its centre value, so ramps are unchanged."""
        xy = self._patch_offsets()
        c, s = math.cos(psi), math.sin(psi)
        uu = u + xy[..., 0] * c - xy[..., 1] * s
        vv = v + xy[..., 0] * s + xy[..., 1] * c
        return self.world.surface_z(uu.reshape(-1), vv.reshape(-1)).reshape(4, -1).mean(axis=1)

    def _targets(self, u: float, v: float, psi: float) -> tuple[float, float, float]:
        z = self._contact_heights(u, v, psi)
        zf = 0.5 * (z[0] + z[1])
        zr = 0.5 * (z[2] + z[3])
        pitch = -math.atan2(zf - zr, self.L)
        roll = math.atan2(z[2] - z[3], self.tc.rear_track_m)
        return zr, pitch, roll

    # ------------------------------------------------------------------ integration

    def _push(self, a, psid, psidd, zdd, pdd, rdd):
        if self._n >= len(self._hist):
            keep = self._cap
            self._hist[:keep] = self._hist[self._n - keep:self._n]
            self._n = keep
        row = self._hist[self._n]
        row[:] = (self.t, self.u, self.v, self.psi, self.s, a, psid, psidd, self.z, self.zd, zdd,
                  self.p, self.pd, pdd, self.r, self.rd, rdd, self.steer)
        self._n += 1

    def _control(self) -> tuple[float, float]:
        """(target signed speed, target steering) from the current leg (pure pursuit)."""
        if self.t < self._pause_until:
            return 0.0, self.steer
        if self._leg is None:
            self._leg = next(self._legs)
        leg = self._leg
        s_c = leg.project(self.u, self.v)
        remaining = leg.length - s_c
        if remaining <= 0.005 and abs(self.s) < 1e-6:
            self._leg = None
            self._pause_until = self.t + self.pause_s
            return 0.0, self.steer
        # pure pursuit on the rear axle: curvature 2 sin(alpha) / l_d in the travel direction
        tx, ty = leg.point_at(s_c + self.lookahead_m)
        travel = self.psi if leg.direction > 0 else self.psi + math.pi
        alpha = math.atan2(ty - self.v, tx - self.u) - travel
        kappa = 2.0 * math.sin(alpha) / self.lookahead_m
        steer = math.atan(leg.direction * self.L * kappa)
        # stop exactly at the end: v <= sqrt(2 a d)
        v_lim = math.sqrt(2.0 * 0.8 * self.acc_max * max(remaining, 0.0))
        return leg.direction * min(leg.speed_mps, v_lim), steer

    def _step(self) -> None:
        dt = DT_S
        s_target, steer_target = self._control()
        steer_target = min(max(steer_target, -self.max_steer), self.max_steer)
        d_steer = min(max(steer_target - self.steer, -self.steer_rate * dt), self.steer_rate * dt)
        steer_rate = d_steer / dt
        # speed follows its target under acceleration / braking limits (never overshoots)
        limit = self.acc_max if abs(s_target) > abs(self.s) else self.dec_max
        a = min(max((s_target - self.s) / dt, -limit), limit)
        s_new = self.s + a * dt
        prev_pose = (self.u, self.v, self.psi)
        # exact arc over the step with the mean speed and the mean steering angle
        s_mid = 0.5 * (self.s + s_new)
        steer_mid = self.steer + 0.5 * d_steer
        psid = s_mid * math.tan(steer_mid) / self.L
        psi_mid = self.psi + 0.5 * psid * dt
        self.u += s_mid * math.cos(psi_mid) * dt
        self.v += s_mid * math.sin(psi_mid) * dt
        self.psi += psid * dt
        self.odometer_m += abs(s_mid) * dt
        self.s = s_new
        self.steer += d_steer
        self.t += dt
        psid_end = self.s * math.tan(self.steer) / self.L
        psidd = (a * math.tan(self.steer) + self.s * steer_rate / math.cos(self.steer) ** 2) / self.L
        # vertical: second-order followers with target-rate feed-forward
        zt, pt, rt = self._targets(self.u, self.v, self.psi)
        # the feed-forward rate is the change of the target along the motion, both on the current
        # surface: a world edit under the tyres (a tipped load, a spread second, compaction) is a
        # step of the target, whose difference quotient would be a one-step impulse of ~1/dt
        rev = getattr(self.world, "revision", None)
        if rev is not None and rev == self._tgt_rev:
            zp, pp, rp = self._tgt_prev  # the surface is unchanged since the previous step
        else:
            zp, pp, rp = self._targets(*prev_pose)
        self._tgt_prev = (zt, pt, rt)
        self._tgt_rev = rev
        w2, c = self.omega_n ** 2, 2 * self.zeta * self.omega_n
        zdd = w2 * (zt - self.z) + c * ((zt - zp) / dt - self.zd)
        pdd = w2 * (pt - self.p) + c * ((pt - pp) / dt - self.pd)
        rdd = w2 * (rt - self.r) + c * ((rt - rp) / dt - self.rd)
        # semi-implicit Euler (stable at omega_n dt = 0.09)
        self.zd += zdd * dt
        self.z += self.zd * dt
        self.pd += pdd * dt
        self.p += self.pd * dt
        self.rd += rdd * dt
        self.r += self.rd * dt
        self._push(a, psid_end, psidd, zdd, pdd, rdd)

    def advance_to(self, t_s: float) -> None:
        """Integrate until the history covers ``t_s``."""
        while self.t < t_s - 1e-12:
            self._step()

    # ------------------------------------------------------------------ queries

    def _interp(self, t_s) -> np.ndarray:
        t_s = np.atleast_1d(np.asarray(t_s, dtype=float))
        h = self._hist[: self._n]
        t_first = h[0, 0]
        if np.any(t_s < t_first - 1e-9):
            raise ValueError(f"pose before the kept history ({t_first:.3f} s) requested")
        if np.any(t_s > self.t + 1e-9):
            self.advance_to(float(t_s.max()))
            h = self._hist[: self._n]
            t_first = h[0, 0]
        x = (t_s - t_first) / DT_S
        i0 = np.clip(np.floor(x).astype(np.intp), 0, self._n - 2)
        f = np.clip(x - i0, 0.0, 1.0)[:, None]
        return h[i0] * (1.0 - f) + h[i0 + 1] * f

    def kinematics(self, t_s) -> dict[str, np.ndarray]:
        """Vectorised truth at times ``t_s`` (N,): site ENU position, rotation vehicle->site
        (N, 3, 3), velocity, acceleration (kinematic), body angular rate and acceleration,
        Euler angles, signed speed, steering."""
        t_s = np.atleast_1d(np.asarray(t_s, dtype=float))
        h = self._interp(t_s)
        C = _C
        z, zd, zdd = h[:, C["z"]], h[:, C["zd"]], h[:, C["zdd"]]
        p, pd, pdd = h[:, C["p"]], h[:, C["pd"]], h[:, C["pdd"]]
        r, rd, rdd = h[:, C["r"]], h[:, C["rd"]], h[:, C["rdd"]]
        if self.vibration:
            vz = _vibration("z", t_s, self._vib_phase["z"])
            vp = _vibration("p", t_s, self._vib_phase["p"])
            vr = _vibration("r", t_s, self._vib_phase["r"])
            z, zd, zdd = z + vz[0], zd + vz[1], zdd + vz[2]
            p, pd, pdd = p + vp[0], pd + vp[1], pdd + vp[2]
            r, rd, rdd = r + vr[0], rd + vr[1], rdd + vr[2]
        yaw = self.grid.yaw_rad + h[:, C["psi"]]
        yd, ydd = h[:, C["psid"]], h[:, C["psidd"]]
        s, a = h[:, C["s"]], h[:, C["a"]]
        en = self.grid.silo_to_site(h[:, [C["u"], C["v"]]])
        pos = np.column_stack([en, z])
        cy, sy = np.cos(yaw), np.sin(yaw)
        vel = np.column_stack([s * cy, s * sy, zd])
        acc = np.column_stack([a * cy - s * yd * sy, a * sy + s * yd * cy, zdd])
        cp, sp, cr, sr = np.cos(p), np.sin(p), np.cos(r), np.sin(r)
        R = np.empty((len(t_s), 3, 3))
        R[:, 0, 0] = cy * cp
        R[:, 0, 1] = cy * sp * sr - sy * cr
        R[:, 0, 2] = cy * sp * cr + sy * sr
        R[:, 1, 0] = sy * cp
        R[:, 1, 1] = sy * sp * sr + cy * cr
        R[:, 1, 2] = sy * sp * cr - cy * sr
        R[:, 2, 0] = -sp
        R[:, 2, 1] = cp * sr
        R[:, 2, 2] = cp * cr
        # body rates of R = Rz(y) Ry(p) Rx(r) and their time derivatives
        w = np.column_stack([rd - yd * sp, pd * cr + yd * cp * sr, -pd * sr + yd * cp * cr])
        al = np.column_stack([
            rdd - ydd * sp - yd * cp * pd,
            pdd * cr - pd * sr * rd + ydd * cp * sr - yd * sp * pd * sr + yd * cp * cr * rd,
            -pdd * sr - pd * cr * rd + ydd * cp * cr - yd * sp * pd * cr - yd * cp * sr * rd,
        ])
        return {
            "t_s": t_s, "pos_enu": pos, "rot": R, "vel_enu": vel, "acc_enu": acc, "omega_body": w,
            "alpha_body": al, "roll": r, "pitch": p, "yaw": yaw, "speed": s, "steer": h[:, C["steer"]],
            "uv": h[:, [C["u"], C["v"]]], "psi_silo": h[:, C["psi"]],
        }

    def patches_from(self, u: float, v: float, psi_silo: float, steer: float, z_ref: float | None = None) -> tuple[TyrePatch, ...]:
        """The four tyre contact patches for a rear-axle pose in the silo frame."""
        tc = self.tc
        cp = self._contacts_uv(u, v, psi_silo)
        zc = self.world.surface_z(cp[:, 0], cp[:, 1])
        en = self.grid.silo_to_site(cp)
        left, right = ackermann_wheel_angles(self.L, tc.front_track_m, steer)
        yaws = (psi_silo + left, psi_silo + right, psi_silo, psi_silo)
        widths = (tc.front_tyre_width_m, tc.front_tyre_width_m, tc.rear_tyre_width_m, tc.rear_tyre_width_m)
        lengths = (FRONT_PATCH_LENGTH_M, FRONT_PATCH_LENGTH_M, REAR_PATCH_LENGTH_M, REAR_PATCH_LENGTH_M)
        names = ("front_left", "front_right", "rear_left", "rear_right")
        return tuple(
            TyrePatch(names[i], np.array([en[i, 0], en[i, 1], zc[i]]), cp[i].copy(), self.grid.yaw_rad + yaws[i], yaws[i], widths[i], lengths[i])
            for i in range(4)
        )

    def state_at(self, t_s: float) -> VehicleState:
        k = self.kinematics([t_s])
        uv = k["uv"][0]
        R = k["rot"][0]
        return VehicleState(
            t_s=float(t_s), pos_enu=k["pos_enu"][0], quat_wxyz=matrix_to_quat(R), rot=R, vel_enu=k["vel_enu"][0],
            acc_enu=k["acc_enu"][0], omega_body_radps=k["omega_body"][0], alpha_body_radps2=k["alpha_body"][0],
            roll_rad=float(k["roll"][0]), pitch_rad=float(k["pitch"][0]), yaw_rad=float(k["yaw"][0]),
            speed_mps=float(k["speed"][0]), steer_rad=float(k["steer"][0]),
            patches=self.patches_from(float(uv[0]), float(uv[1]), float(k["psi_silo"][0]), float(k["steer"][0])),
        )
