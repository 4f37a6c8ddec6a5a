"""A simulated driver who follows the dashboard's guidance cue instead of a scripted plan
(``[sim] drive = "cue"``; docs/simulator.md, docs/dashboard.md "Guidance").

At the end of every run (a :class:`~symeterd.sim.tractor.Leg`) the driver reads the cue, as a
driver glances at the lightbar before setting off: the lane's line ``v_m``, its start and end
and the direction. He drives forwards up the silo and reverses down it (the tractor keeps
facing the back wall, as in the scripted plan), moving over to a new lane's line within the
first metres of the run; reversing, he goes ``RUN_OUT_M`` past the lane's start onto the
apron, where the change of lane begins. With no map yet (``no_map``: the start-up mount
checks hold the scans until he has driven straight for a few seconds, and the tablet says so)
he drives straight up and back along the line he stands on, as a driver starts packing; with a
map but no lane in the cue (all done) he waits where he is.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from .tractor import Leg

#: reversing, the driver backs this far past the lane's start (off the heap's foot) before
#: the next run up: the lane change then starts on the apron
RUN_OUT_M = 2.0
#: the run over which he moves to a new lane's line: at least this, and 4 m per metre across
MIN_SHIFT_RUN_M = 6.0
#: with no map yet, the driver's first runs go this far up from where he started and back
FIRST_RUN_M = 12.0
#: lines nearer than this to the tractor's own position count as the same line
SAME_LINE_M = 0.05

Cue = Callable[[], "dict | None"]


class CuePlan:
    """The drive plan of a driver following ``cue()`` (the guidance dict of
    :class:`~symeterd.pipeline.guidance.LaneGuide`, or None); ``attach(tractor)`` gives him
    his own position. ``u_start``/``v_start``: where the tractor stands at the start."""

    def __init__(self, speed_mps: float, *, u_start_m: float = -2.0, v_start_m: float = 0.0, cue: Cue | None = None,
                 first_run_m: float = FIRST_RUN_M):
        self.speed = float(speed_mps)
        self.first_run_m = float(first_run_m)
        self.u_start, self.v_start = float(u_start_m), float(v_start_m)
        self.cue: Cue = cue or (lambda: None)
        self._tractor = None
        self.legs_driven = 0

    def attach(self, tractor) -> None:
        self._tractor = tractor

    def __getstate__(self) -> dict:
        # the cue reads the running daemon: a restored world is given it again (set_cue)
        return {k: v for k, v in self.__dict__.items() if k != "cue"}

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self.cue = lambda: None

    def _where(self) -> tuple[float, float]:
        t = self._tractor
        return (t.u, t.v) if t is not None else (self.u_start, self.v_start)

    def next_leg(self) -> Leg:
        """The run the cue asks for from where the tractor is now."""
        u, v = self._where()
        cue = self.cue() or {}
        lane = cue.get("lane")
        if cue.get("state", "no_map") == "no_map":
            # no map yet: up the line he stands on, then back to where he started
            far = self.u_start + self.first_run_m
            d = 1 if u < 0.5 * (self.u_start + far) else -1
            self.legs_driven += 1
            return Leg(np.array([(u, v), (far if d > 0 else self.u_start, v)]), d, self.speed)
        if lane is None or cue.get("state") != "lane":
            return Leg(np.array([(u, v), (u + 1e-3, v)]), 1, 0.0)  # no lane: wait (a pause, then read again)
        d = 1 if int(cue.get("direction_sign", 1)) > 0 else -1
        c = float(lane["v_m"])
        u_end = float(lane["u1_m"]) if d > 0 else float(lane["u0_m"]) - RUN_OUT_M
        if d * (u_end - u) < 0.05:
            return Leg(np.array([(u, v), (u + 1e-3, v)]), 1, 0.0)  # at the end already: the cue turns next
        pts = [(u, v)]
        dv = abs(c - v)
        if dv > SAME_LINE_M:
            run = max(MIN_SHIFT_RUN_M, 4.0 * dv)
            u_a = u + d * 1.0
            u_b = u + d * min(run, abs(u_end - u) - 0.5)
            if d * (u_b - u_a) > 0.5:
                pts += [(u_a, v), (u_b, c)]
        pts.append((u_end, c))
        self.legs_driven += 1
        return Leg(np.array(pts, dtype=float), d, self.speed)

    def legs(self):
        while True:
            yield self.next_leg()


__all__ = ["CuePlan", "RUN_OUT_M"]
