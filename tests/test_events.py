"""Event processes: timing, bounds, rates, the person, lifetimes."""


import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from csweep_mj.core.events import (
    EventField,
    EventKind,
    EventSpec,
    EventSpecError,
    dps_upper_bound,
    draw_locations,
)
from csweep_mj.core.grid_map import load_grid_map
from csweep_mj.core.gridworld import DEFAULT_MAP, neighbour_table
from csweep_mj.core.metrics import MetricsLedger

GRID = load_grid_map(DEFAULT_MAP)
FREE = GRID.free_cells
NEIGHBOURS = neighbour_table(GRID.blocked)


def make_field(kind, bound, instance=0, lifetime_s=None, seed=0, n_locations=5,
               missed_rule="now"):
    spec = EventSpec(
        kind=kind, bound=bound, instance=instance, lifetime_s=lifetime_s, n_locations=n_locations
    )
    locations = draw_locations(spec, FREE)
    ledger = MetricsLedger(missed_rule)
    rng = np.random.default_rng(seed)
    return EventField(spec, locations, NEIGHBOURS, FREE, rng, ledger), ledger


def far_cell(field):
    """A free cell that is no event location (the robot parks there to see nothing)."""
    return int(next(c for c in FREE if c not in {loc.cell for loc in field.locations}))


@pytest.mark.parametrize("instance", range(4))
def test_instance_parameters_are_in_the_papers_ranges(instance):
    binomial = draw_locations(EventSpec(EventKind.BINOMIAL, 1, instance), FREE)
    periodic = draw_locations(EventSpec(EventKind.PERIODIC, 1, instance), FREE)
    for locs in (binomial, periodic):
        assert len(locs) == 5 and len({loc.cell for loc in locs}) == 5
        assert all(not GRID.blocked.flat[loc.cell] for loc in locs)
    assert all(1 / 50 <= loc.probability <= 1 / 10 for loc in binomial)
    assert all(10 <= loc.period_s <= 50 and 0 <= loc.phase_s < loc.period_s for loc in periodic)
    assert draw_locations(EventSpec(EventKind.PERIODIC, 1, instance), FREE) == periodic


def test_periodic_events_occur_exactly_on_their_schedule():
    field, ledger = make_field("periodic", bound=None)
    field.advance(np.full(1000, far_cell(field)), 0)
    expected = sum(len(range(1 + (loc.phase_s - 1) % loc.period_s, 1001, loc.period_s))
                   for loc in field.locations)
    assert ledger.n_occurred == expected == field.pending_count


@given(st.sampled_from(["binomial", "periodic", "person"]), st.integers(1, 6), st.integers(0, 50))
@settings(max_examples=30, deadline=None)
def test_no_cell_ever_holds_more_than_the_bound(kind, bound, seed):
    field, _ = make_field(kind, bound=bound, seed=seed)
    rng = np.random.default_rng(seed)
    t = 0
    for _ in range(20):
        path = rng.choice(FREE, size=int(rng.integers(1, 30)))
        field.advance(path, t)
        t += path.size
        assert max(field.pending_cells().values(), default=0) <= bound


def test_binomial_rate_matches_its_probability():
    field, ledger = make_field("binomial", bound=None, seed=3)
    field.advance(np.full(200_000, far_cell(field)), 0)
    rate = ledger.n_occurred / 200_000
    assert rate == pytest.approx(dps_upper_bound(field.spec, field.locations), rel=0.03)


def test_detection_clears_events_on_path():
    field, ledger = make_field("periodic", bound=None)
    park = far_cell(field)
    field.advance(np.full(200, park), 0)
    pending = field.pending_cells()
    cells = np.array(sorted(pending), dtype=np.int64)
    detected = field.advance(cells, 200)
    for k, cell in enumerate(cells.tolist()):  # the robot is at cells[k] at second 201 + k
        assert detected.count(cell) >= pending[cell]
        assert all(t > 201 + k for t in field.pending_times(cell))
    assert ledger.n_detected == len(detected) > 0


def test_event_at_the_robots_cell_is_seen_the_same_second():
    field, ledger = make_field("periodic", bound=1, n_locations=1)
    loc = field.locations[0]
    field.advance(np.full(100, loc.cell), 0)
    assert ledger.n_occurred == ledger.n_detected > 0
    assert ledger.adt(100) == 0.0


def test_person_events_appear_only_where_the_person_walked():
    field, ledger = make_field("person", bound=1, seed=5)
    visited = {field.person_cell}
    park = int(FREE[0])
    for t in range(300):
        field.advance(np.array([park]), t)
        visited.add(field.person_cell)
    assert set(field.pending_cells()) <= visited
    assert ledger.n_occurred > 30
    assert dps_upper_bound(field.spec, field.locations) == pytest.approx(0.3)


def test_person_walks_to_neighbouring_free_cells():
    field, _ = make_field("person", bound=1, seed=7)
    width = GRID.shape[1]
    prev = field.person_cell
    for t in range(200):
        field.advance(np.array([int(FREE[0])]), t)
        dr, dc = np.divmod(field.person_cell, width)
        pr, pc = np.divmod(prev, width)
        assert abs(dr - pr) + abs(dc - pc) == 1 and not GRID.blocked.flat[field.person_cell]
        prev = field.person_cell


def test_events_with_a_lifetime_vanish_unseen():
    field, ledger = make_field("periodic", bound=None, lifetime_s=5, missed_rule="vanished")
    field.advance(np.full(500, far_cell(field)), 0)
    assert ledger.n_detected == 0 and ledger.n_vanished > 0
    assert ledger.n_vanished + field.pending_count == ledger.n_occurred
    assert all(t > 495 for loc in field.locations for t in field.pending_times(loc.cell))
    assert ledger.adt(500) <= 5  # each missed event counted over its 5 s life
    paper, paper_ledger = make_field("periodic", bound=None, lifetime_s=5)
    paper.advance(np.full(500, far_cell(paper)), 0)
    assert paper_ledger.adt(500) > 100  # the paper's rule: still waiting at 500 s


@pytest.mark.parametrize(
    ("kwargs", "fragment"),
    [
        ({"kind": "poisson", "bound": 1, "instance": 0}, "unknown event kind"),
        ({"kind": "binomial", "bound": 0, "instance": 0}, "at least 1"),
        ({"kind": "binomial", "bound": 1, "instance": -1}, "non-negative"),
        ({"kind": "binomial", "bound": 1, "instance": 0, "lifetime_s": 0}, "positive"),
    ],
)
def test_bad_event_specs_are_refused(kwargs, fragment):
    with pytest.raises(EventSpecError, match=fragment):
        EventSpec(**kwargs)


