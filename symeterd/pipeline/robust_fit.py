"""A small robust least-squares fit shared by the lidar's mount references (lidar_overlap.py,
lidar_walls.py): residuals r ≈ J x with a Gaussian prior of information P, reweighted with
Huber's weights (the heap's loose cells, a tyre's rut, a pole by the wall are outliers, not
noise). Pure numpy."""

from __future__ import annotations

import math

import numpy as np

HUBER_ROUNDS = 6


def huber_fit(J: np.ndarray, r: np.ndarray, P: np.ndarray, huber_m: float, floor_m: float,
              correlated: float) -> tuple[np.ndarray, np.ndarray, float]:
    """(x, its covariance, the residuals' variance s²) of r ≈ J x with prior information P,
    iteratively reweighted (Huber at 1.5 s; s not below ``floor_m``); ``correlated`` samples
    count as one independent one in the covariance."""
    w = np.ones(r.size)
    s2 = huber_m ** 2
    for _ in range(HUBER_ROUNDS):
        A = (J * w[:, None]).T @ J
        x = np.linalg.solve(A / s2 + P, (J * w[:, None]).T @ r / s2)
        e = r - J @ x
        s2 = max(float(np.sum(w * e * e) / max(np.sum(w), 1.0)), floor_m ** 2)
        a = np.abs(e) / (1.5 * math.sqrt(s2))
        w = np.where(a <= 1.0, 1.0, 1.0 / np.maximum(a, 1e-12))
    cov = np.linalg.inv(A / s2 / correlated + P)
    return x, cov, s2
