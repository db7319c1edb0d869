"""Person-like demonstrators (``--style person``): determinism, the quality knob, errors that depend
on the situation, the failure breakdown and the CLI."""

import json

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from demos.collect import collect, episode_seed, failure_cause, record_episode
from demos.collect import main as collect_main
from demos.scripted import (
    DEFAULT_PERSON_QUALITY,
    PersonPickAndPlaceDemonstrator,
    PersonPushDemonstrator,
    PersonQuality,
    make_demonstrator,
)

pytestmark = pytest.mark.mujoco


def _success(episodes) -> float:
    return float(episodes["next", "is_success"][:, -1].mean())


def test_collection_is_deterministic_per_seed():
    a, _, _ = collect("FetchPickAndPlace-v4", 3, quality=DEFAULT_PERSON_QUALITY, seed=5, style="person", progress=False)
    b, _, _ = collect("FetchPickAndPlace-v4", 3, quality=DEFAULT_PERSON_QUALITY, seed=5, style="person", progress=False)
    assert torch.equal(a["action"], b["action"]) and torch.equal(a["sim_state"], b["sim_state"])
    c, _, _ = collect("FetchPickAndPlace-v4", 2, quality=DEFAULT_PERSON_QUALITY, seed=6, style="person", progress=False)
    assert not torch.equal(c["action"], a["action"][:2])


# Success of the first 20 episodes of --seed 0, measured: quality 1.0 / 0.0: Push 0.95 / 0.35,
# PickAndPlace 1.00 / 0.10, Slide 0.50 / 0.10. Asserted: quality 1.0 beats 0.0 by at least 0.25 (5
# episodes of 20), well inside every measured gap but more than chance differences of 20 episodes.
@pytest.mark.parametrize("task", ["FetchPush-v4", "FetchPickAndPlace-v4", "FetchSlide-v4"])
def test_higher_quality_succeeds_more(task):
    rates = {
        q: _success(collect(task, 20, quality=PersonQuality(quality=q), seed=0, style="person", progress=False)[0])
        for q in (1.0, 0.0)
    }
    assert rates[1.0] >= rates[0.0] + 0.25, rates


def test_push_failures_follow_the_start_state_not_the_seed():
    """The same 30 start states played by two demonstrator seeds (their tremor differs): a person's
    failures come back on the same states. Measured: 8 and 9 failures, 7 shared (the scripted style's
    per-step noise: 9 and 10, 4 shared); asserted: at least 60 % of the first seed's failures shared
    (independent failures at this rate would share about 30 %)."""
    import gymnasium as gym

    from torchrl_demo.envs.fetch import register_fetch_envs

    register_fetch_envs()
    env = gym.make("FetchPush-v4")
    failed = []
    for demo_seed in (0, 1):
        demo = make_demonstrator("FetchPush-v4", seed=demo_seed, style="person")
        failed.append(
            np.array(
                [failure_cause("FetchPush-v4", record_episode(env, demo, episode_seed(0, i))[0]) is not None for i in range(30)]
            )
        )
    env.close()
    assert failed[0].sum() >= 4, failed[0]  # imperfect at the default quality
    assert (failed[0] & failed[1]).sum() >= 0.6 * failed[0].sum(), failed


def _pnp_obs(grip, block):
    """A PickAndPlace observation from positions only (velocities and rotations zero, fingers open)."""
    grip, block = np.asarray(grip, dtype=np.float64), np.asarray(block, dtype=np.float64)
    return np.concatenate(
        [grip, block, block - grip, [0.05, 0.05], np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(2)]
    )


def test_errors_are_functions_of_the_positions():
    home = [1.342, 0.749, 0.535]
    near, far = [1.40, 0.75, 0.425], [1.49, 0.64, 0.425]
    offsets = {}
    for seed in (0, 1):
        for name, block in (("near", near), ("far", far)):
            demo = PersonPickAndPlaceDemonstrator(DEFAULT_PERSON_QUALITY, seed=seed)
            demo.act(_pnp_obs(home, block), np.array([1.30, 0.80, 0.60]))
            offsets[seed, name] = demo.offset.copy()
    # the same block position: the same grasp offset, whatever the seed
    np.testing.assert_array_equal(offsets[0, "far"], offsets[1, "far"])
    # a far block is grasped farther off its centre, short of it along the line of sight
    assert np.linalg.norm(offsets[0, "far"][:2]) > 2 * np.linalg.norm(offsets[0, "near"][:2])
    sight = np.array(far[:2]) - home[:2]
    assert np.dot(offsets[0, "far"][:2], sight) < 0
    # far goals are seen beyond where they are, near ones where they are; quality 1 sees both right
    push = PersonPushDemonstrator(DEFAULT_PERSON_QUALITY)
    push.home = np.array([1.363, 0.749, 0.416])
    near_goal, far_goal = np.array([1.40, 0.76, 0.425]), np.array([1.50, 0.62, 0.425])
    np.testing.assert_array_equal(push.perceived_goal(near_goal), near_goal)
    shift = push.perceived_goal(far_goal)[:2] - far_goal[:2]
    assert np.linalg.norm(shift) > 0.03 and np.dot(shift, far_goal[:2] - push.home[:2]) > 0
    exact = PersonPushDemonstrator(PersonQuality(quality=1.0))
    exact.home = push.home
    np.testing.assert_array_equal(exact.perceived_goal(far_goal), far_goal)


def _episode(objects, goal, held=False, success=False):
    """A hand-built Push/PickAndPlace episode: object positions per step (the last is next/observation's)."""
    objects = np.asarray(objects, dtype=np.float32)
    obs = np.zeros((len(objects), 25), dtype=np.float32)
    obs[:, 3:6] = objects
    obs[:, 0:3] = objects if held else objects + [0.0, 0.0, 0.2]
    obs[:, 6:9] = obs[:, 3:6] - obs[:, 0:3]
    obs[:, 9:11] = 0.025
    n = len(objects) - 1
    return TensorDict(
        {
            "observation": torch.from_numpy(obs[:-1]),
            "desired_goal": torch.tensor([goal] * n),
            "next": {"observation": torch.from_numpy(obs[1:]), "is_success": torch.full((n,), float(success))},
        },
        batch_size=[n],
    )


def test_failure_causes_from_the_object_path():
    start, goal = [1.2, 0.75, 0.425], [1.4, 0.75, 0.425]
    path = lambda end: [start, start, end]  # noqa: E731
    assert failure_cause("FetchPush-v4", _episode(path([1.46, 0.75, 0.425]), goal)) == "overshoot"
    assert failure_cause("FetchPush-v4", _episode(path([1.30, 0.76, 0.425]), goal)) == "short"
    assert failure_cause("FetchPush-v4", _episode(path([1.38, 0.85, 0.425]), goal)) == "off line"
    assert failure_cause("FetchSlide-v4", _episode(path([1.21, 0.75, 0.425]), goal)) == "never moved"
    assert failure_cause("FetchSlide-v4", _episode(path([1.9, 0.75, 0.02]), goal)) == "fell off the table"
    assert failure_cause("FetchPush-v4", _episode(path([1.40, 0.75, 0.425]), goal, success=True)) is None
    assert failure_cause("FetchPickAndPlace-v4", _episode(path([1.3, 0.75, 0.425]), goal)) == "never grasped"
    held_still = [start] * 3 + [[1.34, 0.75, 0.425]] * 4
    assert failure_cause("FetchPickAndPlace-v4", _episode(held_still, goal, held=True)) == "held off the goal"


def test_cli_records_style_and_quality(tmp_path):
    out = tmp_path / "push_person"
    meta = collect_main(
        ["--task", "FetchPush-v4", "--style", "person", "--quality", "0.7", "--episodes", "2", "--out", str(out), "--no-progress"]
    )
    written = json.loads((out / "metadata.json").read_text())
    assert written["generator"]["style"] == "person" and written["generator"]["quality"]["quality"] == 0.7
    assert written["generator"]["name"] == "demos.scripted.PersonPushDemonstrator"
    assert written["generator"]["quality"] == PersonQuality(quality=0.7).to_dict()
    assert sum(meta["failures"].values()) == round(2 * (1 - meta["success_rate"]))
    scripted = collect_main(["--task", "FetchReach-v4", "--episodes", "1", "--out", str(tmp_path / "r"), "--no-progress"])
    assert scripted["generator"]["style"] == "scripted"


@pytest.mark.parametrize(
    "flags, message",
    [
        (["--task", "FetchPush-v4", "--style", "robot"], "invalid choice 'robot' for argument '--style'"),
        (["--task", "FetchReach-v4", "--style", "person"], "--style person: no person-like demonstrator for FetchReach-v4"),
        (["--task", "FetchPush-v4", "--style", "person", "--quality", "1.5"], "--quality must be a number in [0, 1]"),
        (["--task", "FetchPush-v4", "--style", "person", "--quality", "nan"], "--quality must be a number in [0, 1]"),
        (["--task", "FetchPush-v4", "--quality", "0.5"], "--quality: only with --style person"),
        (["--task", "FetchSlide-v4", "--style", "person", "--grasp-error", "0.01"], "--grasp-error: only for the FetchStack*"),
    ],
)
def test_cli_refuses_bad_style_and_quality(tmp_path, capsys, flags, message):
    with pytest.raises(SystemExit):
        collect_main([*flags, "--out", str(tmp_path / "x")])
    assert message in capsys.readouterr().err
    assert not (tmp_path / "x").exists()
