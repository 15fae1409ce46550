"""Event processes of continual area sweeping, in whole seconds (paper sections II and V-A).

Kinds:
    binomial: at each second, a location produces one event with probability ``p``
        (``p`` drawn uniformly in [1/50, 1/10] per location); long-run rate ``p`` per second.
    periodic: a location produces an event every ``T`` seconds (``T`` an integer drawn uniformly
        in [10, 50] per location, phase uniform in [0, T)); long-run rate ``1/T``.
    person: a random walker on free cells (one 4-neighbour move per second, uniformly among the
        free neighbours) leaves an event at its cell with probability 0.3 each second; rate 0.3.
        The paper says only "a 30% chance in each step"; the choices it leaves open are options
        (``EventSpec``): ``person_step`` "decision" makes a step (a move, then the 30% chance)
        once per robot decision, at its first second, instead of every second;
        ``person_may_stay`` adds standing still to the walker's choices; and the lifetime
        below ("events can also stop", section II-B).

Common rules:
    * A per-cell bound ``B`` (``None`` = unbounded): an event that would make a cell hold more
      than ``B`` pending (undetected) events does not occur at all.
    * Optional lifetime: a pending event vanishes ``lifetime_s`` seconds after it occurred.
    * Location processes use 5 locations drawn per *instance* (the instance seed fixes places,
      probabilities, periods and phases); the *run* seed drives the random draws of a run.
    * Order within second ``t``: expired events vanish first, then the events of second ``t``
      occur (the person moves, then may leave an event), then the robot observes the cell it is
      in at ``t`` and detects every pending event there.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from enum import StrEnum

import numpy as np

from csweep_mj.core.metrics import MetricsLedger

N_LOCATIONS = 5
"""Event locations per instance, as in the paper."""
_BLOCKED = np.iinfo(np.int64).max
"""Next-event time of a location whose cell is full until the robot looks."""


class EventKind(StrEnum):
    """The event processes of the paper."""

    BINOMIAL = "binomial"
    PERIODIC = "periodic"
    PERSON = "person"


class PersonStep(StrEnum):
    """When the person of person events takes a step (a move and its chance of an event)."""

    SECOND = "second"
    DECISION = "decision"


class EventSpecError(ValueError):
    """An event specification that cannot be used."""


@dataclass(frozen=True)
class EventSpec:
    """What events an instance has.

    Attributes:
        kind: which process.
        bound: most pending events per cell; None for unbounded.
        instance: the instance seed (places and parameters of the locations).
        lifetime_s: seconds after which an undetected event vanishes; None for never.
        n_locations: number of event locations (location processes).
        binomial_p_range: range of the per-second probability of a binomial location.
        period_range_s: range of the period of a periodic location, in whole seconds.
        person_event_prob: probability that the person leaves an event at each of its steps.
        person_step: a person step every second (default) or once per robot decision.
        person_may_stay: the person may also stand still (one more choice beside its free
            neighbours); default: it always moves where it can.
    """

    kind: EventKind
    bound: int | None
    instance: int
    lifetime_s: float | None = None
    n_locations: int = N_LOCATIONS
    binomial_p_range: tuple[float, float] = (1 / 50, 1 / 10)
    period_range_s: tuple[int, int] = (10, 50)
    person_event_prob: float = 0.3
    person_step: PersonStep = PersonStep.SECOND
    person_may_stay: bool = False

    def __post_init__(self) -> None:
        try:
            object.__setattr__(self, "kind", EventKind(self.kind))
        except ValueError:
            kinds = ", ".join(k.value for k in EventKind)
            raise EventSpecError(f"unknown event kind {self.kind!r} (choose {kinds})") from None
        try:
            object.__setattr__(self, "person_step", PersonStep(self.person_step))
        except ValueError:
            steps = ", ".join(k.value for k in PersonStep)
            raise EventSpecError(
                f"unknown person step {self.person_step!r} (choose {steps})"
            ) from None
        person_options = self.person_step is not PersonStep.SECOND or self.person_may_stay
        if person_options and self.kind is not EventKind.PERSON:
            raise EventSpecError("the person's step and stay options need person events")
        if self.bound is not None and self.bound < 1:
            raise EventSpecError(f"bound must be at least 1 (or unbounded), got {self.bound}")
        if self.lifetime_s is not None and self.lifetime_s <= 0:
            raise EventSpecError(f"lifetime must be positive, got {self.lifetime_s}")
        if self.instance < 0:
            raise EventSpecError(f"instance must be a non-negative integer, got {self.instance}")
        if self.n_locations < 1:
            raise EventSpecError(f"need at least one event location, got {self.n_locations}")


@dataclass(frozen=True)
class EventLocation:
    """One place where events appear.

    Attributes:
        cell: flat cell index.
        rate_per_s: the location's long-run event rate (before the bound).
        probability: per-second probability (binomial), else 0.
        period_s: period in seconds (periodic), else 0.
        phase_s: an event occurs at every second ``t >= 1`` with ``t % period_s == phase_s``.
    """

    cell: int
    rate_per_s: float
    probability: float = 0.0
    period_s: int = 0
    phase_s: int = 0


def draw_locations(spec: EventSpec, free_cells: np.ndarray) -> tuple[EventLocation, ...]:
    """The instance's event locations: distinct free cells and their parameters.

    Args:
        spec: the event specification (its ``instance`` seeds the draw).
        free_cells: (n_free,) flat indices of the cells events may appear in.

    Returns:
        The locations, or an empty tuple for the person process (it has no fixed locations).
    """
    if spec.kind is EventKind.PERSON:
        return ()
    if free_cells.size < spec.n_locations:
        raise EventSpecError(
            f"need {spec.n_locations} free cells for event locations, the map has {free_cells.size}"
        )
    rng = np.random.default_rng([spec.instance, 0x5EED])
    cells = rng.choice(free_cells, size=spec.n_locations, replace=False)
    locations = []
    for cell in cells:
        if spec.kind is EventKind.BINOMIAL:
            p = float(rng.uniform(*spec.binomial_p_range))
            locations.append(EventLocation(cell=int(cell), rate_per_s=p, probability=p))
        else:
            low, high = spec.period_range_s
            period = int(rng.integers(low, high + 1))
            phase = int(rng.integers(0, period))
            locations.append(
                EventLocation(
                    cell=int(cell), rate_per_s=1.0 / period, period_s=period, phase_s=phase
                )
            )
    return tuple(locations)


def dps_upper_bound(spec: EventSpec, locations: tuple[EventLocation, ...]) -> float:
    """Long-run upper bound on detections per second: the sum of the event rates.

    No policy detects more events than occur, and events occur at most at these rates (a bound
    or a lifetime only removes events), so DPS converges to at most this value.
    """
    if spec.kind is EventKind.PERSON:
        return spec.person_event_prob
    return float(sum(loc.rate_per_s for loc in locations))


class EventField:
    """The pending events of one run and the processes that make them.

    Args:
        spec: the event specification.
        locations: the instance's locations (``draw_locations``).
        neighbours: (H*W, 4) int64 free 4-neighbours of each cell, packed first, -1 padded;
            needed by the person process only (None otherwise).
        free_cells: (n_free,) flat indices of free cells.
        rng: the run's random generator.
        ledger: where occurrences and detections are counted.
    """

    def __init__(
        self,
        spec: EventSpec,
        locations: tuple[EventLocation, ...],
        neighbours: np.ndarray | None,
        free_cells: np.ndarray,
        rng: np.random.Generator,
        ledger: MetricsLedger,
    ) -> None:
        self.spec = spec
        self.locations = locations
        self._neighbours = neighbours
        self._rng = rng
        self.ledger = ledger
        self._bound = spec.bound if spec.bound is not None else np.iinfo(np.int64).max
        self._pending: dict[int, deque[int]] = {}
        self._loc_cells = [loc.cell for loc in locations]
        self._loc_index = {cell: i for i, cell in enumerate(self._loc_cells)}
        self._loc_queues: list[deque[int]] = [deque() for _ in locations]
        self._pending.update(zip(self._loc_cells, self._loc_queues, strict=True))
        self._next_s = [self._first_candidate(i, 1) for i in range(len(locations))]
        self.person_cell = -1
        self.detection_listener: Callable[[int, int, int], None] | None = None
        """Called as ``listener(cell, occurred_s, seen_s)`` for each detection (recordings)."""
        if spec.kind is EventKind.PERSON:
            if neighbours is None:
                raise EventSpecError("person events need the map's neighbour table")
            self._n_neighbours = (neighbours >= 0).sum(axis=1)
            self.person_cell = int(rng.choice(free_cells))

    @property
    def pending_count(self) -> int:
        """Events that occurred and are neither detected nor vanished."""
        return sum(len(q) for q in self._pending.values())

    def pending_times(self, cell: int) -> list[int]:
        """Occurrence times of the events pending at ``cell``, oldest first."""
        return list(self._pending.get(cell, ()))

    def pending_cells(self) -> dict[int, int]:
        """Cell -> number of pending events there."""
        return {cell: len(q) for cell, q in self._pending.items() if q}

    def advance(self, robot_cells: np.ndarray, t0_s: int) -> list[int]:
        """Runs seconds ``t0_s + 1 .. t0_s + L``, the robot at ``robot_cells[k]`` at ``t0_s+k+1``.

        Args:
            robot_cells: (L,) cells the robot observes, one per second.
            t0_s: the time before the first of these seconds.

        Returns:
            The cell of each event detected (one entry per event).
        """
        if self.spec.kind is EventKind.PERSON:
            return self._advance_person(robot_cells, t0_s)
        return self._advance_locations(robot_cells, t0_s)

    # -- location processes -------------------------------------------------------------------

    def _first_candidate(self, i: int, t: int) -> int:
        """The first second ``>= t`` at which location ``i`` would produce an event.

        Periodic (``period_s > 0``): the next second on its schedule. Binomial:
        ``t - 1 + Geometric(p)``, a fresh draw; since Bernoulli trials are memoryless, redrawing
        from any second on gives the same process as one trial per second, while only the
        seconds that matter cost work.
        """
        loc = self.locations[i]
        if loc.period_s > 0:
            return t + (loc.phase_s - t) % loc.period_s
        return t - 1 + int(self._rng.geometric(loc.probability))

    def _advance_locations(self, robot_cells: np.ndarray, t0_s: int) -> list[int]:
        t_end = t0_s + int(robot_cells.size)
        # Location index -> seconds at which the robot observes that location's cell.
        visits: dict[int, list[int]] = {}
        cells = robot_cells.tolist()
        if not self._loc_index.keys().isdisjoint(cells):
            for k, cell in enumerate(cells):
                i = self._loc_index.get(cell)
                if i is not None:
                    visits.setdefault(i, []).append(t0_s + 1 + k)
        return self.advance_visits(visits, t_end)

    def advance_visits(self, visits: dict[int, list[int]], t_end_s: int) -> list[int]:
        """Runs the location processes up to ``t_end_s`` with the robot's sightings given.

        Args:
            visits: location index -> the seconds (ascending, ``<= t_end_s``, after the last
                call's ``t_end_s``) at which the robot observes that location.
            t_end_s: the last second to run.

        Returns:
            The cell of each event detected (one entry per event).
        """
        detected: list[int] = []
        for i, next_s in enumerate(self._next_s):
            if next_s <= t_end_s or i in visits:
                self._next_s[i] = self._run_location(i, visits.get(i, []), t_end_s, detected)
        return detected

    def _run_location(self, i: int, visits: list[int], t_end: int, detected: list[int]) -> int:
        """Occurrences and observations of location ``i`` up to ``t_end``; returns its next event.

        A full cell cannot take an event until the robot looks (or, with a lifetime, until its
        oldest event vanishes), so its next event is ``_BLOCKED`` until then.
        """
        queue = self._loc_queues[i]
        cell = self._loc_cells[i]
        lifetime = self.spec.lifetime_s
        t = self._next_s[i]
        for limit, observe in [*((v, True) for v in visits), (t_end, False)]:
            while t <= limit:
                if lifetime is not None:
                    self._expire(queue, t, cell)
                if len(queue) < self._bound:
                    queue.append(t)
                    self.ledger.occurred(t, cell)
                    t = self._first_candidate(i, t + 1)
                elif lifetime is not None and queue[0] + lifetime <= limit:
                    t = self._first_candidate(i, max(t + 1, math.ceil(queue[0] + lifetime)))
                elif lifetime is not None:
                    t = self._first_candidate(i, limit + 1)
                else:
                    t = _BLOCKED
            if observe:
                self._observe(cell, queue, limit, detected)
                if t == _BLOCKED:
                    t = self._first_candidate(i, limit + 1)
        if lifetime is not None:
            self._expire(queue, t_end, cell)
        return t

    # -- person process -----------------------------------------------------------------------

    def _advance_person(self, robot_cells: np.ndarray, t0_s: int) -> list[int]:
        """The person's steps over one decision's seconds (``robot_cells``), one per second or
        only at the first (``PersonStep.DECISION``)."""
        n_s = int(robot_cells.size)
        n_steps = min(n_s, 1) if self.spec.person_step is PersonStep.DECISION else n_s
        moves = self._rng.random(n_steps)
        leaves = self._rng.random(n_steps) < self.spec.person_event_prob
        stay = int(self.spec.person_may_stay)
        detected: list[int] = []
        cell = self.person_cell
        for k in range(n_s):
            t = t0_s + 1 + k
            if k < n_steps:
                n_choices = self._n_neighbours[cell] + stay
                choice = int(moves[k] * n_choices)
                if choice < self._n_neighbours[cell]:
                    cell = int(self._neighbours[cell, choice])
                if leaves[k]:
                    self._occur(self._pending.setdefault(cell, deque()), t, cell)
            robot = int(robot_cells[k])
            queue = self._pending.get(robot)
            if queue:
                self._observe(robot, queue, t, detected)
        self.person_cell = cell
        if self.spec.lifetime_s is not None:
            self._expire_all(t0_s + n_s)
        return detected

    # -- shared bookkeeping -------------------------------------------------------------------

    def _occur(self, queue: deque[int], t: int, cell: int) -> None:
        if self.spec.lifetime_s is not None:
            self._expire(queue, t, cell)
        if len(queue) < self._bound:
            queue.append(t)
            self.ledger.occurred(t, cell)

    def _observe(self, cell: int, queue: deque[int], t: int, detected: list[int]) -> None:
        if self.spec.lifetime_s is not None:
            self._expire(queue, t, cell)
        while queue:
            occurred = queue.popleft()
            self.ledger.detected(occurred, t, cell)
            detected.append(cell)
            if self.detection_listener is not None:
                self.detection_listener(cell, occurred, t)

    def _expire(self, queue: deque[int], t: int, cell: int) -> None:
        lifetime = self.spec.lifetime_s
        assert lifetime is not None
        while queue and queue[0] + lifetime <= t:
            occurred = queue.popleft()
            self.ledger.vanished(occurred, occurred + lifetime, cell)

    def _expire_all(self, t: int) -> None:
        for cell, queue in self._pending.items():
            if queue:
                self._expire(queue, t, cell)
