"""ADT and DPS: the running ledger agrees with the definitions."""

import math

from hypothesis import given
from hypothesis import strategies as st

from csweep_mj.core.metrics import MetricsLedger, adt, dps

events = st.lists(
    st.tuples(
        st.integers(0, 1000),  # occurrence time
        st.one_of(st.none(), st.integers(0, 500)),  # delay until seen, None = still pending
    ),
    max_size=40,
)


@given(events, st.integers(0, 600))
def test_ledger_matches_the_definitions(evts, window_start):
    now = 2000
    ledger = MetricsLedger()
    ledger.start_window(window_start)
    occurred, seen = [], []
    detections_in_window = 0
    for o, delay in evts:
        ledger.occurred(o)
        if delay is not None:
            ledger.detected(o, o + delay)
            detections_in_window += o + delay > window_start
        if o > window_start:
            occurred.append(o)
            seen.append(None if delay is None else o + delay)
    expected = adt(occurred, seen, now)
    got = ledger.adt(now)
    assert (math.isnan(expected) and math.isnan(got)) or math.isclose(got, expected, abs_tol=1e-9)
    assert ledger.n_detected == detections_in_window
    assert math.isclose(ledger.dps(now), dps(detections_in_window, now - window_start))


def test_undetected_event_counts_up_to_now():
    ledger = MetricsLedger()
    ledger.occurred(10)
    ledger.occurred(20)
    ledger.detected(10, 15)
    assert ledger.adt(100) == (5 + 80) / 2
    assert ledger.adt(200) == (5 + 180) / 2


def test_vanished_event_counts_its_lifetime():
    ledger = MetricsLedger()
    ledger.occurred(0)
    ledger.vanished(0, 30)
    assert ledger.adt(1000) == 30 and ledger.n_detected == 0 and ledger.n_vanished == 1


def test_no_events_gives_nan_adt_and_zero_dps():
    ledger = MetricsLedger()
    assert math.isnan(ledger.adt(10)) and ledger.dps(10) == 0.0


@given(events, st.integers(0, 600))
def test_a_window_started_mid_run_measures_only_what_follows_it(evts, window_start):
    """As a world does after a warm-up: events up to the window's start are recorded first, the
    window starts, then the rest; an event at exactly the start belongs to the time before."""
    now = 2000
    ledger = MetricsLedger()
    timeline = sorted(
        [(o, "occur", o, None) for o, _ in evts]
        + [(o + d, "seen", o, o + d) for o, d in evts if d is not None],
        key=lambda item: (item[0], item[1] == "seen"),
    )
    started = False
    for t, kind, o, seen_s in timeline:
        if not started and t > window_start:
            ledger.start_window(window_start)
            started = True
        if kind == "occur":
            ledger.occurred(o)
        else:
            ledger.detected(o, seen_s)
    if not started:
        ledger.start_window(window_start)
    occurred = [o for o, _ in evts if o > window_start]
    seen = [None if d is None else o + d for o, d in evts if o > window_start]
    expected = adt(occurred, seen, now)
    got = ledger.adt(now)
    assert (math.isnan(expected) and math.isnan(got)) or math.isclose(got, expected, abs_tol=1e-9)
    assert math.isnan(got) or got >= 0
    assert ledger.n_detected == sum(1 for o, d in evts if d is not None and o + d > window_start)
