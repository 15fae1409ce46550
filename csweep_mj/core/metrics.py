"""The two metrics of continual area sweeping (paper section II-A).

ADT (average detection time): ``(1/m) * sum_i (s(e_i) - o(e_i))`` over the ``m`` events that
occurred, where ``o`` is when an event occurred and ``s`` when it was seen; an event never seen
counts up to the current time. An event that vanished (finite lifetime) before being seen counts
up to the time it vanished: it was missed for its whole life.

DPS (detections per second): total detections divided by the elapsed seconds.

``adt`` and ``dps`` below are the definitions over explicit event lists; ``MetricsLedger`` keeps
running sums so that both are O(1) at any time, and the tests check it against the definitions.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Sequence


def adt(occurred_s: Sequence[float], seen_s: Sequence[float | None], now_s: float) -> float:
    """Average detection time by definition.

    Args:
        occurred_s: occurrence time of each event.
        seen_s: detection (or vanishing) time of each event, None while it is still pending.
        now_s: the current time.

    Returns:
        ADT in seconds; NaN when no event has occurred.
    """
    if not occurred_s:
        return math.nan
    total = sum((now_s if s is None else s) - o for o, s in zip(occurred_s, seen_s, strict=True))
    return total / len(occurred_s)


def dps(detections: int, elapsed_s: float) -> float:
    """Detections per second by definition (NaN for no elapsed time)."""
    return detections / elapsed_s if elapsed_s > 0 else math.nan


class MetricsLedger:
    """Running sums for ADT and DPS over a measurement window that starts at ``start_s``.

    DPS counts every detection made after ``start_s``; ADT averages the events that occurred
    after ``start_s`` (events pending from before the window count as detections when seen, but
    not in ADT, since their occurrence lies outside the window). After ``start_window`` "after"
    is strict: a world starts the window at the time it has reached, so an event at exactly
    ``start_s`` was recorded before the window began and belongs to the time before it. A fresh
    ledger's window holds its start instant too.
    """

    def __init__(self) -> None:
        self.start_window(0.0)
        self._from_s = -math.inf  # a fresh ledger's window holds time 0 too

    def start_window(self, start_s: float) -> None:
        """Starts measuring at ``start_s``: counts reset, events already pending left out of ADT."""
        self.start_s = float(start_s)
        self._from_s = self.start_s
        """Events and detections count when strictly later than this."""
        self.n_occurred = 0
        self.n_detected = 0
        self.occurred_at: Counter[int] = Counter()
        """Window events by the cell they occurred in (``occurred``'s ``cell``)."""
        self.detected_at: Counter[int] = Counter()
        """Window detections by the event's cell."""
        self.n_vanished = 0
        self._sum_closed_delay_s = 0.0
        self._n_pending = 0
        self._sum_pending_occurred_s = 0.0

    def occurred(self, occurred_s: float, cell: int = -1) -> None:
        """Records that an event occurred (in ``cell``, -1 when not told)."""
        if occurred_s > self._from_s:
            self.n_occurred += 1
            self.occurred_at[cell] += 1
            self._n_pending += 1
            self._sum_pending_occurred_s += occurred_s

    def detected(self, occurred_s: float, seen_s: float, cell: int = -1) -> None:
        """Records that an event (in ``cell``) that occurred at ``occurred_s`` was seen at
        ``seen_s``."""
        if seen_s > self._from_s:
            self.n_detected += 1
            self.detected_at[cell] += 1
        self._close(occurred_s, seen_s)

    def vanished(self, occurred_s: float, vanished_s: float) -> None:
        """Records that an undetected event vanished at ``vanished_s``."""
        if occurred_s > self._from_s:
            self.n_vanished += 1
        self._close(occurred_s, vanished_s)

    def _close(self, occurred_s: float, end_s: float) -> None:
        if occurred_s > self._from_s:
            self._n_pending -= 1
            self._sum_pending_occurred_s -= occurred_s
            self._sum_closed_delay_s += end_s - occurred_s

    @property
    def n_pending(self) -> int:
        """Events of the window still pending."""
        return self._n_pending

    def adt(self, now_s: float) -> float:
        """ADT of the window's events at ``now_s`` (NaN when none occurred)."""
        if self.n_occurred == 0:
            return math.nan
        open_delay = self._n_pending * now_s - self._sum_pending_occurred_s
        return (self._sum_closed_delay_s + open_delay) / self.n_occurred

    def dps(self, now_s: float) -> float:
        """Detections per second over the window at ``now_s``."""
        return dps(self.n_detected, now_s - self.start_s)
