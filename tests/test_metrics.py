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
    ledger = MetricsLedger(start_s=window_start)
    occurred, seen = [], []
    detections_in_window = 0
    for o, delay in evts:
        ledger.occurred(o)
        if delay is not None:
            ledger.detected(o, o + delay)
            detections_in_window += o + delay >= window_start
        if o >= window_start:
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
