"""Ground truth the simulator keeps for scoring the pipeline: poses, surface, volume, passes.

Pass definition: one **pass** of a cell is one tyre's contact patch *entering* the cell (the
cell centre goes from outside to inside the patch rectangle). A tractor driving straight over
a cell therefore gives it two passes (front tyre, then rear tyre on the same track), reversing
back over it two more. Compaction in :class:`~symeterd.sim.world.SiloWorld` is applied with
the same rule on the world's finer node grid.
"""

from __future__ import annotations

import numpy as np

from ..geo import SiloGrid
from .world import SiloWorld, points_in_rect


class TyreTraversal:
    """Rising-edge detector of tyre coverage over a set of grid points (one set per tyre)."""

    def __init__(self, n_tyres: int = 4):
        self._prev = [np.empty(0, dtype=np.int64) for _ in range(n_tyres)]

    def update(self, covered: list[np.ndarray]) -> list[np.ndarray]:
        """``covered[i]``: flat indices under tyre i now -> those that tyre i just entered."""
        out = []
        for i, cov in enumerate(covered):
            cov = np.unique(cov)
            out.append(np.setdiff1d(cov, self._prev[i], assume_unique=True))
            self._prev[i] = cov
        return out


class Truth:
    """What really happened. Grids are on the :class:`SiloGrid` (cells ``[iu, iv]``)."""

    def __init__(self, grid: SiloGrid, world: SiloWorld, t0_ns: int):
        self.grid = grid
        self.world = world
        self.t0_ns = int(t0_ns)
        self.passes = np.zeros((grid.nu, grid.nv), dtype=np.int32)
        self._traversal = TyreTraversal(4)
        self._rows: list[np.ndarray] = []  # t_ns, pos(3), quat(4), vel(3), speed, steer
        self._cu, self._cv = grid.cell_centres()

    # ------------------------------------------------------------------ updates (simulator)

    def count_passes(self, patches) -> None:
        g = self.grid
        covered = [
            points_in_rect(p.centre_uv, p.yaw_silo_rad, p.length_m, p.width_m,
                           g.u0_m + 0.5 * g.cell_m, g.cell_m, g.nu, g.v0_m + 0.5 * g.cell_m, g.cell_m, g.nv)
            for p in patches
        ]
        flat = self.passes.reshape(-1)
        for new in self._traversal.update(covered):
            flat[new] += 1

    def record_pose(self, t_ns: int, pos_enu, quat_wxyz, vel_enu, speed_mps: float, steer_rad: float) -> None:
        self._rows.append(np.concatenate([[float(t_ns - self.t0_ns)], pos_enu, quat_wxyz, vel_enu, [speed_mps, steer_rad]]))

    # ------------------------------------------------------------------ queries (tests, benches)

    def pose_history(self) -> dict[str, np.ndarray]:
        """Vehicle truth at the simulator's truth rate: t_ns (int64), pos_enu (N,3), quat_wxyz
        (N,4) vehicle -> site, vel_enu (N,3), speed_mps (N,) signed, steer_rad (N,)."""
        if not self._rows:
            a = np.zeros((0, 13))
        else:
            a = np.vstack(self._rows)
        return {
            "t_ns": a[:, 0].astype(np.int64) + self.t0_ns, "pos_enu": a[:, 1:4], "quat_wxyz": a[:, 4:8],
            "vel_enu": a[:, 8:11], "speed_mps": a[:, 11], "steer_rad": a[:, 12],
        }

    def volume_m3(self) -> float:
        """True heap volume above the floor inside the walls, now."""
        return self.world.true_volume_m3()

    def mass_kg(self) -> float:
        return self.world.true_mass_kg()

    def surface_z_grid(self) -> np.ndarray:
        """(nu, nv) floor + heap height at each SiloGrid cell centre (walls not included)."""
        return self.world.surface_z(self._cu, self._cv)

    def top_z_grid(self) -> np.ndarray:
        """(nu, nv) what a sensor sees from above: wall tops in wall cells, else floor + heap."""
        return self.world.top_z(self._cu, self._cv)

    def heap_thickness_grid(self) -> np.ndarray:
        return self.world.heap_thickness(self._cu, self._cv)

    def density_grid(self) -> np.ndarray:
        """(nu, nv) true mean bulk density of the column (kg/m^3), NaN without heap."""
        th = self.world.heap_thickness(self._cu, self._cv)
        m = self.world._bilinear(self.world.mass, self._cu, self._cv)
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(th > 1e-3, m / th, np.nan)

    def wall_mask_grid(self) -> np.ndarray:
        return self.world.wall_mask(self._cu, self._cv)

    def passes_grid(self) -> np.ndarray:
        return self.passes.copy()
