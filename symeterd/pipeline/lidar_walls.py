"""The lidar's yaw from the silo's side walls (issue 17; docs/mapping.md, "Lidar mount check").

No ground return tells a yaw error: it turns the scan line about the vertical, so returns move
along the ground, not up or down. The walls show it. A yaw error ψ (configured − true) moves a
vehicle-frame point p_V by ψ·(e_z × (p_V − t_L)): sideways by ψ·a, a the point's distance
ahead of the lidar. The scan line meets a side wall from its top (nearer, the plane is tilted
down) to the forage at its foot (further ahead): on the filling day 2.8–5.4 m ahead, so the
wall's returns lie on a line turned by ψ against the wall, which the GNSS track (the pose)
holds straight. A sideways offset c of every point (the lidar's y, or the antenna's lever arm:
the pose itself) moves them all alike; the fit keeps it apart, so only the turn is the yaw.

A sample is one scan's returns on one wall face, nearer or further ahead than their median
(``add_scan``): the median distance past the face (``|v| − width/2`` in the silo frame: the
faces are vertical, docs/simulator.md) and the mean ∂/∂(ψ, c). ``fit_walls`` fits ψ and c
(robust, correlated samples counted as one, as :mod:`.lidar_mount`).
"""

from __future__ import annotations

import math

import numpy as np

from .robust_fit import huber_fit

FACE_BAND_M = 0.3  # returns this near a side wall's inner face are of the face
MIN_ABOVE_FLOOR_M = 0.4  # and this far above the floor, and above the tractor's ground plane
MIN_ABOVE_TRACTOR_M = 0.3  # (the forage heaped at the wall's foot is not the face)
BELOW_TOP_M = 0.1  # returns this near the wall's top are of its edge
END_CLEAR_M = 1.0  # returns this near the wall's ends (the open end, the back wall) are left out
MIN_FACE_SPAN_M = 0.5  # a face's returns in one scan span this much height (10th to 90th percentile)
MIN_POINTS = 6  # returns of a face in one half of a scan that make a sample
HUBER_M = 0.02
CORRELATED_SAMPLES = 5  # consecutive sampled scans see the same stretch of wall
PRIOR_YAW_DEG = 10.0
PRIOR_OFFSET_M = 1.0
MAX_SAMPLES = 6000
#: scans whose pose has a heading 1σ above this make no sample (the filter's heading settles
#: within seconds of driving straight, docs/localization.md)
MAX_POSE_YAW_STD_DEG = 0.3


class WallSamples:
    """One lidar's returns on the side walls of ``grid`` (a :class:`~symeterd.geo.SiloGrid`)."""

    def __init__(self, grid):
        self.grid = grid
        self.J = np.zeros((MAX_SAMPLES, 2))
        self.r = np.zeros(MAX_SAMPLES)
        self.yaw_std = np.zeros(MAX_SAMPLES)  # the pose's heading 1σ of each sample
        self.n = 0

    def samples(self) -> tuple[np.ndarray, np.ndarray]:
        m = min(self.n, MAX_SAMPLES)
        return self.J[:m], self.r[:m]

    def pose_yaw_std_rad(self) -> float:
        """The poses' heading 1σ over the samples (median): an error of the filter's heading
        is common to all of them and reads as the lidar's yaw, so it does not average down."""
        m = min(self.n, MAX_SAMPLES)
        return float(np.median(self.yaw_std[:m])) if m else 0.0

    def add_scan(self, p_S: np.ndarray, p_V: np.ndarray, R_SV: np.ndarray, t_L: np.ndarray,
                 yaw_std_rad: float = 0.0) -> int:
        """One scan's returns that may be wall: site points ``p_S`` (N, 3), the same in the
        vehicle frame ``p_V``, each beam's vehicle-to-site rotation ``R_SV`` (N, 3, 3), the
        lidar's position ``t_L`` (vehicle frame), the pose's heading 1σ. Returns the samples made."""
        g = self.grid
        if len(p_S) == 0 or g.width_m <= 0 or not yaw_std_rad <= math.radians(MAX_POSE_YAW_STD_DEG):
            return 0  # the filter's heading not settled: its error would read as the lidar's yaw
        uv = g.site_to_silo(p_S)
        u, v = uv[:, 0], uv[:, 1]
        fz = g.floor_z(u)
        dist = np.abs(v) - 0.5 * g.width_m  # past the face (into the wall) > 0
        on = ((np.abs(dist) < FACE_BAND_M) & (u > END_CLEAR_M) & (u < g.length_m - END_CLEAR_M)
              & (p_S[:, 2] > fz + MIN_ABOVE_FLOOR_M) & (p_S[:, 2] < fz + g.wall_height_m - BELOW_TOP_M)
              & (p_V[:, 2] > MIN_ABOVE_TRACTOR_M))
        if np.count_nonzero(on) < 2 * MIN_POINTS:
            return 0
        side = np.sign(v[on])
        n_S = np.zeros((int(np.count_nonzero(on)), 3))  # each point's face normal (site, into the wall)
        n_S[:, :2] = side[:, None] * np.asarray(g.v_axis, dtype=float)[None, :2]
        R = R_SV[on]
        lever = p_V[on] - t_L
        d_yaw = np.cross(np.array([0.0, 0.0, 1.0]), lever)  # vehicle frame, per radian
        J = np.column_stack([np.einsum("ni,nij,nj->n", n_S, R, d_yaw), np.einsum("ni,nij,j->n", n_S, R, np.array([0.0, 1.0, 0.0]))])
        r = dist[on]
        ahead = lever[:, 0]
        made = 0
        for s in (-1.0, 1.0):
            k = side == s
            if np.count_nonzero(k) < 2 * MIN_POINTS:
                continue
            zk = p_S[on][k, 2]
            if float(np.percentile(zk, 90) - np.percentile(zk, 10)) < MIN_FACE_SPAN_M:
                continue  # no upright face there (a wall-less pile's flank: 0.15 m over the band)
            mid = float(np.median(ahead[k]))
            for half in (ahead[k] <= mid, ahead[k] > mid):  # nearer and further: the turn apart from the offset
                idx = np.flatnonzero(k)[half]
                if idx.size < MIN_POINTS:
                    continue
                i = self.n % MAX_SAMPLES
                self.J[i] = J[idx].mean(axis=0)
                self.r[i] = float(np.median(r[idx]))
                self.yaw_std[i] = yaw_std_rad
                self.n += 1
                made += 1
        return made


def fit_walls(J: np.ndarray, r: np.ndarray, correlated: float = CORRELATED_SAMPLES, pose_yaw_std_rad: float = 0.0) -> dict | None:
    """Robust least squares of r = J·x, x = (yaw rad: configured − true; sideways offset m),
    weak priors; x, its 1σ (the poses' heading 1σ added to the yaw's), the samples; None
    before 3 samples."""
    if len(r) < 3:
        return None
    J = np.asarray(J, dtype=float)
    r = np.asarray(r, dtype=float)
    P = np.diag([1.0 / math.radians(PRIOR_YAW_DEG) ** 2, 1.0 / PRIOR_OFFSET_M ** 2])
    x, cov, s2 = huber_fit(J, r, P, HUBER_M, HUBER_M / 4, correlated)
    sd = np.sqrt(np.diag(cov))
    sd[0] = math.hypot(sd[0], pose_yaw_std_rad)
    return {"x": x, "sd": sd, "n": int(r.size), "rms_m": math.sqrt(s2)}


__all__ = ["WallSamples", "fit_walls"]
