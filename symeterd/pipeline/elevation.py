"""Elevation grid over the silo: inverse-variance fusion with change acceptance (DESIGN §6).

Per cell: height estimate h, its variance P, points fused, min/max of those points, time of
last observation. Unobserved cells hold NaN height (never zero: zero is a real floor height).

Each scan (:class:`~symeterd.pipeline.scan_points.Points`) is first reduced per cell to an
inverse-variance mean. The range noise of the points is independent, the pose part of their
variance (``Points.var_pose``) is shared by all points of the scan, so it is *not* averaged
down over the points::

    w_i = 1/σ_i²,   S = Σ w_i,   m = Σ w_i z_i / S,   σ_m² = 1/S + Σ w_i σ_pose,i² / S

Between observations the surface may change (settling, a layer, feed-out): the estimate's
variance follows a random walk, P ← P + q·Δt (``process_noise_m2_per_s``, Δt since the cell
was last seen), so a cell observed for long does not become deaf to new data. The scan mean
is then compared with the estimate, d = (m − h)/sqrt(P + σ_m²):

* |d| ≤ k (consistent): Kalman/inverse-variance update  P' = 1/(1/P + 1/σ_m²),
  h' = P' (h/P + m/σ_m²) — on a static surface with q = 0, P falls as 1/n;
* |d| > k (departure): the scan is *not* fused but held in a per-cell pending accumulator. A
  following departing scan of the cell that agrees with the pending mean (within k σ) joins
  it; one that does not restarts it; a consistent scan clears it. The cell is re-learnt from
  the pending data alone once ``confirm_scans`` agreeing pieces of evidence are in: its own
  departing scans, plus **support** from a neighbouring cell (8-neighbourhood) whose step
  record (its latest departure or soft step, cleared by a calm scan) shows the same step
  (within k σ, same sign) from an earlier scan no more than ``support_window_scans`` ago, or
  whose estimate, updated since the cell was last seen, already stands off the cell's
  estimate by that step (beyond k σ). A moving lidar line sees each 5 cm cell in only one or
  two scans per pass; with neighbour support a new layer is learnt as a front at each cell's
  first sight; the very first row, seen in one scan, is re-learnt when a neighbour re-learns
  the same step with its support in a later scan (support counts both ways: two cells, two
  scans, one step — ``confirm_neighbours`` in the kernel). A single outlier scan (all its cells depart
  together, in the same scan) and isolated outlier points never touch the estimate; a real
  change is consistent across points, scans and neighbouring cells.
* soft departure: k_soft < |d| ≤ k (``soft_k_sigma``, 2.5) with at least ``SOFT_SUPPORT`` (2)
  neighbours that took the same step in earlier scans is treated as a departure (learnt):
  fused, a step just inside a gate widened by the random walk would move the cell only by the
  Kalman gain and leave it centimetres short until it is seen again. An unsupported soft step
  is fused and stays on record (support for its neighbours).

Scan by scan, in two phases: all cells a scan touches are decided against the grid's state
from *before* that scan (neighbours' records and estimates included), so a scan can never
support itself and the order of the cells does not matter. The rule runs in a small C kernel
(``_fusec.c``, an extension module: its ``fuse`` reads the state arrays through a ctypes
structure of their addresses and the scans' point arrays in place, and releases the GIL while
it fuses; the grid is therefore used by one thread at a time): per scan it reduces the points
per cell, decides the interior cells, then applies the wall band's envelope (below) against
the just-updated interior and decides the band cells. With
``batch_scans`` > 1 the scans are queued and a batch is fused in one call, still scan by scan:
the map is the same as fusing every scan on its own (docs/mapping.md, "Fusion kernel").

Wall faces: the lidar sees the inner faces of the concrete walls; points on them land, with
their horizontal noise, in the interior cells next to the face and would smear wall heights
(up to 3 m) into the volume. Inside cells whose centre is within ``wall_margin_m`` of an inner
wall face (side walls, and the back wall when present) take only points that are not above the
*lower envelope*: z ≤ min(z_min,scan + ``envelope_tol_m`` + 3σ_i, h_ref + ``wall_tol_m`` + 3σ),
where z_min,scan is the lowest point of this scan in the cell and h_ref the estimate of the
nearest interior cell outside the band (when known; interior cells are updated first in each
scan, so a new layer reaches the band one scan after the interior). The first term handles a scan that
sees the wall foot and the face in one cell; the second a scan that sees only the face there
(a tilted scan plane cuts the face along a slanted line through many band cells); while the
reference is unknown the band cell takes no points at all (a scan may see only the wall face
or top there: the band follows its interior). Silage
heaped against the wall higher than ``wall_tol_m`` above the surface 0.2 m inwards is clipped
in the band — a deliberate, bounded bias in a strip whose volume share is small.
"""

from __future__ import annotations

import ctypes
import importlib

import numpy as np

from .. import geo
from . import state
from .scan_points import Points


_NO_SCAN = -(1 << 30)  # step record: none (the kernel's NO_SCAN)
#: neighbours that must have taken the same step for a soft departure (inside the gate) to count
SOFT_SUPPORT = 2
#: side of the square tiles (cells) whose changes are tracked for incremental read-outs
TILE_CELLS = 32  # a power of two (the kernel shifts)

_KERNEL_MODULE = __package__ + "._fusec"  # _fusec.c, built by setuptools (pyproject.toml)
_KERNEL_ABI = 3  # the kernel's FUSEC_ABI


_i, _d, _p = ctypes.c_int64, ctypes.c_double, ctypes.c_void_p


class _GridC(ctypes.Structure):
    """The kernel's ``fusec_grid`` (same fields, same order)."""

    ARRAYS = ("h", "var", "zmin", "zmax", "p_sw", "p_swz", "count", "last", "p_n", "p_count", "dep_hi", "dep_d",
              "dep_std", "is_band", "band_cells", "band_ref_c", "dirty")
    _fields_ = ([("nu", _i), ("nv", _i)]
                + [(k, _d) for k in ("u0_m", "v0_m", "ua0", "ua1", "va0", "va1", "inv_cell", "k2", "soft_k2",
                                     "q_m2_per_ns", "envelope_tol_m", "wall_tol_m")]
                + [(k, _i) for k in ("confirm_scans", "support_window_scans", "soft_support", "tile_shift",
                                     "n_tiles_v", "halo_cells")]
                + [(k, _p) for k in ARRAYS[:-1]] + [("n_band", _i), ("dirty", _p)]
                + [(k, _i) for k in ("points_fused", "points_outside", "points_wall", "points_pending",
                                     "cells_relearnt")])


#: the grid's arrays the kernel reads and writes (attribute, dtype), in _GridC.ARRAYS order
_STATE = (("_h", np.float32), ("_var", np.float32), ("_zmin", np.float32), ("_zmax", np.float32),
          ("_p_sw", np.float32), ("_p_swz", np.float32), ("_count", np.int32), ("_last", np.int64),
          ("_p_n", np.uint8), ("_p_count", np.uint16), ("_dep_hi", np.int32), ("_dep_d", np.float16),
          ("_dep_std", np.float16), ("_is_band", np.bool_), ("_band_cells", np.int64), ("_band_ref_c", np.int32),
          ("dirty_tiles", np.bool_))
_STATE_ATTRS = tuple(a for a, _ in _STATE)
_STATE_DTYPES = tuple(np.dtype(d) for _, d in _STATE)
_POINT_DTYPES = (np.float64, np.float64, np.int64, np.float64)  # xyz, var_z, t_ns, var_pose


def load_kernel():
    """The compiled kernel, or a loud failure: there is no slow fallback to fall back on."""
    fix = ("reinstall the package to build it: `make setup`, or `pip install -e .` in the checkout "
           "(a checkout used through PYTHONPATH: `python tools/build_kernel.py`)")
    try:
        mod = importlib.import_module(_KERNEL_MODULE)
    except ImportError as e:
        raise ImportError(f"the elevation grid's compiled kernel {_KERNEL_MODULE} (_fusec.c) is missing or does not "
                          f"load ({e}): {fix}") from e
    if getattr(mod, "ABI", None) != _KERNEL_ABI or mod.grid_size() != ctypes.sizeof(_GridC):
        raise ImportError(f"the elevation grid's kernel {mod.__file__} is stale (built from another _fusec.c): {fix}")
    return mod


_KERNEL = load_kernel()


class ElevationGrid:
    def __init__(
        self,
        grid: geo.SiloGrid,
        *,
        k_sigma: float = 3.0,
        confirm_scans: int = 2,
        wall_margin_m: float = 0.2,
        wall_tol_m: float = 0.15,
        envelope_tol_m: float = 0.02,
        process_noise_m2_per_s: float = 0.0,
        soft_k_sigma: float = 2.5,
        support_window_scans: int = 40,
        batch_scans: int = 1,
    ):
        self.batch_scans = max(1, int(batch_scans))
        self._queue: list[Points] = []
        self.grid = grid
        self.q = float(process_noise_m2_per_s)
        self.soft_k = min(float(soft_k_sigma), float(k_sigma))
        self.support_window_scans = int(support_window_scans)
        self.k_sigma = float(k_sigma)
        self.confirm_scans = max(1, int(confirm_scans))
        self.wall_margin_m = float(wall_margin_m)
        self.wall_tol_m = float(wall_tol_m)
        self.envelope_tol_m = float(envelope_tol_m)
        self._nc = grid.nu * grid.nv
        ref = self._make_band_ref()
        self._is_band = ref >= 0
        self._band_cells = np.flatnonzero(self._is_band).astype(np.int64)  # sorted: binary search
        self._band_ref_c = ref[self._band_cells].astype(np.int32)
        # tiles within this many cells of a changed cell are marked dirty (the mapper sets its
        # gap-fill reach; shorter than a tile)
        self.dirty_halo_cells = 0
        ua, va = grid.u_axis, grid.v_axis
        self._gc = _GridC(
            nu=grid.nu, nv=grid.nv, u0_m=grid.u0_m, v0_m=grid.v0_m, ua0=ua[0], ua1=ua[1], va0=va[0], va1=va[1],
            inv_cell=1.0 / grid.cell_m, k2=self.k_sigma ** 2, soft_k2=self.soft_k ** 2, q_m2_per_ns=self.q * 1e-9,
            envelope_tol_m=self.envelope_tol_m, wall_tol_m=self.wall_tol_m, confirm_scans=self.confirm_scans,
            support_window_scans=self.support_window_scans, soft_support=SOFT_SUPPORT, tile_shift=TILE_CELLS.bit_length() - 1,
            n_tiles_v=-(-grid.nv // TILE_CELLS), n_band=self._band_cells.size)
        self.reset()

    def reset(self) -> None:
        self._queue = []
        self._bound = None  # the arrays whose pointers the kernel holds (see _bind)
        nc = self._nc
        f32 = np.float32
        # float32 layers: heights in the silo are metres above the floor (< 10 m), where float32
        # resolves 1 µm; variances need only relative precision. The arithmetic is float64.
        self._h = np.full(nc, np.nan, dtype=f32)
        self._var = np.full(nc, np.nan, dtype=f32)
        self._count = np.zeros(nc, dtype=np.int32)
        self._zmin = np.full(nc, np.nan, dtype=f32)
        self._zmax = np.full(nc, np.nan, dtype=f32)
        self._last = np.zeros(nc, dtype=np.int64)  # >= 0: the kernel marks a scan's cells by negative values
        # pending accumulator (valid where _p_n > 0; the other fields are restarted, not cleared)
        self._p_sw = np.zeros(nc, dtype=f32)
        self._p_swz = np.zeros(nc, dtype=f32)
        self._p_n = np.zeros(nc, dtype=np.uint8)
        self._p_count = np.zeros(nc, dtype=np.uint16)  # points held (saturates at 65535)
        # (no pending min/max: a re-learnt cell's min/max are those of the batch that re-learnt it)
        # step record: the latest departure (or soft step) of each cell, pending or re-learnt:
        # its scan number, step and sigma; cleared by a calm scan
        self._dep_hi = np.full(nc, _NO_SCAN, dtype=np.int32)
        # float16: a step is resolved to 1/1000 of itself and its sigma likewise, plenty for the
        # "same step within k sigma" test
        self._dep_d = np.zeros(nc, dtype=np.float16)
        self._dep_std = np.zeros(nc, dtype=np.float16)
        g = self.grid
        self.dirty_tiles = np.ones((-(-g.nu // TILE_CELLS), -(-g.nv // TILE_CELLS)), dtype=bool)
        # tiles whose read-out layers changed since take_changed_tiles(): the kernel's dirty
        # tiles (taken after every fuse: the mapper clears those for its volume) and the tiles
        # disturb() touched (it changes variances without moving the volume's tiles)
        self._changed_tiles = np.ones_like(self.dirty_tiles)
        self.scans = 0
        self.points_fused = 0
        self.points_outside = 0
        self.points_wall = 0
        self.points_pending = 0
        self.cells_relearnt = 0
        self.contact_cells = 0  # tyre-contact heights fused (observe_contacts)
        self.contact_steps = 0  # ... of which departed from the estimate beyond the gate (taken)

    #: what the grid derives from its config (not checkpointed: a restart builds it again)
    STATE_SKIP = frozenset({"grid", "batch_scans", "q", "soft_k", "support_window_scans", "k_sigma", "confirm_scans",
                            "wall_margin_m", "wall_tol_m", "envelope_tol_m", "_nc", "_is_band", "_band_cells",
                            "_band_ref_c", "dirty_halo_cells", "_gc", "_bound", "_queue", "dirty_tiles",
                            "_changed_tiles",
                            # the pending evidence of steps not confirmed yet (a few scans): a
                            # restart starts it afresh, the next scans confirm them again
                            "_p_sw", "_p_swz", "_p_n", "_p_count"})

    def checkpoint_state(self) -> dict:
        """The grid's state (queued scans fused first), as live arrays: read it on this thread."""
        self.flush()
        return state.capture(self, self.STATE_SKIP, copy=False)

    def restore_state(self, st: dict) -> list[str]:
        """Put a :meth:`checkpoint_state` back; every tile is dirty (the volume, the layers)."""
        self._queue = []
        refused = state.restore(self, st)
        self._bound = None  # the kernel takes the new arrays' pointers
        self.dirty_tiles[:] = True
        self._changed_tiles[:] = True
        return refused

    @property
    def nbytes(self) -> int:
        """Bytes held by the per-cell state (the grid's memory)."""
        return sum(a.nbytes for a in (self._h, self._var, self._count, self._zmin, self._zmax, self._last,
                                      self._p_sw, self._p_swz, self._p_n, self._p_count,
                                      self._dep_hi, self._dep_d, self._dep_std, self._band_cells,
                                      self._band_ref_c, self._is_band, self.dirty_tiles))

    def _make_band_ref(self) -> np.ndarray:
        """Flat index of each wall-band cell's reference interior cell, −1 off the band."""
        g = self.grid
        c, m = g.cell_m, self.wall_margin_m
        uc = g.u0_m + (np.arange(g.nu) + 0.5) * c
        vc = g.v0_m + (np.arange(g.nv) + 0.5) * c
        half = g.width_m / 2
        U, V = np.meshgrid(uc, vc, indexing="ij")
        inside = g.inside_mask()
        ref = np.full((g.nu, g.nv), -1, dtype=np.int64)
        iv_ok = np.flatnonzero(np.abs(vc) <= half - m)
        u_hi = g.length_m - m if g.back_wall else g.length_m
        iu_ok = np.flatnonzero((uc > 0) & (uc <= u_hi))
        if m <= 0 or iv_ok.size == 0 or iu_ok.size == 0:
            return ref.ravel()
        band_side = inside & (np.abs(V) > half - m)
        band_back = inside & (U > u_hi) if g.back_wall else np.zeros_like(inside)
        band = band_side | band_back
        map_iv = iv_ok[np.argmin(np.abs(vc[iv_ok][None, :] - vc[:, None]), axis=1)]
        map_iu = iu_ok[np.argmin(np.abs(uc[iu_ok][None, :] - uc[:, None]), axis=1)]
        IU, IV = np.meshgrid(np.arange(g.nu), np.arange(g.nv), indexing="ij")
        r_iu = np.where(band_back, map_iu[IU], IU)
        r_iv = np.where(band_side, map_iv[IV], IV)
        ref[band] = (r_iu * g.nv + r_iv)[band]
        return ref.ravel()

    @property
    def wall_band_mask(self) -> np.ndarray:
        return self._is_band.reshape(self.grid.nu, self.grid.nv)

    # ------------------------------------------------------------------ fusion

    def update(self, points: Points) -> int:
        """Fuse one scan's points; returns how many points were fused into estimates (with
        ``batch_scans`` > 1 the scan is queued and the return counts the batch fused now)."""
        self._queue.append(points)
        return self.flush() if len(self._queue) >= self.batch_scans else 0

    def flush(self) -> int:
        """Fuse the queued scans, scan by scan, in one call of the kernel (the read-outs call
        this first)."""
        if not self._queue:
            return 0
        q, self._queue = self._queue, []
        sc0 = self.scans + 1
        self.scans += len(q)
        g = self._bind()
        scans = [(p.xyz_site, p.var_z, p.t_ns, p.var_pose) for p in q]
        try:
            fused = _KERNEL.fuse(ctypes.addressof(g), scans, sc0)
        except TypeError:  # not float64/int64 C-contiguous arrays (the kernel reads them in place)
            scans = [tuple(None if a is None else np.ascontiguousarray(a, dtype=d) for a, d in zip(s, _POINT_DTYPES))
                     for s in scans]
            fused = _KERNEL.fuse(ctypes.addressof(g), scans, sc0)
        self._changed_tiles |= self.dirty_tiles
        self.points_fused += g.points_fused
        self.points_outside += g.points_outside
        self.points_wall += g.points_wall
        self.points_pending += g.points_pending
        self.cells_relearnt += g.cells_relearnt
        return fused

    def _bind(self) -> _GridC:
        """The kernel's view of the state: pointers to the current arrays (re-taken when an
        array was replaced, so none is ever written through a stale pointer)."""
        g = self._gc
        arrays = [getattr(self, a) for a in _STATE_ATTRS]
        if self._bound is None or any(a is not b for a, b in zip(arrays, self._bound)):
            nb = self._band_cells.size
            sizes = {"band_cells": nb, "band_ref_c": nb, "dirty": self.dirty_tiles.size}
            for name, a, dt in zip(_GridC.ARRAYS, arrays, _STATE_DTYPES):
                if a.dtype != dt or not a.flags.c_contiguous or a.size != sizes.get(name, self._nc):
                    raise TypeError(f"elevation grid state {name}: {a.dtype} {a.shape} is not what the kernel reads")
                setattr(g, name, a.ctypes.data)
            self._bound = arrays
        if not 0 <= self.dirty_halo_cells < TILE_CELLS:  # the kernel marks at most 2 x 2 tiles a cell
            raise ValueError(f"dirty_halo_cells {self.dirty_halo_cells}: 0 to {TILE_CELLS - 1}")
        g.halo_cells = int(self.dirty_halo_cells)
        g.points_fused = g.points_outside = g.points_wall = g.points_pending = g.cells_relearnt = 0
        return g

    # ------------------------------------------------------------------ read-out

    #: the map layers the grid holds (registry names, symeterd/layers.py)
    MAP_LAYERS = ("height_m", "variance_m2", "count", "min_m", "max_m", "last_seen_ns")
    LAYERS = MAP_LAYERS + ("pending",)

    def live_layers(self, layers: tuple[str, ...] = MAP_LAYERS) -> dict[str, np.ndarray]:
        """Read-only views of the state, shaped (nu, nv) (the queued scans fused first): valid
        until the grid is next updated, so for reading on the grid's own thread only (the
        mapper publishes copies of the changed tiles, :meth:`take_changed_tiles`)."""
        self.flush()
        sh = (self.grid.nu, self.grid.nv)
        src = {"height_m": self._h, "variance_m2": self._var, "count": self._count, "min_m": self._zmin,
               "max_m": self._zmax, "last_seen_ns": self._last}
        out = {}
        for k in layers:
            a = src[k].reshape(sh)  # a view
            a.flags.writeable = False
            out[k] = a
        return out

    def take_changed_tiles(self) -> np.ndarray:
        """The tiles (ntu, ntv) whose layers (:attr:`MAP_LAYERS`) changed since the last call
        (all after a reset); the queued scans are fused first."""
        self.flush()
        out, self._changed_tiles = self._changed_tiles, np.zeros_like(self._changed_tiles)
        return out

    def snapshot_arrays(self, layers: tuple[str, ...] = LAYERS) -> dict[str, np.ndarray]:
        """Copies of the layers, shaped (nu, nv): height_m, variance_m2, count, min_m, max_m,
        pending (a change is being confirmed), last_seen_ns (0 = never). Height/variance/min/max
        are NaN where never observed. All float layers float32 (their storage)."""
        self.flush()
        sh = (self.grid.nu, self.grid.nv)
        out = self.live_layers(tuple(k for k in layers if k != "pending"))
        out = {k: (self._p_n > 0).reshape(sh) if k == "pending" else out[k].copy() for k in layers}
        return out

    def height_at(self, iu: int, iv: int) -> float:
        self.flush()
        return float(self._h[iu * self.grid.nv + iv])

    # ------------------------------------------------------------------ known disturbances

    def last_seen_ns(self, cells: np.ndarray) -> np.ndarray:
        """When the fused scans last observed each of ``cells`` (flat indices; 0 = never).
        Scans still queued for the batch are not in it yet."""
        return self._last[np.asarray(cells, dtype=np.int64).reshape(-1)].copy()

    def disturb(self, cells: np.ndarray, var_add_m2: float) -> None:
        """A known disturbance of cells (flat indices): a tyre has just passed over them and the
        surface sank by an unknown amount. Their height variance grows by ``var_add_m2``, so the
        next scans are fused with a large gain and the estimate re-learns the sunk surface
        within a scan or two, where the long history of a well-seen cell would hold it near the
        old height. Unobserved cells (NaN) stay unobserved; only the variance is touched.
        Scans still queued for the batch were taken before the pass (they wait for the poses
        that cover them); they rarely see a cell under a tyre (the tractor's body hides it), and
        one that does fuses its pre-pass height with the larger gain too."""
        if var_add_m2 <= 0:
            return
        c = np.asarray(cells, dtype=np.int64).reshape(-1)
        if c.size == 0:
            return
        v = self._var[c]
        self._var[c] = np.where(np.isfinite(v), v + np.float32(var_add_m2), v)
        iu, iv = np.divmod(c, self.grid.nv)
        self._changed_tiles[iu // TILE_CELLS, iv // TILE_CELLS] = True

    def observe_contacts(self, cells: np.ndarray, z_m: np.ndarray, var_m2, t_ns: int) -> int:
        """Heights measured by the tractor's tyres (flat cell indices, heights, variances:
        one for all or one per cell): the surface they stand on just after their pass. One observation
        per cell and crossing, fused like a scan's cell mean but without the change gate: the
        tyre is on that surface, so a departure is a change taken at once (the pose's height
        error, shared by the cells, is in ``var_m2``). A never-seen cell takes the height (the
        lidar's blind zone, e.g. the foot of the ramp, gets its sinking). A pending change is
        dropped (the scans behind it saw the surface before this pass). Returns the cells set."""
        c = np.asarray(cells, dtype=np.int64).reshape(-1)
        z = np.asarray(z_m, dtype=np.float64).reshape(-1)
        R = np.broadcast_to(np.asarray(var_m2, dtype=np.float64), z.shape)
        ok = np.isfinite(z) & np.isfinite(R) & (R > 0)
        c, z, var_m2 = c[ok], z[ok], R[ok]
        if c.size == 0:
            return 0
        self.flush()  # the queued scans were taken before this pass
        h = self._h[c].astype(np.float64)
        P = self._var[c].astype(np.float64)
        seen = np.isfinite(h) & np.isfinite(P)
        gate = seen & ((z - h) ** 2 <= self.k_sigma ** 2 * (P + var_m2))
        Pn = np.where(gate, 1.0 / (1.0 / np.where(seen, P, 1.0) + 1.0 / var_m2), var_m2)
        hn = np.where(gate, Pn * (np.where(seen, h, 0.0) / np.where(seen, P, 1.0) + z / var_m2), z)
        self._h[c] = hn.astype(np.float32)
        self._var[c] = Pn.astype(np.float32)
        self._last[c] = int(t_ns)
        self._p_n[c] = 0
        self._dep_hi[c] = _NO_SCAN
        self.contact_cells += int(c.size)
        self.contact_steps += int(np.count_nonzero(~gate & seen))
        self._mark_dirty(c)
        return int(c.size)

    def assume_surface(self, cells: np.ndarray | None, height_m, variance_m2, last_seen_ns: int) -> None:
        """Take a surface as known on ``cells`` (flat indices; None: every cell), as if scans had
        observed it at ``last_seen_ns``: height and variance (one for all or one per cell),
        nothing pending. For a map known beforehand (tests, a restored map)."""
        self.flush()
        c = slice(None) if cells is None else np.asarray(cells, dtype=np.int64).reshape(-1)
        self._h[c] = np.float32(height_m) if np.ndim(height_m) == 0 else np.asarray(height_m, dtype=np.float32)
        self._var[c] = np.float32(variance_m2) if np.ndim(variance_m2) == 0 else np.asarray(variance_m2, dtype=np.float32)
        self._last[c] = int(last_seen_ns)
        self._p_n[c] = 0
        if cells is None:
            self.dirty_tiles[:] = True
            self._changed_tiles[:] = True
        else:
            self._mark_dirty(c)

    def _mark_dirty(self, c: np.ndarray) -> None:
        """The tiles within the halo of cells ``c`` (flat) dirty, as the kernel marks them."""
        g = self.grid
        iu, iv = np.divmod(c, g.nv)
        halo = self.dirty_halo_cells
        for du in (-halo, halo):
            for dv in (-halo, halo):
                tu = np.clip(iu + du, 0, g.nu - 1) // TILE_CELLS
                tv = np.clip(iv + dv, 0, g.nv - 1) // TILE_CELLS
                self.dirty_tiles[tu, tv] = True
        self._changed_tiles |= self.dirty_tiles


__all__ = ["ElevationGrid", "TILE_CELLS"]
