"""Named scenarios and the :class:`Simulation` that runs one: world + tractor + sensors + truth.

Time: the simulation starts at ``t0_ns`` on the monotonic timeline (default 1000 s, the
:class:`~symeterd.timebase.VirtualClock` start) and is processed in fixed ticks of
``TICK_NS`` (50 ms). At the start of each tick the world is updated (layers being laid, tyre
passes -> compaction, truth pose recorded), the tractor is integrated to the tick's end, and
every measurement *due* in the tick is generated. Since the tick grid and the random draws do
not depend on how ``step_until`` is called, the same seed gives the same measurements for
any call pattern.

Due times (when the measurement goes on the wire):

* ``SimLidarScan``: ``t_ns`` (step 0) + 1081 steps * 25 ms / 1440 (the sweep has completed);
  scans every 25 ms.
* ``SimImuSample``: its ``t_ns``, every 1/``cfg.imu.rate_hz``.
* ``SimGnssEpoch``: its ``t_ns`` + ``cfg.gnss.latency_ms``, every 1/``cfg.gnss.rate_hz``.

Scenarios:

* ``filling-day``: the initial heap of ``cfg.sim.heap_height_m`` (flat top, 1:4 ramp at the
  open end; its top 0.25 m still loose), the tractor packing back and forth, and loose 0.3 m
  layers spread in 8 m strips from the back wall forwards (one strip every 150 s, each spread
  over 40 s) until the heap would overtop the walls by 0.5 m.
* ``empty-silo-survey``: no heap, no layers; the tractor drives the same lanes over the floor.
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass, field

import numpy as np

from ..geo import SiloGrid, euler_to_quat
from .measurements import SimGnssEpoch, SimImuSample, SimLidarScan
from .sensors import GnssModel, ImuModel, LidarModel
from .tractor import Tractor
from .truth import Truth, TyreTraversal
from .world import SiloWorld

TICK_NS = 50_000_000
LIDAR_PHASE_NS = 7_000_000  # first scan's step 0 after the start (sensors are not in phase)


@dataclass(frozen=True)
class LayerJob:
    """Loose forage of ``thickness_m`` spread over ``u0..u1`` between ``t_start_s`` and
    ``t_start_s + duration_s`` (simulation seconds), growing linearly in time."""

    t_start_s: float
    duration_s: float
    u0_m: float
    u1_m: float
    thickness_m: float


@dataclass(frozen=True)
class ScenarioSpec:
    name: str
    heap_height_m: float
    loose_top_m: float
    layers: tuple[LayerJob, ...] = field(default_factory=tuple)


def _filling_day(cfg) -> ScenarioSpec:
    H = cfg.sim.heap_height_m
    L = cfg.silo.length_m
    from .world import HEAP_TOE_U_M, RAMP_SLOPE

    u_top = HEAP_TOE_U_M + H / RAMP_SLOPE if H > 0 else HEAP_TOE_U_M
    strip, thick, period, spread = 8.0, 0.3, 150.0, 40.0
    n_strips = max(1, int(math.ceil((L - u_top) / strip))) if L - u_top > 1.0 else 0
    jobs = []
    if n_strips:
        n_levels = max(0, int(math.floor((cfg.silo.wall_height_m + 0.5 - H) / thick)))
        for i in range(n_strips * n_levels):
            j = i % n_strips
            u1 = L - j * strip
            u0 = max(u_top, u1 - strip)
            jobs.append(LayerJob(60.0 + i * period, spread, u0, u1, thick))
    return ScenarioSpec("filling-day", H, min(0.25, H), tuple(jobs))


def _empty_survey(cfg) -> ScenarioSpec:
    return ScenarioSpec("empty-silo-survey", 0.0, 0.0, ())


SCENARIOS = {"filling-day": _filling_day, "empty-silo-survey": _empty_survey}


_KIND_RANK = {SimGnssEpoch: 0, SimImuSample: 1, SimLidarScan: 2}


class Simulation:
    """World, tractor, sensors, truth and a time cursor.

    ``step_until(t_ns)`` returns every measurement due at or before ``t_ns`` not yet
    returned, in due-time order (ties: GNSS, IMU, lidar). ``truth`` holds the ground truth.
    """

    def __init__(self, cfg, seed: int | None = None, *, scenario: str | None = None, t0_ns: int = 1_000_000_000_000):
        self.cfg = cfg
        self.seed = int(cfg.sim.seed if seed is None else seed)
        name = scenario or cfg.sim.scenario
        if name not in SCENARIOS:
            raise ValueError(f"unknown scenario {name!r}; known: {', '.join(SCENARIOS)}")
        self.spec: ScenarioSpec = SCENARIOS[name](cfg)
        self.t0_ns = int(t0_ns)
        streams = np.random.SeedSequence(self.seed).spawn(5)
        r_world, r_tractor, r_lidar, r_imu, r_gnss = (np.random.default_rng(s) for s in streams)
        self.grid = SiloGrid.from_config(cfg.silo)
        self.world = SiloWorld.from_config(cfg, r_world, heap_height_m=self.spec.heap_height_m, loose_top_m=self.spec.loose_top_m)
        self.tractor = Tractor(cfg, self.world, r_tractor)
        self.lidar = LidarModel(cfg, r_lidar)
        self.imu = ImuModel(cfg, r_imu, t0_ns=self.t0_ns)
        self.gnss = GnssModel(cfg, r_gnss, t0_ns=self.t0_ns)
        self.truth = Truth(self.grid, self.world, self.t0_ns)
        self._world_traversal = TyreTraversal(4)  # tyre passes on the world's node grid -> compaction
        self._tick = 0
        self._lidar_j = 0
        self._imu_j = 0
        self._gnss_j = 0
        self._laid = [0.0] * len(self.spec.layers)
        self._pending: list[tuple[int, int, int, object]] = []
        self._seq = 0
        self._returned_until_ns = self.t0_ns - 1

    # ------------------------------------------------------------------ time

    @property
    def scenario(self) -> str:
        return self.spec.name

    def sim_s(self, t_ns) -> float:
        return (t_ns - self.t0_ns) * 1e-9

    @property
    def now_ns(self) -> int:
        """Everything due up to here has been returned."""
        return self._returned_until_ns

    def _lidar_start_ns(self, j: int) -> int:
        return self.t0_ns + LIDAR_PHASE_NS + j * LidarModel.SCAN_PERIOD_NS

    def _imu_t_ns(self, j) -> np.ndarray:
        return self.t0_ns + np.rint(np.asarray(j) * self.imu.period_ns()).astype(np.int64)

    def _gnss_t_ns(self, j) -> np.ndarray:
        return self.t0_ns + np.rint(np.asarray(j) * self.gnss.period_ns()).astype(np.int64)

    # ------------------------------------------------------------------ ticks

    def _update_world(self, tau: float, t_ns: int) -> None:
        # layers: whole seconds of spreading are applied at once (cheap, still smooth to drive)
        for i, job in enumerate(self.spec.layers):
            if tau < job.t_start_s or self._laid[i] >= 1.0:
                continue
            frac = min(1.0, math.floor(tau - job.t_start_s + 1e-9) / job.duration_s)
            if frac > self._laid[i]:
                self.world.lay_layer(job.u0_m, job.u1_m, job.thickness_m * (frac - self._laid[i]))
                self._laid[i] = frac
        k = self.tractor.kinematics([tau])
        uv, psi, steer = k["uv"][0], float(k["psi_silo"][0]), float(k["steer"][0])
        patches = self.tractor.patches_from(float(uv[0]), float(uv[1]), psi, steer)
        self.truth.count_passes(patches)
        covered = [self.world.nodes_in_rect(p.centre_uv, p.yaw_silo_rad, p.length_m, p.width_m) for p in patches]
        for new in self._world_traversal.update(covered):
            self.world.compact_nodes(new)
        q = euler_to_quat(k["roll"][0], k["pitch"][0], k["yaw"][0])
        self.truth.record_pose(t_ns, k["pos_enu"][0], q, k["vel_enu"][0], float(k["speed"][0]), steer)

    def _push(self, due_ns: int, m) -> None:
        heapq.heappush(self._pending, (int(due_ns), _KIND_RANK[type(m)], self._seq, m))
        self._seq += 1

    def _process_tick(self) -> None:
        k = self._tick
        T0 = self.t0_ns + k * TICK_NS
        T1 = T0 + TICK_NS
        tau0 = self.sim_s(T0)
        self.tractor.advance_to(tau0)
        self._update_world(tau0, T0)
        self.tractor.advance_to(self.sim_s(T1))
        # lidar scans completing in [T0, T1)
        sweep = self.lidar.sweep_ns
        while self._lidar_start_ns(self._lidar_j) + sweep < T1:
            t_ns = self._lidar_start_ns(self._lidar_j)
            self._push(t_ns + sweep, self.lidar.measure(t_ns, self.sim_s(t_ns), self.tractor, self.world))
            self._lidar_j += 1
        # IMU samples in [T0, T1)
        j1 = self._imu_j
        while self._imu_t_ns(j1) < T1:
            j1 += 1
        if j1 > self._imu_j:
            t = self._imu_t_ns(np.arange(self._imu_j, j1))
            for m in self.imu.measure(t, (t - self.t0_ns) * 1e-9, self.tractor):
                self._push(m.t_ns, m)
            self._imu_j = j1
        # GNSS epochs due in [T0, T1)
        lat = self.gnss.latency_ns
        j1 = self._gnss_j
        while self._gnss_t_ns(j1) + lat < T1:
            j1 += 1
        if j1 > self._gnss_j:
            t = self._gnss_t_ns(np.arange(self._gnss_j, j1))
            for m in self.gnss.measure(t, (t - self.t0_ns) * 1e-9, self.tractor):
                self._push(m.t_ns + lat, m)
            self._gnss_j = j1
        self._tick += 1

    # ------------------------------------------------------------------ public

    def step_until_timed(self, t_ns: int) -> list[tuple[int, object]]:
        """Like :meth:`step_until` but each item is ``(due_ns, measurement)``."""
        t_ns = int(t_ns)
        while self.t0_ns + self._tick * TICK_NS <= t_ns:
            self._process_tick()
        out = []
        while self._pending and self._pending[0][0] <= t_ns:
            due, _, _, m = heapq.heappop(self._pending)
            out.append((due, m))
        self._returned_until_ns = max(self._returned_until_ns, t_ns)
        return out

    def step_until(self, t_ns: int) -> list:
        """All measurements (SimLidarScan, SimImuSample, SimGnssEpoch) due at or before
        ``t_ns`` and not returned yet, in due-time order."""
        return [m for _, m in self.step_until_timed(t_ns)]

    def next_due_ns(self) -> int:
        """Due time of the next measurement (processes ahead as needed)."""
        while not self._pending:
            self._process_tick()
        return self._pending[0][0]

    def vehicle_state_ns(self, t_ns: int):
        """Truth :class:`~symeterd.sim.tractor.VehicleState` at ``t_ns`` (recent history only)."""
        return self.tractor.state_at(self.sim_s(t_ns))
