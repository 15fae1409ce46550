"""ADT and DPS: the running ledger agrees with the definitions."""

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from csweep_mj.core.metrics import MISSED_RULES, MetricsLedger, adt, dps

events = st.lists(
    st.tuples(
        st.integers(0, 1000),  # occurrence time
        st.one_of(st.none(), st.integers(0, 500)),  # delay until seen, None = still pending
    ),
    max_size=40,
    unique_by=lambda event: event[0],  # one event per cell and second, as in every world
)


def _timeline(evts, lifetime_s=None):
    """The calls a world makes for ``evts``, in time order (a detection after its occurrence).

    With a lifetime, an event not seen within it vanishes at its end.
    """
    calls = [(o, 0, "occurred", o, None) for o, _ in evts]
    for o, delay in evts:
        if lifetime_s is not None and (delay is None or delay >= lifetime_s):
            calls.append((o + lifetime_s, 1, "vanished", o, o + lifetime_s))
        elif delay is not None:
            calls.append((o + delay, 1, "detected", o, o + delay))
    return sorted(calls, key=lambda c: (c[0], c[1]))


@pytest.mark.parametrize("rule", MISSED_RULES)
@given(events, st.one_of(st.none(), st.integers(1, 600)), st.one_of(st.none(), st.integers(1, 80)))
def test_ledger_matches_the_definitions_with_or_without_a_warmup(
    rule, evts, window_start, lifetime
):
    """The paper's ADT and DPS (no window), or a window's, equal the ledger's for any trace,
    under either rule for vanished events (``now``: the definition sees them never closed)."""
    now = 2000
    ledger = MetricsLedger(missed_rule=rule)
    if window_start is not None:
        ledger.start_window(window_start)
    occurred, closed = [], []
    for _, _, kind, o, end_s in _timeline(evts, lifetime):
        if kind == "occurred":
            ledger.occurred(o, cell=o)
            occurred.append(o)
            closed.append(None)
        else:
            getattr(ledger, kind)(o, end_s, cell=o)
            if kind == "detected" or rule == "vanished":
                closed[occurred.index(o)] = end_s
    expected = adt(occurred, closed, now, window_start)
    got = ledger.adt(now)
    assert (math.isnan(expected) and math.isnan(got)) or math.isclose(got, expected, abs_tol=1e-9)
    start = window_start or 0
    seen = [
        o + d for o, d in evts if d is not None and (lifetime is None or d < lifetime)
    ]
    detections = sum(1 for s in seen if s > start or window_start is None)
    assert ledger.n_detected == detections
    assert math.isclose(ledger.dps(now), dps(detections, now - start))


def test_undetected_event_counts_up_to_now():
    ledger = MetricsLedger()
    ledger.occurred(10)
    ledger.occurred(20)
    ledger.detected(10, 15)
    assert ledger.adt(100) == (5 + 80) / 2
    assert ledger.adt(200) == (5 + 180) / 2


def test_a_vanished_event_counts_up_to_now_by_default_and_its_lifetime_by_option():
    paper, vanished = MetricsLedger(), MetricsLedger(missed_rule="vanished")
    for ledger in (paper, vanished):
        ledger.occurred(0)
        ledger.vanished(0, 30)
        assert ledger.n_detected == 0 and ledger.n_vanished == 1 and ledger.n_pending == 0
    assert paper.adt(1000) == 1000 and vanished.adt(1000) == 30
    with pytest.raises(ValueError, match="missed-event rule"):
        MetricsLedger(missed_rule="never")


def test_no_events_gives_nan_adt_and_zero_dps():
    ledger = MetricsLedger()
    assert math.isnan(ledger.adt(10)) and ledger.dps(10) == 0.0


@given(events, st.integers(1, 600))
def test_a_warmup_keeps_the_events_pending_when_the_window_opens(evts, window_start):
    """A source never visited stays in ADT after a warm-up (the paper counts every event)."""
    now = 2000
    ledger = MetricsLedger()
    ledger.start_window(window_start)
    for _, _, kind, o, end_s in _timeline(evts):
        if kind == "occurred":
            ledger.occurred(o)
        else:
            ledger.detected(o, end_s)
    pending_at_start = [
        o for o, d in evts if o <= window_start and (d is None or o + d > window_start)
    ]
    in_window = [o for o, _ in evts if o > window_start]
    assert ledger.n_adt_events == len(pending_at_start) + len(in_window)
    assert ledger.n_occurred == len(in_window)
    assert math.isnan(ledger.adt(now)) or ledger.adt(now) >= 0


def test_a_window_cannot_open_in_the_past():
    ledger = MetricsLedger()
    ledger.occurred(50)
    with pytest.raises(ValueError, match="before the run reaches it"):
        ledger.start_window(10)


def test_event_records_follow_each_event_to_its_end():
    ledger = MetricsLedger()
    ledger.record_events()
    ledger.occurred(3, cell=7)
    ledger.occurred(4, cell=8)
    ledger.occurred(5, cell=7)
    ledger.detected(3, 9, cell=7)
    ledger.vanished(4, 14, cell=8)
    records = [(e.id, e.cell, e.occurred_s, e.detected_s, e.vanished_s) for e in ledger.events]
    assert records == [(0, 7, 3, 9, None), (1, 8, 4, None, 14), (2, 7, 5, None, None)]
    late = MetricsLedger()
    late.occurred(1)
    with pytest.raises(ValueError, match="from the start"):
        late.record_events()
