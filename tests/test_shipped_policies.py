"""The shipped DPS-max policies: they fit their worlds only, and beat ADT-greedy on DPS."""

import re

import pytest

from csweep_mj.agents import make_agent
from csweep_mj.agents.checkpoint import CheckpointMismatchError, load_policy
from csweep_mj.agents.curves import policy_curve
from csweep_mj.core.evaluation import evaluate
from csweep_mj.core.gridworld import make_gridworld
from csweep_mj.paths import POLICIES_DIR

SHIPPED = ["periodic", "binomial"]
POLICY_NAME = re.compile(
    r"(?P<events>[a-z]+)(?P<variant>(?:_decision)?(?:_life(?P<life>\d+))?)"
    r"_b(?P<bound>\d+|inf)_i(?P<instance>\d+)(?P<person>_with_person)?(?P<smdp>_smdp)?"
    r"(?:_team(?P<robots>\d+))?"
)
"""``<events>[_decision][_life<S>]_b<bound>_i<instance>[_with_person][_smdp][_team<N>]``: a person
step per decision, events that last S seconds, the person channel, the smdp-rate reward, a team
of N robots (with the team channel)."""


def assert_the_card_shows_the_curve(policy):
    """The card embeds ``<name>_curve.png``, which is there, and the curve ``csweep curve``
    reads has the policy's kept evaluation."""
    card = policy.with_suffix(".md").read_text()
    png = policy.with_name(f"{policy.stem}_curve.png")
    assert f"]({png.name})" in card and png.read_bytes()[:4] == b"\x89PNG"
    points, kept_step = policy_curve(policy)
    meta = load_policy(policy).metadata
    assert kept_step == meta.training_steps
    assert (kept_step, meta.eval_dps) in [(s, d) for s, d, _ in points]


@pytest.mark.parametrize("policy", sorted((POLICIES_DIR / "grid").glob("*.pt")), ids=str)
def test_every_shipped_policy_has_a_card_and_says_what_it_was_trained_for(policy):
    card = policy.with_suffix(".md").read_text()
    assert "csweep grid compare" in card
    name = POLICY_NAME.fullmatch(policy.stem)
    assert name is not None, f"{policy.name} does not follow POLICY_NAME"
    metadata = load_policy(policy).metadata
    details = metadata.world_details
    assert details["events"] == name["events"]
    assert str(details["bound"] if details["bound"] is not None else "inf") == name["bound"]
    assert details["instance"] == int(name["instance"])
    assert details["person_channel"] == (name["person"] is not None)
    assert details.get("lifetime_s") == (None if name["life"] is None else float(name["life"]))
    decision = "_decision" in name["variant"]
    assert details.get("person_step", "second") == ("decision" if decision else "second")
    assert metadata.reward_mode == ("smdp-rate" if name["smdp"] else "telescoping")
    robots = 1 if name["robots"] is None else int(name["robots"])
    assert details.get("robots", 1) == robots
    assert details.get("team_channel", False) == (robots > 1)
    assert_the_card_shows_the_curve(policy)
    # The card shows the command that trained the weights (shell line breaks and quotes aside):
    # `csweep grid train ...`, or the sweep whose task (``<events>_b<bound>_<reward>``) it was.
    shown = " ".join(card.replace("\\\n", " ").replace(".venv/bin/", "").replace("'", "").split())
    task = re.fullmatch(r"csweep sweep \(task (?P<task>[a-z0-9_-]+)\)", metadata.command)
    if task is None:
        assert metadata.command.startswith("csweep grid train") and metadata.command in shown
    else:
        bound = name["bound"]
        assert task["task"] == f"{name['events']}_b{bound}_{metadata.reward_mode}"
        sweep = f"csweep sweep --events {name['events']} --bounds {bound} --instances"
        assert sweep in shown and f"--reward {metadata.reward_mode}" in shown


@pytest.mark.parametrize("events", SHIPPED)
def test_shipped_policy_has_a_card_and_beats_adt_greedy_on_dps(events):
    policy = POLICIES_DIR / "grid" / f"{events}_b1_i0.pt"
    card = policy.with_suffix(".md").read_text()
    assert "csweep sweep" in card and "csweep grid compare" in card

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


HOUSE_POLICIES = {
    "empty_room_dependent": "empty_room_cubicle.xml",
    "empty_room_independent": "empty_room_fixed_sources.xml",
    "house_dependent": "house_default.xml",
    "house_independent": "house_fixed_sources.xml",
}


@pytest.mark.parametrize("name", sorted(HOUSE_POLICIES))
def test_every_house_policy_has_a_card_with_its_commands_and_fits_its_scene_only(name):
    from csweep_mj.agents.checkpoint import check_fits
    from csweep_mj.paths import SCENES_DIR
    from csweep_mj.sim.costmap import CostmapConfig
    from csweep_mj.sim.house_agents import PolicyHouse
    from csweep_mj.sim.house_data import read_data
    from csweep_mj.sim.house_env import HouseConfig, HouseWorld
    from csweep_mj.sim.scene import load_scene

    policy = POLICIES_DIR / "house" / f"{name}.pt"
    card = policy.with_suffix(".md").read_text()
    metadata = load_policy(policy).metadata
    in_model = "model" in metadata.world_details
    commands = ["csweep house train", "csweep house furniture"]
    commands += ["--world model"] if in_model else ["csweep house collect"]
    for command in commands:
        assert command in card, command
    shown = card.replace("\\\n", " ").replace(".venv/bin/", "").replace('"', "")
    shown = " ".join(shown.split())
    assert metadata.command.startswith("csweep house train") and metadata.command in shown
    assert metadata.world_details["scene"] == HOUSE_POLICIES[name]
    assert_the_card_shows_the_curve(policy)
    if in_model:
        trained = PolicyHouse.of(policy)
        house = HouseConfig(
            wheel_speed_noise=metadata.world_details["house"]["wheel_speed_noise"],
            wait_action=trained.wait_action,
            furniture_channel=trained.furniture_channel,
            costmap=CostmapConfig(resolution_m=trained.resolution_m),
        )
    else:
        # the data it was trained on is shipped beside it, and is the data the policy names
        data = read_data(POLICIES_DIR / "house" / "data" / f"{name}.npz")
        assert metadata.world_details["data"]["file"] == f"{name}.npz"
        house = data.house_config
    assert house.actuator_noise  # trained with noisy drives on
    moved = (-11.0, 4.0, -1.5) if name.startswith("house") else (0.5, -0.5, 1.0)
    scene = load_scene(SCENES_DIR / HOUSE_POLICIES[name], cubicle_pose=moved)
    check_fits(metadata, HouseWorld(scene, house))  # a moved cubicle fits
    other = "house_default.xml" if name.startswith("empty") else "empty_room_cubicle.xml"
    with pytest.raises(CheckpointMismatchError):
        check_fits(metadata, HouseWorld(load_scene(SCENES_DIR / other), house))


def test_the_demo_prints_the_table_and_writes_the_recordings_and_figure_4():
    import subprocess
    import sys

    from csweep_mj.paths import RECORDINGS_DIR

    done = subprocess.run(
        [sys.executable, "-m", "csweep_mj.cli", "demo", "--house-s", "20", "--workers", "2"],
        capture_output=True, text=True, check=True, timeout=600,
    )
    out = RECORDINGS_DIR / "demo"
    assert "| pose | seen | agent | DPS |" in done.stdout
    assert done.stdout.count("| dps-max |") == 3 and "| no | dps-max |" in done.stdout
    assert str(out / "figure4.png") in done.stdout
    assert len(list((out / "runs").glob("*.mcap"))) == 9
    assert (out / "figure4.png").stat().st_size > 0 and (out / "results.json").is_file()
