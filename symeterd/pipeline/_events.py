"""Rate-limited :class:`~symeterd.messages.Event` construction for the pipeline stages.

A sensor that goes bad produces a bad sample at 100 Hz; the operator needs one sentence, not a
hundred a second. :class:`EventLimiter` lets the first occurrence of each ``kind`` through,
then at most one per ``interval_ns`` (measured on the messages' own timeline, so replay and the
accelerated simulator behave like the tractor), carrying how many were suppressed meanwhile.
"""

from __future__ import annotations

from typing import Any

from ..messages import Event, Severity


class EventLimiter:
    def __init__(self, source: str, interval_ns: int = 5_000_000_000):
        self.source = source
        self.interval_ns = int(interval_ns)
        self._last_ns: dict[str, int] = {}
        self._suppressed: dict[str, int] = {}

    def make(self, t_ns: int, kind: str, severity: Severity, message: str, out: list, **data: Any) -> None:
        """Append an Event to ``out`` unless one of this kind went out less than ``interval_ns`` ago."""
        last = self._last_ns.get(kind)
        if last is not None and 0 <= t_ns - last < self.interval_ns:
            self._suppressed[kind] = self._suppressed.get(kind, 0) + 1
            return
        suppressed = self._suppressed.pop(kind, 0)
        if suppressed:
            data["suppressed_since_last"] = suppressed
        self._last_ns[kind] = int(t_ns)
        out.append(Event(int(t_ns), self.source, kind, severity, message, data))

    def always(self, t_ns: int, kind: str, severity: Severity, message: str, out: list, **data: Any) -> None:
        """Append an Event unconditionally (state transitions, which are rare by nature)."""
        out.append(Event(int(t_ns), self.source, kind, severity, message, data))
