"""DPS-max policy files: round trip, metadata, refusal of worlds they do not fit, bad files."""

import dataclasses

import pytest
import torch

from csweep_mj.agents.checkpoint import (
    CheckpointError,
    CheckpointMismatchError,
    PolicyMetadata,
    check_fits,
    load_policy,
    network_to_dict,
    save_policy,
    world_identity,
)
from csweep_mj.agents.dps_max import DpsMaxAgent
from csweep_mj.agents.qnet import QNet
from csweep_mj.core.gridworld import GridWorldSpec, make_gridworld

MAP_8 = "########\n#......#\n#......#\n#..#...#\n#......#\n#......#\n#......#\n########\n"


def _metadata(world, net: QNet) -> PolicyMetadata:
    return PolicyMetadata(
        world=world_identity(world),
        network=network_to_dict(net.config),
        reward_mode="telescoping",
        training_steps=40_000,
        eval_dps=0.0712,
        rho=0.0654,
        package_version="0.1.0",
        command="csweep grid train --events periodic --bound 1 --instance 0",
        world_details={"events": "periodic", "bound": 1, "instance": 0, "map": "house20.txt"},
    )


def _saved(tmp_path, world=None):
    world = world if world is not None else make_gridworld("periodic", 1, 0)
    net = QNet(world.grid_shape, world.observation_space.shape[0], seeds=(7,))
    path = tmp_path / "policy.pt"
    save_policy(path, net.params[0], _metadata(world, net))
    return path, net, world


def test_policy_round_trips_weights_and_metadata(tmp_path):
    path, net, world = _saved(tmp_path)
    policy = load_policy(path)
    assert policy.metadata == _metadata(world, net)
    assert torch.equal(policy.params, net.params[0].detach())
    obs = torch.rand(1, 5, 3, 20, 20)
    with torch.no_grad():
        torch.testing.assert_close(policy.network()(obs), net(obs), rtol=0, atol=0)
    assert [p.name for p in tmp_path.iterdir()] == ["policy.pt"]  # no temporary file left
    plain = tmp_path / "plain"
    plain.write_bytes(b"")
    assert path.stat().st_mode == plain.stat().st_mode  # the usual permissions


def test_metadata_names_the_world_and_the_run(tmp_path):
    path, _, world = _saved(tmp_path)
    meta = load_policy(path).metadata
    assert meta.world.world_kind == "grid"
    assert meta.world.map_sha256 == world.grid_map.sha256
    assert meta.world.grid_shape == (20, 20)
    assert meta.world.channels == 3
    assert meta.world.alpha_per_s == 0.05
    assert meta.reward_mode == "telescoping"
    assert meta.training_steps == 40_000 and meta.eval_dps == 0.0712
    assert meta.command.startswith("csweep grid train")
    assert meta.package_version == "0.1.0"


def test_policy_fits_the_world_it_was_trained_in(tmp_path):
    path, _, world = _saved(tmp_path)
    check_fits(load_policy(path).metadata, make_gridworld("periodic", 1, 3))  # other events: fine
    agent = DpsMaxAgent.from_policy(world, load_policy(path))
    obs, info = world.reset(seed=0)
    assert info["action_mask"][agent.act(obs, info)]


@pytest.mark.parametrize(
    ("other", "message"),
    [
        ({"person": True}, "4 observation channels, trained with 3"),
        ({"alpha": 0.02}, "alpha 0.02/s, trained with 0.05/s"),
        ({"map": MAP_8}, "grid 8x8, trained on 20x20"),
    ],
)
def test_policy_refuses_a_world_it_does_not_fit(tmp_path, other, message):
    path, _, _ = _saved(tmp_path)
    map_path = None
    if "map" in other:
        map_path = tmp_path / "other.txt"
        map_path.write_text(other["map"])
    world = make_gridworld(
        "person" if other.get("person") else "periodic",
        1,
        0,
        alpha_per_s=other.get("alpha", 0.05),
        person_channel=other.get("person", False),
        map_path=map_path,
    )
    with pytest.raises(CheckpointMismatchError, match=message):
        check_fits(load_policy(path).metadata, world)
    with pytest.raises(CheckpointMismatchError):
        DpsMaxAgent.from_policy(world, load_policy(path))


def test_policy_refuses_another_map_of_the_same_shape(tmp_path):
    small = tmp_path / "small.txt"
    small.write_text(MAP_8)
    path, _, _ = _saved(tmp_path, GridWorldSpec(map_path=str(small)).make())
    moved = tmp_path / "moved.txt"
    moved.write_text(MAP_8.replace("#..#...#", "#...#..#"))
    with pytest.raises(CheckpointMismatchError, match=r"map \w+, trained on map"):
        check_fits(load_policy(path).metadata, GridWorldSpec(map_path=str(moved)).make())


def test_world_without_identity_is_refused():
    class Anonymous:
        grid_shape = (20, 20)

    with pytest.raises(CheckpointMismatchError, match="cannot tell"):
        world_identity(Anonymous())


def test_unreadable_or_foreign_files_are_clear_errors(tmp_path):
    with pytest.raises(CheckpointError, match="does not exist"):
        load_policy(tmp_path / "missing.pt")
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="cannot be read"):
        load_policy(garbage)
    foreign = tmp_path / "foreign.pt"
    torch.save({"state_dict": {}}, foreign)
    with pytest.raises(CheckpointError, match="not a DPS-max policy"):
        load_policy(foreign)


def test_future_format_version_and_broken_metadata_are_refused(tmp_path):
    path, _, _ = _saved(tmp_path)
    record = torch.load(path, weights_only=True)
    torch.save({**record, "format_version": 99}, path)
    with pytest.raises(CheckpointError, match="version 99"):
        load_policy(path)
    torch.save({**record, "metadata": "{}"}, path)
    with pytest.raises(CheckpointError, match="malformed"):
        load_policy(path)


def test_weights_that_do_not_fit_their_layers_are_refused(tmp_path):
    path, _, _ = _saved(tmp_path)
    policy = load_policy(path)
    short = dataclasses.replace(policy, params=policy.params[:-1])
    with pytest.raises(CheckpointError, match="parameters"):
        short.network()
