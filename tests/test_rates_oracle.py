"""The rates oracle: its expectations, checked against the event processes, and its runs."""

import itertools
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from csweep_mj.agents import make_agent
from csweep_mj.agents.rates_oracle import RatesOracleAgent
from csweep_mj.core.evaluation import evaluate
from csweep_mj.core.gridworld import GridWorldSpec


def oracle(events, bound, instance=0):
    world = GridWorldSpec(events=events, bound=bound, instance=instance).make()
    return world, RatesOracleAgent(world)


@settings(max_examples=30, deadline=None)
@given(u=st.integers(0, 120), bound=st.sampled_from([1, 2, 6, None]))
def test_binomial_expectation_is_the_capped_binomial_mean(u, bound):
    _, agent = oracle("binomial", bound)
    p = agent._sources[0].probability
    pmf = [1.0]  # the count's distribution after each second, by convolution
    for _ in range(u):
        pmf = [a * (1 - p) + b * p for a, b in itertools.zip_longest([*pmf, 0.0], [0.0, *pmf],
                                                                      fillvalue=0.0)]
    cap = len(pmf) if bound is None else bound
    exact = sum(min(k, cap) * q for k, q in enumerate(pmf))
    assert agent.expected_pending(0, np.array([float(u)]))[0] == pytest.approx(exact, abs=1e-9)


@settings(max_examples=30, deadline=None)
@given(u=st.integers(0, 200), start=st.integers(0, 60), bound=st.sampled_from([1, 3, None]))
def test_periodic_expectation_averages_the_count_over_every_phase(u, start, bound):
    _, agent = oracle("periodic", bound)
    period = agent._sources[0].period_s
    counts = [sum(1 for t in range(start + 1, start + u + 1) if t % period == phase)
              for phase in range(period)]  # events seen after ``u`` unseen seconds, per phase
    cap = np.inf if bound is None else bound
    exact = np.mean([min(c, cap) for c in counts])
    assert agent.expected_pending(0, np.array([float(u)]))[0] == pytest.approx(exact)


@pytest.mark.parametrize("events", ["periodic", "binomial"])
def test_the_oracle_beats_both_adt_greedy_readings_and_stays_under_the_rates(events):
    world = GridWorldSpec(events=events, bound=1, instance=2).make()
    dps = {name: evaluate(world, make_agent(name, world, seed=0), seed=1, steps_s=4000).dps
           for name in ("rates-oracle", "adt-greedy", "adt-greedy-total")}
    assert dps["rates-oracle"] > max(dps["adt-greedy"], dps["adt-greedy-total"])
    assert dps["rates-oracle"] <= world.dps_upper_bound * 1.05


@pytest.mark.parametrize("spec, fragment", [
    (GridWorldSpec(events="person", bound=1), "binomial or periodic"),
    (GridWorldSpec(events="binomial", bound=1, lifetime_s=10.0), "never vanish"),
])
def test_the_oracle_refuses_worlds_it_cannot_model(spec, fragment):
    with pytest.raises(ValueError, match=fragment):
        RatesOracleAgent(spec.make())


def test_the_oracle_is_made_by_name_and_imported_only_when_made():
    world = GridWorldSpec(events="binomial", bound=6).make()
    assert isinstance(make_agent(RatesOracleAgent.name, world, seed=0), RatesOracleAgent)
    check = ("import sys, csweep_mj.agents.trainer, csweep_mj.cli; "
             "print('scipy.stats' in sys.modules)")
    done = subprocess.run([sys.executable, "-c", check], capture_output=True, text=True,
                          check=True)
    assert done.stdout == "False\n"
