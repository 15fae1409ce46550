"""The two metrics of continual area sweeping (paper section II-A).

ADT (average detection time): ``(1/m) * sum_i (s(e_i) - o(e_i))`` over the ``m`` events that
occurred since the start, where ``o`` is when an event occurred and ``s`` when it was seen; an
event never seen counts up to the current time. With a finite lifetime, an event can vanish
before it is seen, and two rules are offered (``MISSED_RULES``):

* ``"now"`` (the default, the paper's definition read literally): a vanished event was never
  detected, so it counts up to the current time, as a pending one does;
* ``"vanished"`` (beyond the paper): it counts up to the time it vanished (it was missed for its
  whole life, and no longer waits to be found). This project's tables with lifetimes before
  this option existed used this rule.

Without a lifetime the two are the same.

DPS (detections per second): total detections divided by the elapsed seconds.

These are the defaults. A measurement window that opens at ``start_s`` (a warm-up, an option
beyond the paper) changes only what is counted, never the run: DPS counts the detections after
``start_s`` over the seconds after it, and ADT averages every event still pending when the window
opens or occurring after it, each from its own occurrence (the events the warm-up already closed
are left out, the pending ones are not: a source never visited stays in ADT).

``adt`` and ``dps`` below are the definitions over explicit event lists; ``MetricsLedger`` keeps
running sums so that both are O(1) at any time, and the tests check it against the definitions.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass

MISSED_RULES = ("now", "vanished")
"""How ADT counts an event that vanished undetected (module docstring)."""


def adt(
    occurred_s: Sequence[float],
    seen_s: Sequence[float | None],
    now_s: float,
    start_s: float | None = None,
) -> float:
    """Average detection time by definition.

    Args:
        occurred_s: occurrence time of each event.
        seen_s: detection (or vanishing) time of each event, None while it is still pending.
        now_s: the current time.
        start_s: where a measurement window opens (None: the paper's ADT over every event); an
            event closed at or before it is left out.

    Returns:
        ADT in seconds; NaN when no event counts.
    """
    delays = [
        (now_s if s is None else s) - o
        for o, s in zip(occurred_s, seen_s, strict=True)
        if start_s is None or s is None or s > start_s
    ]
    return sum(delays) / len(delays) if delays else math.nan


def dps(detections: int, elapsed_s: float) -> float:
    """Detections per second by definition (NaN for no elapsed time)."""
    return detections / elapsed_s if elapsed_s > 0 else math.nan


@dataclass
class EventRecord:
    """One event of a run, as the trace writes it.

    Attributes:
        id: the event's number in order of occurrence (from 0).
        cell: the cell it occurred in (-1 when not told).
        occurred_s: when it occurred.
        detected_s: when it was detected (None: not detected).
        vanished_s: when it vanished undetected (None: it did not).
    """

    id: int
    cell: int
    occurred_s: float
    detected_s: float | None = None
    vanished_s: float | None = None


class MetricsLedger:
    """Running sums for ADT and DPS, from time 0 (the paper's) or over a window (``start_window``).

    A world calls ``occurred``, ``detected`` and ``vanished`` as its events happen, in time order;
    ``adt`` and ``dps`` give the metrics at any time. ``record_events`` keeps every event as well
    (for a trace); ``events`` then lists them.
    """

    def __init__(self, missed_rule: str = "now") -> None:
        if missed_rule not in MISSED_RULES:
            raise ValueError(f"unknown missed-event rule {missed_rule!r}: one of {MISSED_RULES}")
        self.missed_rule = missed_rule
        """How ADT counts a vanished event (``MISSED_RULES``)."""
        self.start_s = 0.0
        """Where the measurement window opens (0: the paper's metrics, counted from the start)."""
        self._windowed = False
        self._latest_s = -math.inf
        self.n_occurred = 0
        """Events that occurred in the window."""
        self.n_detected = 0
        """Detections in the window."""
        self.n_vanished = 0
        """Events that vanished undetected in the window."""
        self.n_adt_events = 0
        """The events ADT averages (``m``): all, or those not closed before the window."""
        self.occurred_at: Counter[int] = Counter()
        """Window events by the cell they occurred in (``occurred``'s ``cell``)."""
        self.detected_at: Counter[int] = Counter()
        """Window detections by the event's cell."""
        self._sum_closed_delay_s = 0.0
        self._n_pending = 0
        self._sum_pending_occurred_s = 0.0
        self._n_missed = 0
        """Vanished events that count up to now (rule ``"now"``)."""
        self._sum_missed_occurred_s = 0.0
        self._records: list[EventRecord] | None = None
        self._open_records: dict[tuple[int, float], list[EventRecord]] = {}
        """The pending events' records by (cell, occurrence time), oldest first."""

    def start_window(self, start_s: float) -> None:
        """Opens the measurement window at ``start_s``, a time the run has not passed yet.

        Only the counting changes: detections count strictly after ``start_s``, and ADT leaves
        out the events closed at or before it (see the module docstring).

        Raises:
            ValueError: the ledger has already recorded something after ``start_s``.
        """
        if start_s < self._latest_s:
            raise ValueError(
                f"a measurement window must open before the run reaches it ({start_s:g} s < "
                f"{self._latest_s:g} s)"
            )
        self.start_s = float(start_s)
        self._windowed = True
        # Everything recorded so far happened at or before start_s: only the pending events stay.
        self.n_occurred = self.n_detected = self.n_vanished = 0
        self.occurred_at.clear()
        self.detected_at.clear()
        self.n_adt_events = self._n_pending + self._n_missed  # a missed event is never closed
        self._sum_closed_delay_s = 0.0

    def record_events(self) -> None:
        """Keeps a record of every event from now on (``events``).

        Raises:
            ValueError: events have already occurred (their records would be missing).
        """
        if self._latest_s > -math.inf:
            raise ValueError("events must be recorded from the start of a run")
        self._records = []

    @property
    def events(self) -> list[EventRecord]:
        """Every event of the run in order of occurrence (after ``record_events``)."""
        if self._records is None:
            raise ValueError("the ledger keeps no event records (call record_events first)")
        return self._records

    def _in_window(self, t_s: float) -> bool:
        return not self._windowed or t_s > self.start_s

    def occurred(self, occurred_s: float, cell: int = -1) -> None:
        """Records that an event occurred (in ``cell``, -1 when not told)."""
        self._latest_s = max(self._latest_s, occurred_s)
        self.n_adt_events += 1
        self._n_pending += 1
        self._sum_pending_occurred_s += occurred_s
        if self._in_window(occurred_s):
            self.n_occurred += 1
            self.occurred_at[cell] += 1
        if self._records is not None:
            record = EventRecord(len(self._records), cell, occurred_s)
            self._records.append(record)
            self._open_records.setdefault((cell, occurred_s), []).append(record)

    def detected(self, occurred_s: float, seen_s: float, cell: int = -1) -> None:
        """Records that an event (in ``cell``) that occurred at ``occurred_s`` was seen at
        ``seen_s``."""
        if self._in_window(seen_s):
            self.n_detected += 1
            self.detected_at[cell] += 1
        self._close(occurred_s, seen_s)
        if self._records is not None:
            self._closed_record(cell, occurred_s).detected_s = seen_s

    def vanished(self, occurred_s: float, vanished_s: float, cell: int = -1) -> None:
        """Records that an undetected event (in ``cell``) vanished at ``vanished_s``."""
        if self._in_window(vanished_s):
            self.n_vanished += 1
        if self.missed_rule == "now":  # no longer pending, but its wait goes on in ADT
            self._latest_s = max(self._latest_s, vanished_s)
            self._n_pending -= 1
            self._sum_pending_occurred_s -= occurred_s
            self._n_missed += 1
            self._sum_missed_occurred_s += occurred_s
        else:
            self._close(occurred_s, vanished_s)
        if self._records is not None:
            self._closed_record(cell, occurred_s).vanished_s = vanished_s

    def _closed_record(self, cell: int, occurred_s: float) -> EventRecord:
        key = (cell, occurred_s)
        records = self._open_records[key]
        record = records.pop(0)
        if not records:
            del self._open_records[key]
        return record

    def _close(self, occurred_s: float, end_s: float) -> None:
        self._latest_s = max(self._latest_s, end_s)
        self._n_pending -= 1
        self._sum_pending_occurred_s -= occurred_s
        if self._in_window(end_s):
            self._sum_closed_delay_s += end_s - occurred_s
        else:
            self.n_adt_events -= 1

    @property
    def n_pending(self) -> int:
        """Events still pending (neither detected nor vanished)."""
        return self._n_pending

    def adt(self, now_s: float) -> float:
        """ADT at ``now_s`` (NaN when no event counts)."""
        if self.n_adt_events == 0:
            return math.nan
        open_delay = (self._n_pending + self._n_missed) * now_s - (
            self._sum_pending_occurred_s + self._sum_missed_occurred_s
        )
        return (self._sum_closed_delay_s + open_delay) / self.n_adt_events

    def dps(self, now_s: float) -> float:
        """Detections per second over the window at ``now_s``."""
        return dps(self.n_detected, now_s - self.start_s)
