"""Tractor passes per cell from the tractor's poses and tyre geometry (DESIGN §6, compaction).

What is counted: **tractor passes** — what the driver means by "I went over it four times".
A cell gets one pass per traversal of the tractor, whichever and however many tyres cover it
during that traversal: driving straight, the rear tyre rolls in the front tyre's track a
wheelbase later, and that is still one pass. (Agronomic practice sometimes counts each tyre
passage; that number is about twice this one for a straight run and can be derived later.)

How: the tractor's path length s (odometer, metres: translation of the rear-axle centre plus
half the track times the heading change, so a turn on the spot also advances it) is kept, and
each cell remembers s_last, the odometer value when a tyre last covered it. When a tyre covers
a cell now,

    new pass  ⇔  the cell was never covered  or  s − s_last > gap,   gap = wheelbase + 1 m (default)

so front and rear tyre of one traversal fall into one pass. A change of driving direction
(forwards <-> reverse: the sign of the step along the heading, confirmed by the sign of the
pose's speed along the heading, so position noise at a standstill is no reversal) starts a
new traversal too: a
cell covered in the previous traversal gets a new pass as soon as a tyre rolls back over it,
even right at the turnaround. A stationary tractor adds nothing: a pose is processed only when
it is at least ``min_step_m`` (or ``min_turn_deg``) from the last processed one *and* the
pose's speed is at least ``min_speed_mps`` (or the step exceeds ``creep_step_m``, so very slow
creeping is still swept) — GNSS jitter of a standing tractor is not driving.

Footprints: four contact patches (rear axle at x = 0, front axle at x = wheelbase; tracks and
tyre widths and patch lengths from :class:`TractorConfig`), swept between
processed poses by sub-sampling the motion every ≤ half a cell; a cell is covered when its
centre lies in a patch. Front-wheel steering angle is neglected (the patch is aligned with the
vehicle). A jump longer than ``max_step_m`` (outage, re-initialisation) is not swept: the path
in between is unknown. With ``gnss_lever_m`` the IMU heading is re-based on the course over
ground first (:meth:`PassCounter._course_corrected`, docs/compaction.md "Passes: which pose").
"""

from __future__ import annotations

import math

import numpy as np

from .elevation import load_kernel

from .. import geo
from ..config import TractorConfig
from ..messages import Pose

_fusec = load_kernel()  # the swept cells' per-tyre test (_fusec.c; checked there)


def _rotation(q) -> np.ndarray:
    """:func:`geo.quat_to_matrix` of one quaternion in plain floats: the same operations in the
    same order, so the same bits, without numpy's per-call overhead (called for every pose)."""
    w, x, y, z = (float(c) for c in q)
    n = math.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def _heading_of(r: np.ndarray) -> float:
    """Heading of the vehicle x axis projected on the horizontal, ENU (CCW from east), from
    the vehicle's rotation matrix."""
    return math.atan2(r[1, 0], r[0, 0])


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


class PassCounter:
    """Tractor passes per cell (``passes``, int16 (nu, nv)) from the poses, one :meth:`update`
    per pose (module docstring); with ``contacts``, also the cells the tyres' contact lines
    crossed and the tractor's ground plane there (the tyres as height probes, tyre_contact.py)."""

    def __init__(
        self,
        grid: geo.SiloGrid,
        tractor: TractorConfig,
        *,
        same_pass_gap_m: float | None = None,
        min_step_m: float = 0.05,
        min_turn_deg: float = 2.0,
        min_speed_mps: float = 0.15,
        creep_step_m: float = 0.3,
        max_step_m: float = 3.0,
        gnss_lever_m: tuple[float, float, float] | None = None,
        cog_baseline_m: float = 1.5,
        cog_gain: float = 0.3,
        cog_max_std_m: float = 0.08,
        contacts: bool = False,
    ):
        self.grid = grid
        self.contacts = bool(contacts)  # also find the tyres' contact cells (update's docstring)
        self.tractor = tractor
        self.same_pass_gap_m = float(same_pass_gap_m if same_pass_gap_m is not None else tractor.wheelbase_m + 1.0)
        self.min_step_m = float(min_step_m)
        self.min_turn_rad = math.radians(min_turn_deg)
        self.min_speed_mps = float(min_speed_mps)
        self.creep_step_m = float(creep_step_m)
        self.max_step_m = float(max_step_m)
        self.gnss_lever = None if gnss_lever_m is None else np.asarray(gnss_lever_m, dtype=float).reshape(3)
        self.cog_baseline_m = float(cog_baseline_m)
        self.cog_gain = float(cog_gain)
        self.cog_max_std_m = float(cog_max_std_m)
        L = tractor.wheelbase_m
        # tyre centres in the vehicle frame (x, y) and patch half sizes (along, across)
        self._tyres = np.array([
            [L, tractor.front_track_m / 2], [L, -tractor.front_track_m / 2],
            [0.0, tractor.rear_track_m / 2], [0.0, -tractor.rear_track_m / 2],
        ])
        front = [tractor.front_tyre_patch_m / 2, tractor.front_tyre_width_m / 2]
        rear = [tractor.rear_tyre_patch_m / 2, tractor.rear_tyre_width_m / 2]
        self._half = np.array([front, front, rear, rear])
        self._shortest_patch_m = min(tractor.front_tyre_patch_m, tractor.rear_tyre_patch_m)
        self._half_track = max(tractor.front_track_m, tractor.rear_track_m) / 2
        # the tyres' contact lines: no length along the motion (a cell is crossed once), the
        # tyre's width across
        self._contact_half = np.array([[0.0, tractor.front_tyre_width_m / 2]] * 2 + [[0.0, tractor.rear_tyre_width_m / 2]] * 2)
        self.reset()

    _FRONT, _REAR = (0, 1), (2, 3)  # indices of the front and rear tyres in ``_tyres``

    def _ground_plane_z(self, cells: np.ndarray, origin: np.ndarray, quat: np.ndarray) -> np.ndarray:
        """Height of the vehicle's ground plane (z = 0 in the vehicle frame) at cell centres."""
        g = self.grid
        iu, iv = np.divmod(cells, g.nv)
        uv = np.stack([g.u0_m + (iu + 0.5) * g.cell_m, g.v0_m + (iv + 0.5) * g.cell_m], axis=-1)
        xy = g.silo_to_site(uv)
        n = _rotation(quat)[:, 2]  # the vehicle's up axis in the site frame
        return origin[2] - (n[0] * (xy[:, 0] - origin[0]) + n[1] * (xy[:, 1] - origin[1])) / n[2]

    def reset(self) -> None:
        """New session: no passes, forget the last pose."""
        self.passes = np.zeros((self.grid.nu, self.grid.nv), dtype=np.int16)
        self._s_last = np.full(self.grid.nu * self.grid.nv, np.nan, dtype=np.float32)  # odometer (m), 4 mm at 50 km
        self._trav_last = np.full(self.grid.nu * self.grid.nv, -1, dtype=np.int32)
        self.traversal = 0
        self._direction = 0  # +1 forwards, -1 reversing, 0 unknown
        self.odometer_m = 0.0
        self._last_xy: np.ndarray | None = None
        self._last_heading = 0.0
        self.jumps = 0
        self.last_new_cells = np.zeros(0, dtype=np.int64)  # flat cells that got a pass in the last update
        # cells the tyres' contact lines crossed in the last update (with ``contacts``), and the
        # height of the tractor's ground plane there (see :meth:`update`)
        self.last_contact_cells = np.zeros(0, dtype=np.int64)
        self.last_contact_z = np.zeros(0)
        self.last_contact_front = np.zeros(0, dtype=bool)  # ... under a front tyre (the swinging axle)
        self.last_moved = False  # the last update was processed as motion
        self.heading_bias_rad = 0.0  # course over ground - pose heading (estimated, see _course_corrected)
        self.heading_bias_n = 0  # course measurements behind it
        self._cog_anchor: list | None = None  # chord start, previous xy and heading, ∫, path

    def update(self, pose: Pose) -> int:
        """Process one pose; returns the number of cells that got a new pass.

        With ``contacts``, also sets ``last_contact_cells`` / ``last_contact_z``: the cells whose centre a tyre's
        contact line (its axle line across the tyre's width) crossed since the previous pose,
        each once per crossing, and the height of the tractor's ground plane at their centres
        (the plane through the pose's origin, the rear-axle centre on the ground, square to the
        pose's up axis). The rear axle is rigid with the body, so that plane is where the rear
        tyres stand: the packed surface under them. The front axle swings about its centre, which
        is on the plane: a front tyre stands off it by the swing (``last_contact_front`` marks
        those cells; the mapper gives them a larger variance)."""
        self.last_new_cells = np.zeros(0, dtype=np.int64)
        self.last_contact_cells = np.zeros(0, dtype=np.int64)
        self.last_contact_z = np.zeros(0)
        self.last_contact_front = np.zeros(0, dtype=bool)
        self.last_moved = False
        p = np.asarray(pose.position_m, dtype=float)
        if not (np.all(np.isfinite(p)) and np.all(np.isfinite(pose.quat_wxyz))):
            return 0
        std = np.asarray(pose.pos_std_m, dtype=float)
        precise = bool(np.all(np.isfinite(std[:2])) and math.hypot(std[0], std[1]) <= self.cog_max_std_m)
        xy, hd = self._course_corrected(p, np.asarray(pose.quat_wxyz, dtype=float), precise)
        if self._last_xy is None:
            self._last_xy, self._last_heading = xy, hd
            return 0
        step = float(np.hypot(*(xy - self._last_xy)))
        turn = _wrap(hd - self._last_heading)
        if step < self.min_step_m and abs(turn) < self.min_turn_rad:
            return 0  # stationary (or jitter): keep the reference pose
        vel = np.asarray(pose.velocity_mps, dtype=float)
        speed = float(np.hypot(vel[0], vel[1])) if np.all(np.isfinite(vel[:2])) else 0.0
        if speed < self.min_speed_mps and step < self.creep_step_m:
            return 0  # standing: a jitter excursion, not motion
        if step > self.max_step_m:
            self.jumps += 1
            self._last_xy, self._last_heading = xy, hd
            return 0
        along = (xy - self._last_xy) @ np.array([math.cos(hd), math.sin(hd)])
        v_along = float(vel[:2] @ np.array([math.cos(hd), math.sin(hd)])) if np.all(np.isfinite(vel[:2])) else along
        # driving direction: the step along the heading, confirmed by the signed speed (a
        # reversal is a real change of the speed's sign, not position or heading noise)
        if step >= self.min_step_m and abs(along) > 0.5 * step and along * v_along > 0:
            direction = 1 if along > 0 else -1
            if self._direction and direction != self._direction:
                self.traversal += 1
            self._direction = direction
        travel = step + self._half_track * abs(turn)
        self.odometer_m += travel
        self.last_moved = True
        cells = self._swept_cells(self._last_xy, self._last_heading, xy, turn, travel)
        if self.contacts:
            self._find_contacts(xy, turn, travel, p, np.asarray(pose.quat_wxyz, dtype=float))
        self._last_xy, self._last_heading = xy, hd
        if cells.size == 0:
            return 0
        prev = self._s_last[cells]
        new = np.isnan(prev) | (self.odometer_m - prev > self.same_pass_gap_m) | (self._trav_last[cells] != self.traversal)
        flat = self.passes.reshape(-1)
        nc = cells[new]
        flat[nc] = np.minimum(flat[nc].astype(np.int32) + 1, np.iinfo(np.int16).max).astype(np.int16)
        self._s_last[cells] = self.odometer_m
        self._trav_last[cells] = self.traversal
        self.last_new_cells = nc
        return int(nc.size)

    def _find_contacts(self, xy: np.ndarray, turn: float, travel: float, p: np.ndarray, q: np.ndarray) -> None:
        rear = self._swept_cells(self._last_xy, self._last_heading, xy, turn, travel, self._REAR, self._contact_half[2:])
        front = self._swept_cells(self._last_xy, self._last_heading, xy, turn, travel, self._FRONT, self._contact_half[:2])
        front = np.setdiff1d(front, rear, assume_unique=True)
        if rear.size or front.size:
            self.last_contact_cells = np.concatenate([rear, front])
            self.last_contact_z = self._ground_plane_z(self.last_contact_cells, p, q)
            self.last_contact_front = np.concatenate([np.zeros(rear.size, bool), np.ones(front.size, bool)])

    def _course_corrected(self, p: np.ndarray, q: np.ndarray, precise: bool = True) -> tuple[np.ndarray, float]:
        """Rear-axle centre (site xy) and heading for the tyre patches.

        Without ``gnss_lever_m``: the pose as given. With it, the heading is re-based on the
        course over ground: the pose heading comes from the IMU (a magnetic heading, turned by
        steel in the walls: docs/compaction.md "Passes: which pose"), and a heading error δ also shifts the
        rear axle sideways by δ times the antenna's lever (the localizer subtracts R·l from
        the RTK antenna position a). The rear axle moves along the true heading (no side
        slip), so over a chord of ``cog_baseline_m`` of path, chord = e^{iδ} · ∫ e^{iψ} ds
        (ψ the pose heading, ds signed: reversing counts backwards) whatever the curve, as long
        as δ is constant over it: δ = arg(chord) − arg(∫ e^{iψ} ds). The pose's own Δ(R·l)
        removes roll and pitch motion of the tall antenna, and the slowly varying δ·R·l shift
        cancels in the difference. Chords with a reversal or turning on the spot (|chord| or
        |∫| < 0.9 path), or with a pose less precise than ``cog_max_std_m`` horizontally
        (RTK float), are skipped. δ̂ follows the measurements with gain ``cog_gain``;
        then heading' = ψ + δ̂ and p' = a − Rz(δ̂)·R·l.
        """
        r = _rotation(q)
        hd = _heading_of(r)
        if self.gnss_lever is None:
            return p[:2].copy(), hd
        rl = (r @ self.gnss_lever)[:2]
        a = p[:2] + rl
        pe = p[:2]
        if self._cog_anchor is None or not precise:
            self._cog_anchor = [pe.copy(), pe.copy(), hd, np.zeros(2), 0.0]
        else:
            anchor, prev, hprev, acc, path = self._cog_anchor
            d = pe - prev
            ds = float(np.hypot(d[0], d[1]))
            hm = hprev + 0.5 * _wrap(hd - hprev)
            e = np.array([math.cos(hm), math.sin(hm)])
            acc = acc + (ds if d @ e >= 0 else -ds) * e  # ∫ (cos h, sin h) ds, signed ds
            path += ds
            self._cog_anchor = [anchor, pe.copy(), hd, acc, path]
            if path >= self.cog_baseline_m:
                chord = pe - anchor
                nc, na = float(np.hypot(*chord)), float(np.hypot(*acc))
                if nc > 0.9 * path and na > 0.9 * path and path <= 3.0 * self.cog_baseline_m:
                    meas = _wrap(math.atan2(chord[1], chord[0]) - math.atan2(acc[1], acc[0]))
                    if abs(meas) < math.radians(20.0):
                        if self.heading_bias_n == 0:
                            self.heading_bias_rad = meas
                        else:
                            self.heading_bias_rad += self.cog_gain * _wrap(meas - self.heading_bias_rad)
                        self.heading_bias_n += 1
                self._cog_anchor = [pe.copy(), pe.copy(), hd, np.zeros(2), 0.0]
        b = self.heading_bias_rad
        cb, sb = math.cos(b), math.sin(b)
        xy = a - np.array([cb * rl[0] - sb * rl[1], sb * rl[0] + cb * rl[1]])
        return xy, _wrap(hd + b)

    def _swept_cells(self, xy0: np.ndarray, h0: float, xy1: np.ndarray, turn: float, travel: float,
                     tyres: tuple[int, ...] = (0, 1, 2, 3), half: np.ndarray | None = None) -> np.ndarray:
        """Flat indices of cells whose centre lies under any of ``tyres``' patches (half
        sizes ``half``, default the patches') along the step."""
        g = self.grid
        c = g.cell_m
        half = self._half[list(tyres)] if half is None else half
        n_sub = max(1, int(math.ceil(travel / (0.5 * min(c, self._shortest_patch_m)))))
        line = bool(np.all(half[:, 0] == 0))
        # a patch: its positions at both ends and between; a line (no length): the middles of
        # n_sub equal pieces of the step, each covering its piece (half-open, so consecutive
        # steps and pieces do not both take a cell)
        f = (np.arange(n_sub) + 0.5) / n_sub if line else np.linspace(0.0, 1.0, n_sub + 1)
        pos = xy0[None, :] + f[:, None] * (xy1 - xy0)[None, :]  # (S, 2) site
        hd = h0 + f * turn  # (S,)
        ch, sh = np.cos(hd), np.sin(hd)
        # tyre centres in site: pos + Rz(hd) (x, y), shape (S, 4, 2)
        tx, ty = self._tyres[:, 0], self._tyres[:, 1]
        cen = np.stack([pos[:, 0:1] + ch[:, None] * tx - sh[:, None] * ty,
                        pos[:, 1:2] + sh[:, None] * tx + ch[:, None] * ty], axis=-1)
        uv = g.site_to_silo(cen)  # (S, 4, 2)
        a = hd - g.yaw_rad  # patch heading in the silo frame
        ca, sa = np.cos(a), np.sin(a)
        ha_line = 0.5 * travel / n_sub  # a line's piece: (-ha, ha] along the motion
        # reversing, the motion is -x
        sign = (1.0 if (xy1 - xy0) @ np.array([ch[0], sh[0]]) >= 0 else -1.0) if line else 1.0
        rad = np.array([math.hypot(ha_line if line else ha, hb) for ha, hb in half.tolist()])
        # the per-tyre test over the candidate cells in the C kernel (the same double
        # operations as _swept_cells_numpy below, which it replaces: ≈ 7 % of a replay's CPU)
        cells = _fusec.swept_cells(np.ascontiguousarray(uv, dtype=float), ca, sa, np.ascontiguousarray(half, dtype=float),
                                   rad, tyres, (g.u0_m, g.v0_m, c, g.nu, g.nv), line, sign, ha_line)
        if not cells:
            return np.zeros(0, dtype=np.int64)
        return np.unique(np.frombuffer(cells, dtype=np.int64))


def _swept_cells_numpy(g, uv: np.ndarray, ca: np.ndarray, sa: np.ndarray, half: np.ndarray, tyres, line: bool,
                       sign: float, ha_line: float) -> np.ndarray:
    """The per-tyre part of :meth:`PassCounter._swept_cells` in numpy: the definition the C
    kernel's ``swept_cells`` follows operation for operation (tests/unit compare the two)."""
    c = g.cell_m
    out = []
    for j, k in enumerate(tyres):
        ha, hb = half[j]
        if line:
            ha = ha_line
        rad = math.hypot(ha, hb)
        lo = uv[:, k, :].min(axis=0) - rad
        hi = uv[:, k, :].max(axis=0) + rad
        iu0 = max(0, int(math.floor((lo[0] - g.u0_m) / c)))
        iu1 = min(g.nu - 1, int(math.floor((hi[0] - g.u0_m) / c)))
        iv0 = max(0, int(math.floor((lo[1] - g.v0_m) / c)))
        iv1 = min(g.nv - 1, int(math.floor((hi[1] - g.v0_m) / c)))
        if iu1 < iu0 or iv1 < iv0:
            continue
        iu = np.arange(iu0, iu1 + 1)
        iv = np.arange(iv0, iv1 + 1)
        IU, IV = np.meshgrid(iu, iv, indexing="ij")
        cu = (g.u0_m + (IU.ravel() + 0.5) * c)[:, None]  # (C, 1)
        cv = (g.v0_m + (IV.ravel() + 0.5) * c)[:, None]
        du = cu - uv[None, :, k, 0]  # (C, S)
        dv = cv - uv[None, :, k, 1]
        along = du * ca + dv * sa
        across = -du * sa + dv * ca
        if line:  # (-ha, ha] along the motion
            along = along * sign
            in_along = (along > -ha) & (along <= ha)
        else:
            in_along = np.abs(along) <= ha
        hit = (in_along & (np.abs(across) <= hb)).any(axis=1)
        if hit.any():
            out.append((IU.ravel() * g.nv + IV.ravel())[hit])
    if not out:
        return np.zeros(0, dtype=np.int64)
    return np.unique(np.concatenate(out))


__all__ = ["PassCounter"]
