"""The shipped DPS-max policies: they fit their worlds only, and beat ADT-greedy on DPS."""

import re

import pytest

from csweep_mj.agents import make_agent
from csweep_mj.agents.checkpoint import CheckpointMismatchError, load_policy
from csweep_mj.core.evaluation import evaluate
from csweep_mj.core.gridworld import make_gridworld
from csweep_mj.paths import POLICIES_DIR

SHIPPED = ["periodic", "binomial"]
POLICY_NAME = re.compile(
    r"(?P<events>[a-z]+)_b(?P<bound>\d+|inf)_i(?P<instance>\d+)(?P<person>_with_person)?"
)


@pytest.mark.parametrize("policy", sorted((POLICIES_DIR / "grid").glob("*.pt")), ids=str)
def test_every_shipped_policy_has_a_card_and_says_what_it_was_trained_for(policy):
    card = policy.with_suffix(".md").read_text()
    assert "csweep grid train" in card and "csweep grid compare" in card
    name = POLICY_NAME.fullmatch(policy.stem)
    assert name is not None, f"{policy.name} does not follow <events>_b<bound>_i<instance>"
    metadata = load_policy(policy).metadata
    details = metadata.world_details
    assert details["events"] == name["events"]
    assert str(details["bound"] if details["bound"] is not None else "inf") == name["bound"]
    assert details["instance"] == int(name["instance"])
    assert details["person_channel"] == (name["person"] is not None)
    # The card shows the command that trained the weights (shell line breaks and quotes aside).
    shown = " ".join(card.replace("\\\n", " ").replace(".venv/bin/", "").replace("'", "").split())
    assert metadata.command.startswith("csweep grid train") and metadata.command in shown


@pytest.mark.parametrize("events", SHIPPED)
def test_shipped_policy_has_a_card_and_beats_adt_greedy_on_dps(events):
    policy = POLICIES_DIR / "grid" / f"{events}_b1_i0.pt"
    card = policy.with_suffix(".md").read_text()
    assert "csweep grid train" in card and "csweep grid compare" in card

    def measure(name, path=None):
        world = make_gridworld(events, 1, 0)
        agent = make_agent(name, world, seed=7, policy=path)
        return evaluate(world, agent, seed=7, steps_s=10_000, warmup_s=2_000)

    learned, greedy = measure("dps-max", policy), measure("adt-greedy")
    assert learned.dps > greedy.dps
    assert learned.dps <= learned.dps_upper_bound


def test_shipped_policy_refuses_a_world_with_other_channels():
    policy = POLICIES_DIR / "grid" / "periodic_b1_i0.pt"
    world = make_gridworld("person", 1, 0, person_channel=True)
    with pytest.raises(CheckpointMismatchError, match="channels"):
        make_agent("dps-max", world, seed=0, policy=policy)
