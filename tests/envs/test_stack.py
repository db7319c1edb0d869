"""The N-block stacking envs (``envs.stack``), their torch reward and their observation layout."""

import functools
import os
import pickle
import subprocess
import sys
import warnings

import numpy as np
import pytest
import torch

pytestmark = pytest.mark.mujoco

gym = pytest.importorskip("gymnasium")
mujoco = pytest.importorskip("mujoco")
import envs  # noqa: E402  (registers FetchStack*)
from envs.stack import BlockPlacementError, FetchStackEnv, sample_block_xy  # noqa: E402
from torchrl_demo.envs import (  # noqa: E402
    STACK_BLOCK_DIM,
    STACK_GRIPPER_DIM,
    STACK_TASKS,
    StackReward,
    parse_stack_task,
    split_stack_goal,
    split_stack_observation,
    stack_block_offset,
    stack_n_blocks,
    stack_obs_dim,
    stack_task_id,
)
from torchrl_demo.envs.sim_state import get_sim_state, set_sim_state  # noqa: E402
from torchrl_demo.envs.stack_layout import BLOCK_POS, BLOCK_REL_POS, BLOCK_ROT, GRIP_POS, GRIPPER_STATE  # noqa: E402


@functools.lru_cache(maxsize=None)
def _env(n: int, kind: str = "sparse"):
    """One cached gymnasium env per (N, reward type): construction compiles the model (~0.2 s)."""
    return gym.make(stack_task_id(n, kind))


def _site(u, name):
    return u.data.site_xpos[mujoco.mj_name2id(u.model, mujoco.mjtObj.mjOBJ_SITE, name)].copy()


# ---- registration, horizon --------------------------------------------------------------------


def test_registration_ids_kwargs_and_horizons():
    registered = sorted(k for k in gym.registry if k.startswith("FetchStack"))
    assert registered == sorted(STACK_TASKS) and len(STACK_TASKS) == 12
    for task in STACK_TASKS:
        n, kind = parse_stack_task(task)
        spec = gym.spec(task)
        assert spec.entry_point == "envs.stack:FetchStackEnv"
        assert spec.kwargs == {"n_blocks": n, "reward_type": kind}
        assert spec.max_episode_steps == (50 if n == 1 else 50 * (n - 1))
        assert task == (f"FetchStack{n}-v0" if kind == "sparse" else f"FetchStack{n}Step-v0")
    envs.register_stack_envs()  # idempotent: no re-registration, no warning about overriding
    assert sorted(k for k in gym.registry if k.startswith("FetchStack")) == registered


@pytest.mark.parametrize("n", [1, 3])
def test_episode_is_truncated_at_the_horizon(n):
    env = _env(n)
    env.reset(seed=0)
    horizon = 50 * max(n - 1, 1)
    for t in range(1, horizon + 1):
        _, _, terminated, truncated, _ = env.step(np.zeros(4, dtype=np.float32))
        assert not terminated
        assert truncated == (t == horizon), t


# ---- observation layout -----------------------------------------------------------------------


@pytest.mark.parametrize("n", [1, 4])
def test_observation_layout_against_the_simulator(n):
    env = _env(n)
    u = env.unwrapped
    obs, _ = env.reset(seed=3)
    action = np.array([1.0, -0.5, 0.3, 0.0], dtype=np.float32)  # up and away: the blocks stay at rest
    for _ in range(4):
        prev = obs["observation"]
        obs, *_ = env.step(action)
    assert obs["observation"].shape == (stack_obs_dim(n),) == (10 + 15 * n,)
    assert obs["achieved_goal"].shape == obs["desired_goal"].shape == (3 * n,)
    gripper, blocks = split_stack_observation(obs["observation"], n)
    assert gripper.shape == (STACK_GRIPPER_DIM,) and blocks.shape == (n, STACK_BLOCK_DIM)
    d = u.data
    grip = _site(u, "robot0:grip")
    np.testing.assert_array_equal(gripper[GRIP_POS], grip)
    fingers = [d.joint(f"robot0:{s}_gripper_finger_joint").qpos[0] for s in ("r", "l")]
    np.testing.assert_allclose(sorted(gripper[GRIPPER_STATE]), sorted(fingers))
    # grip_velp is a velocity times dt: it points where the gripper went during the step
    moved = obs["observation"][GRIP_POS] - prev[GRIP_POS]
    grip_velp = gripper[3:6]
    assert moved @ grip_velp / np.linalg.norm(moved) / np.linalg.norm(grip_velp) > 0.99
    assert 0.5 < np.linalg.norm(grip_velp) / np.linalg.norm(moved) < 1.0  # Fetch's stale-kinematics velocity
    for k, name in enumerate("ABCDEF"[:n]):
        pos = _site(u, f"block_{name}")
        slot = blocks[k]
        assert stack_block_offset(k, n) == 10 + 15 * k
        np.testing.assert_array_equal(obs["observation"][10 + 15 * k : 13 + 15 * k], pos)
        np.testing.assert_array_equal(slot[BLOCK_POS], pos)
        np.testing.assert_array_equal(obs["achieved_goal"][3 * k : 3 * k + 3], pos)
        np.testing.assert_allclose(slot[BLOCK_REL_POS], pos - grip, atol=1e-15)
        xmat = d.site(f"block_{name}").xmat.reshape(3, 3)
        quat, rmat = np.zeros(4), np.zeros(9)
        mujoco.mju_euler2Quat(quat, slot[BLOCK_ROT], "XYZ")
        mujoco.mju_quat2Mat(rmat, quat)
        np.testing.assert_allclose(rmat.reshape(3, 3), xmat, atol=1e-9)
        # a block at rest: its velocity relative to the gripper is minus the gripper's, no spin
        np.testing.assert_allclose(slot[6:9], -grip_velp, atol=1e-5)
        np.testing.assert_allclose(slot[9:12], 0.0, atol=1e-5)


def test_one_block_observation_is_pick_and_place_regrouped():
    """Stack1 and FetchPickAndPlace in the same simulator state: the same numbers, regrouped."""
    import gymnasium_robotics

    gym.register_envs(gymnasium_robotics)
    stack, pp = _env(1), gym.make("FetchPickAndPlace-v4")
    stack.reset(seed=1)
    pp.reset(seed=1)
    rng = np.random.default_rng(1)
    for _ in range(8):
        obs, *_ = stack.step(rng.uniform(-1, 1, 4).astype(np.float32))
    su, pu = stack.unwrapped, pp.unwrapped
    assert (su.model.nq, su.model.nv) == (pu.model.nq, pu.model.nv)
    state = get_sim_state(su)
    mujoco.mj_setState(pu.model, pu.data, state, mujoco.mjtState.mjSTATE_INTEGRATION)
    mujoco.mj_forward(pu.model, pu.data)
    mujoco.mj_forward(su.model, su.data)  # both with fresh kinematics (after mj_step they lag a substep)
    obs = su._get_obs()
    ref = pu._get_obs()["observation"]
    # Fetch: grip_pos 0:3, pos 3:6, rel 6:9, gripper_state 9:11, rot 11:14, velp 14:17, velr 17:20,
    # grip_velp 20:23, gripper_vel 23:25
    regrouped = np.concatenate([ref[0:3], ref[20:23], ref[9:11], ref[23:25], ref[3:6], ref[11:14], ref[14:17],
                                ref[17:20], ref[6:9]])  # fmt: skip
    np.testing.assert_allclose(obs["observation"], regrouped, rtol=0, atol=1e-12)
    pp.close()


def test_blocks_have_the_pick_and_place_object_physics():
    import gymnasium_robotics

    gym.register_envs(gymnasium_robotics)
    ref = gym.make("FetchPickAndPlace-v4").unwrapped.model
    m = _env(6).unwrapped.model
    obj_geom, obj_body, obj_joint = ref.geom("object0"), ref.body("object0"), ref.joint("object0:joint")
    for x in "ABCDEF":
        g, b, j = m.geom(f"block_{x}"), m.body(f"block_{x}"), m.joint(f"block_{x}:joint")
        for field in ("size", "type", "condim", "friction", "solref", "solimp", "solmix", "margin", "gap", "priority",
                      "contype", "conaffinity", "matid"):  # fmt: skip
            np.testing.assert_array_equal(getattr(g, field), getattr(obj_geom, field), err_msg=f"{x} {field}")
        np.testing.assert_array_equal(b.mass, obj_body.mass)
        np.testing.assert_allclose(b.inertia, obj_body.inertia, rtol=1e-12)
        np.testing.assert_array_equal(j.type, obj_joint.type)
        dof, ref_dof = j.dofadr[0], obj_joint.dofadr[0]
        np.testing.assert_array_equal(m.dof_damping[dof : dof + 6], ref.dof_damping[ref_dof : ref_dof + 6])
        np.testing.assert_allclose(g.size, 0.025)  # a 5 cm cube
    # the goal markers are sites (they never collide): one per block, in the block's colour
    for k, x in enumerate("ABCDEF"):
        assert m.site(f"target_{x}").bodyid[0] == 0
        np.testing.assert_allclose(m.site_rgba[m.site(f"target_{x}").id, :3], m.geom_rgba[m.geom(f"block_{x}").id, :3])
    xml = _env(2).unwrapped.model_xml()
    assert 'name="block_B:joint"' in xml and 'name="target_B"' in xml and "block_C" not in xml


def test_env_pickles_by_its_arguments():
    u = FetchStackEnv(n_blocks=3, reward_type="step", min_block_distance=0.12)
    v = pickle.loads(pickle.dumps(u))
    assert (v.n_blocks, v.reward_type, v.min_block_distance) == (3, "step", 0.12)
    a, _ = u.reset(seed=2)
    b, _ = v.reset(seed=2)
    np.testing.assert_array_equal(a["observation"], b["observation"])


def test_split_helpers_torch_numpy_and_errors():
    obs = torch.arange(2 * 3 * stack_obs_dim(3), dtype=torch.float32).reshape(2, 3, -1)
    gripper, blocks = split_stack_observation(obs, 3)
    assert gripper.shape == (2, 3, 10) and blocks.shape == (2, 3, 3, 15)
    assert torch.equal(blocks[..., 2, 0], obs[..., 10 + 30])
    g_np, b_np = split_stack_observation(obs.numpy(), 3)
    np.testing.assert_array_equal(b_np, blocks.numpy())
    assert split_stack_goal(torch.zeros(5, 12), 4).shape == (5, 4, 3)
    assert [stack_n_blocks(stack_obs_dim(n)) for n in range(1, 7)] == list(range(1, 7))
    with pytest.raises(ValueError, match="55 entries, got last dim 40"):
        split_stack_observation(torch.zeros(40), 3)
    with pytest.raises(ValueError, match="9 entries, got last dim 6"):
        split_stack_goal(torch.zeros(6), 3)
    with pytest.raises(ValueError, match="41 entries is not a stacking observation"):
        stack_n_blocks(41)
    with pytest.raises(ValueError, match="n_blocks must be an int in 1..6, got 7"):
        stack_obs_dim(7)
    with pytest.raises(ValueError, match="FetchStack9-v0"):
        parse_stack_task("FetchStack9-v0")


# ---- starts and goals -------------------------------------------------------------------------


def test_goal_is_a_tower_on_block_a_start():
    env = _env(4)
    u = env.unwrapped
    for seed in range(5):
        obs, _ = env.reset(seed=seed)
        ag = obs["achieved_goal"].reshape(4, 3)
        g = obs["desired_goal"].reshape(4, 3)
        np.testing.assert_array_equal(g[0], ag[0])  # g_A = x_A(0)
        for k in range(1, 4):
            np.testing.assert_allclose(g[k], g[k - 1] + [0.0, 0.0, 0.05], rtol=0, atol=1e-12)
        # blocks rest on the table: centre half a block above the table top
        table = u.model.geom(u.model.body("table0").geomadr[0])
        top = u.model.body("table0").pos[2] + table.size[2]
        np.testing.assert_allclose(ag[:, 2], top + 0.025, atol=2e-4)


def test_reset_reports_success_of_the_start():
    _, info = _env(1).reset(seed=0)
    assert info["is_success"] == 1.0  # one block: the tower is block A where it starts
    _, info = _env(3).reset(seed=0)
    assert info["is_success"] == 0.0
    from torchrl_demo.envs import make_fetch_env

    env = make_fetch_env("FetchStack1-v0", num_envs=2, seed=0)
    assert env.reset()["is_success"].tolist() == [1.0, 1.0]
    env.close()


def test_starts_never_overlap_or_touch_over_many_resets():
    env = _env(6)
    u = env.unwrapped
    m, d = u.model, u.data
    block_geoms = {m.geom(f"block_{x}").id for x in "ABCDEF"}
    center = u.initial_gripper_xpos[:2]
    layouts = []
    for seed in range(200):
        obs, _ = env.reset(seed=seed)
        xy = obs["achieved_goal"].reshape(6, 3)[:, :2]
        dist = np.linalg.norm(xy[:, None] - xy[None], axis=-1)[np.triu_indices(6, 1)]
        assert dist.min() >= 0.1  # > 5 cm * sqrt(2): never touching, whatever the yaw
        assert np.abs(xy - center).max() <= 0.15
        assert np.linalg.norm(xy - center, axis=-1).min() >= 0.1
        contacts = {(d.contact.geom1[i], d.contact.geom2[i]) for i in range(d.ncon)}
        assert not [c for c in contacts if c[0] in block_geoms and c[1] in block_geoms]
        layouts.append(xy)
    layouts = np.stack(layouts)
    assert len(np.unique(layouts.round(6), axis=0)) == 200
    # the starts fill the range (not a few fixed spots): every quadrant around the gripper is used
    rel = (layouts - center).reshape(-1, 2)
    assert {(a, b) for a, b in (rel > 0).tolist()} == {(0, 0), (0, 1), (1, 0), (1, 1)}
    a, _ = env.reset(seed=7)
    b, _ = env.reset(seed=7)
    np.testing.assert_array_equal(a["observation"], b["observation"])


def test_placement_is_bounded_with_a_clear_error():
    rng = np.random.default_rng(0)
    with pytest.raises(BlockPlacementError, match=r"6 blocks with centres >= 0.3 m apart .* in 500 draws"):
        sample_block_xy(rng, 6, np.zeros(2), obj_range=0.15, min_block_distance=0.3, min_gripper_distance=0.1,
                        max_draws=500)  # fmt: skip
    with pytest.raises(BlockPlacementError, match="lower min_block_distance"):
        FetchStackEnv(n_blocks=6, min_block_distance=0.25)  # impossible: fails at construction


def test_bad_arguments_are_clear_errors():
    with pytest.raises(ValueError, match="n_blocks must be an int in 1..6, got 7"):
        FetchStackEnv(n_blocks=7)
    with pytest.raises(ValueError, match="n_blocks must be an int in 1..6, got 0"):
        FetchStackEnv(n_blocks=0)
    with pytest.raises(ValueError, match="reward_type must be one of"):
        FetchStackEnv(n_blocks=2, reward_type="dense")
    with pytest.raises(gym.error.Error, match="FetchStack7"):
        gym.make("FetchStack7-v0")
    u = _env(3).unwrapped
    with pytest.raises(ValueError, match=r"shape \[\.\.\., 9\], got \(6,\) and \(6,\)"):
        u.compute_reward(np.zeros(6), np.zeros(6), {})
    with pytest.raises(ValueError, match=r"got \(4, 9\) and \(9,\)"):
        u.compute_reward(np.zeros((4, 9)), np.zeros(9), {})


# ---- rewards ----------------------------------------------------------------------------------


def _hand_built(n: int):
    """(name, achieved, desired, blocks within) for a tower at an arbitrary table spot."""
    rng = np.random.default_rng(n)
    g = (np.array([1.3, 0.7, 0.425]) + np.array([[0.0, 0.0, 0.05 * k] for k in range(n)])).reshape(-1)
    cases = [("complete", g.copy(), n)]
    for off, inside in [(0.049, True), (0.051, False)]:
        for k in sorted({0, n - 1}):  # the base block and the top block
            u = rng.normal(size=3)
            ag = g.copy()
            ag[3 * k : 3 * k + 3] += off * u / np.linalg.norm(u)
            cases.append((f"block {k} off by {off}", ag, n if inside else n - 1))
    if n >= 3:  # swapping two blocks 10 cm apart puts both 10 cm from their goals
        ag = g.copy().reshape(n, 3)
        ag[[0, 2]] = ag[[2, 0]]
        cases.append(("A and C swapped", ag.reshape(-1), n - 2))
    if n >= 5:
        ag = g.copy().reshape(n, 3)
        ag[[1, 4]] = ag[[4, 1]]
        cases.append(("B and E swapped", ag.reshape(-1), n - 2))
    ag = g.copy().reshape(n, 3)
    ag[:, 2] = 0.425  # every block left on the table next to nothing: only A is home
    ag[:, 0] += 0.1 * np.arange(n)
    cases.append(("none stacked", ag.reshape(-1), 1))
    return [(name, ag, g, within) for name, ag, within in cases]


@pytest.mark.parametrize("kind", ["sparse", "step"])
@pytest.mark.parametrize("n", [2, 3, 6])
def test_rewards_on_hand_built_configurations(n, kind):
    u = _env(n, kind).unwrapped
    fn = StackReward(n, 0.05, kind)
    cases = _hand_built(n)
    for name, ag, g, within in cases:
        expected = float(within == n) if kind == "sparse" else within - 1.0
        assert u.compute_reward(ag, g, {}) == expected, name
        assert fn(torch.as_tensor(ag), torch.as_tensor(g)).item() == expected, name
        assert u._is_success(ag, g) == float(within == n), name
        assert fn.success(torch.as_tensor(ag), torch.as_tensor(g)).item() == float(within == n), name
    # the same, batched [2, C, 3N]
    ag = np.stack([np.stack([c[1] for c in cases])] * 2)
    g = np.stack([np.stack([c[2] for c in cases])] * 2)
    env_r = u.compute_reward(ag, g, None)
    assert env_r.shape == (2, len(cases)) and env_r.dtype == np.float32
    np.testing.assert_array_equal(fn(torch.as_tensor(ag), torch.as_tensor(g)).numpy(), env_r)
    lo, hi = fn.reward_range
    assert (lo, hi) == ((0.0, 1.0) if kind == "sparse" else (-1.0, n - 1.0)) == u.reward_range
    assert env_r.min() >= lo and env_r.max() == hi


@pytest.mark.parametrize("kind", ["sparse", "step"])
@pytest.mark.parametrize("n", [1, 2, 4, 6])
def test_torch_reward_equals_compute_reward_on_random_batches(n, kind):
    u = _env(n, kind).unwrapped
    fn = pickle.loads(pickle.dumps(StackReward(n, 0.05, kind)))
    rng = np.random.default_rng(10 * n)
    for shape in [(2000,), (7, 11)]:
        g = rng.uniform(0.3, 1.5, size=shape + (3 * n,))
        # per block a noise scale from 5 mm to 6 cm, so that every reward value occurs
        scale = np.repeat(rng.uniform(0.005, 0.06, size=shape + (n,)), 3, axis=-1)
        ag = g + rng.normal(size=g.shape) * scale
        expected = u.compute_reward(ag, g, {})
        for dtype in (torch.float64, torch.float32):
            got = fn(torch.as_tensor(ag, dtype=dtype), torch.as_tensor(g, dtype=dtype))
            assert got.shape == expected.shape and got.dtype == torch.float32
            if dtype == torch.float64:
                np.testing.assert_array_equal(got.numpy(), expected)
            else:  # float32 goals (what the buffers store) change a reward only at the threshold itself
                assert (got.numpy() != expected).mean() < 1e-3
        np.testing.assert_array_equal(fn.success(torch.as_tensor(ag), torch.as_tensor(g)).numpy(),
                                      u._is_success(ag, g))  # fmt: skip
        if len(shape) == 1:
            values = set(np.unique(expected).tolist())
            assert values == ({0.0, 1.0} if kind == "sparse" else set(np.arange(-1.0, n)))


def test_stack_reward_validates():
    assert repr(StackReward(3, kind="step")) == "StackReward(n_blocks=3, threshold=0.05, kind='step')"
    with pytest.raises(ValueError, match="n_blocks must be an int in 1..6, got 7"):
        StackReward(7)
    with pytest.raises(ValueError, match="threshold must be > 0"):
        StackReward(2, threshold=0.0)
    with pytest.raises(ValueError, match="kind must be one of"):
        StackReward(2, kind="dense")
    with pytest.raises(ValueError, match=r"\[\.\.\., 6\], got \(4, 9\) and \(4, 9\)"):
        StackReward(2)(torch.zeros(4, 9), torch.zeros(4, 9))
    with pytest.raises(ValueError, match=r"got \(4, 6\) and \(6,\)"):
        StackReward(2)(torch.zeros(4, 6), torch.zeros(6))


def test_step_reward_and_success_in_an_episode():
    """The env's reward and is_success are what the block positions say, step after step."""
    env = _env(2, "step")
    obs, _ = env.reset(seed=0)
    fn = StackReward(2, kind="step")
    rng = np.random.default_rng(0)
    for _ in range(20):
        obs, r, _, _, info = env.step(rng.uniform(-1, 1, 4).astype(np.float32))
        d = np.linalg.norm((obs["achieved_goal"] - obs["desired_goal"]).reshape(2, 3), axis=-1)
        ag, g = torch.as_tensor(obs["achieved_goal"]), torch.as_tensor(obs["desired_goal"])
        assert r == (d < 0.05).sum() - 1 == fn(ag, g)
        assert info["is_success"] == float((d < 0.05).all())


# ---- exact restore ----------------------------------------------------------------------------


def test_exact_restore_reproduces_observations_bit_for_bit():
    env = _env(3)
    u = env.unwrapped
    env.reset(seed=5)
    rng = np.random.default_rng(5)
    for _ in range(10):
        env.step(rng.uniform(-1, 1, 4).astype(np.float32))
    state, goal = get_sim_state(u), u.goal.copy()
    actions = rng.uniform(-1, 1, (30, 4)).astype(np.float32)
    recorded = [env.step(a) for a in actions]
    env.reset(seed=99)  # somewhere else entirely, other goal
    obs = set_sim_state(u, state, goal)
    np.testing.assert_array_equal(obs["desired_goal"], goal)
    for a, (ref, r_ref, *_, info_ref) in zip(actions, recorded):
        o, r, *_, info = env.step(a)
        for key in ref:
            np.testing.assert_array_equal(o[key], ref[key])
        assert r == r_ref and info["is_success"] == info_ref["is_success"]
    assert np.abs(recorded[-1][0]["observation"] - recorded[0][0]["observation"]).max() > 1e-3  # it moved


def test_corrupt_states_are_rejected_before_mujoco():
    env = _env(3)
    u = env.unwrapped
    env.reset(seed=0)
    env.step(np.ones(4, dtype=np.float32))
    state, goal = get_sim_state(u), u.goal.copy()
    before = get_sim_state(u)
    bad_nan, bad_inf = state.copy(), state.copy()
    bad_nan[5] = np.nan
    bad_inf[-1] = np.inf
    with pytest.raises(ValueError, match=r"state has non-finite entries at indices \[5\]"):
        set_sim_state(u, bad_nan, goal)
    with pytest.raises(ValueError, match="state has non-finite entries"):
        set_sim_state(u, bad_inf, goal)
    shapes = rf"state must have shape \({state.size},\) for this model, got \({state.size - 1},\)"
    with pytest.raises(ValueError, match=shapes):
        set_sim_state(u, state[:-1], goal)
    with pytest.raises(ValueError, match=r"goal must have shape \(9,\), got \(6,\)"):
        set_sim_state(u, state, goal[:6])
    g = goal.copy()
    g[0] = np.nan
    with pytest.raises(ValueError, match="goal has non-finite entries at indices"):
        set_sim_state(u, state, g)
    # a state of another block count (same scene, 2 blocks) is the wrong length
    other = _env(2).unwrapped
    _env(2).reset(seed=0)
    with pytest.raises(ValueError, match="state must have shape"):
        set_sim_state(u, get_sim_state(other), goal)
    np.testing.assert_array_equal(get_sim_state(u), before)  # nothing reached the simulator
    np.testing.assert_array_equal(u.goal, goal)


# ---- checker and rendering --------------------------------------------------------------------


@pytest.mark.parametrize("task", ["FetchStack2-v0", "FetchStack3Step-v0"])
def test_gymnasium_env_checker_passes(task):
    from gymnasium.utils.env_checker import check_env

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        # its render check also tries "human", which needs a display: rgb_array is checked in test_rendering
        check_env(gym.make(task).unwrapped, skip_render_check=True)
    # the only remarks are the ones Fetch itself gets: unbounded Box observation spaces
    assert all("infinity" in str(w.message) for w in caught), [str(w.message) for w in caught]


_RENDER_SCRIPT = """
import numpy as np, gymnasium as gym, envs
from gymnasium.utils.passive_env_checker import env_render_passive_checker
env = gym.make("FetchStack3-v0", render_mode="rgb_array", width=240, height=240)
env.reset(seed=0)
try:
    frame = env.render()
except Exception as e:  # no headless OpenGL: the test skips
    print("NOGL", type(e).__name__, e)
    raise SystemExit(0)
assert frame.shape == (240, 240, 3) and frame.dtype == np.uint8, frame.shape
u = env.unwrapped
u.model.site_rgba[u._target_sites, 3] = 0.0  # hide the goal markers: the picture must change
hidden = env.render()
assert (frame != hidden).any(axis=-1).sum() > 20, "goal markers not visible"
# the env checker's render check for rgb_array ("human", which it also tries, needs a display)
assert env_render_passive_checker(env).shape == (240, 240, 3)
print("ok")
"""


def test_rendering_headless():
    """rgb_array frames with MUJOCO_GL=egl (or the MUJOCO_GL set), goal markers drawn, the env checker's
    rgb_array render check; skipped where there is no headless OpenGL."""
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    out = subprocess.run([sys.executable, "-c", _RENDER_SCRIPT], env=env, capture_output=True, text=True)
    if "NOGL" in out.stdout:
        pytest.skip(f"no headless OpenGL here (MUJOCO_GL={env['MUJOCO_GL']}): {out.stdout[-300:]}{out.stderr[-300:]}")
    assert out.returncode == 0 and out.stdout.strip().endswith("ok"), out.stderr[-2000:]


# ---- through the library's TorchRL env ----------------------------------------------------------


def _fixed_policy(td):
    return td.set("action", torch.tensor([0.5, -0.3, -0.2, 1.0]).expand(*td.batch_size, 4).clone())


def test_make_fetch_env_batched_stack_task():
    from torchrl.envs.utils import check_env_specs

    from torchrl_demo.envs import FetchEnv, fetch_reward_fn, make_fetch_env

    env = make_fetch_env("FetchStack3Step-v0", num_envs=2, seed=1)
    assert isinstance(env, FetchEnv) and env.task == "FetchStack3Step-v0" and env.max_episode_steps == 100
    check_env_specs(env)
    assert env.observation_spec["observation"].shape == (2, 55)
    assert env.observation_spec["desired_goal"].shape == (2, 9)
    td = env.rollout(105, _fixed_policy, break_when_any_done=False)
    trunc = td["next", "truncated"].squeeze(-1)
    assert trunc[:, 99].all() and trunc.sum() == 2 and not td["next", "terminated"].any()
    fn = fetch_reward_fn("FetchStack3Step-v0")
    assert isinstance(fn, StackReward) and (fn.n_blocks, fn.kind, fn.threshold) == (3, "step", 0.05)
    assert fn.reward_range == (-1.0, 2.0)
    r = td["next", "reward"].squeeze(-1)
    assert torch.equal(r, fn(td["next", "achieved_goal"], td["next", "desired_goal"]))
    assert torch.equal(td["next", "is_success"], fn.success(td["next", "achieved_goal"], td["next", "desired_goal"]))
    assert r.min() >= -1 and r.max() <= 2
    gripper, blocks = split_stack_observation(td["observation"], 3)
    assert torch.equal(blocks[..., 0:3].reshape(2, 105, 9), td["achieved_goal"])
    sparse = fetch_reward_fn("FetchStack2-v0")
    assert (sparse.n_blocks, sparse.kind, sparse.reward_range) == (2, "sparse", (0.0, 1.0))
    env.close()


def test_parallel_workers_build_the_stack_env_from_its_spec():
    """Spawned workers never `import envs` themselves: the EnvSpec's entry point does it; they step
    the same episodes as the in-process batch."""
    from torchrl_demo.envs import make_fetch_env

    local = make_fetch_env("FetchStack2-v0", num_envs=2, seed=[4, 5])
    par = make_fetch_env("FetchStack2-v0", num_envs=2, parallel=True, seed=[4, 5])
    try:
        a = local.rollout(6, _fixed_policy, break_when_any_done=False)
        b = par.rollout(6, _fixed_policy, break_when_any_done=False)
        assert b.shape == (2, 6) and b["observation"].shape == (2, 6, 40)
        for key in ("observation", "achieved_goal", "desired_goal"):
            assert torch.equal(a[key], b[key]) and torch.equal(a["next", key], b["next", key]), key
        assert not torch.equal(a["desired_goal"][0, 0], a["desired_goal"][1, 0])  # the copies differ
    finally:
        par.close()
        local.close()


def test_unregistered_stack_task_says_import_envs(monkeypatch):
    from torchrl_demo.envs import FetchEnv, fetch_reward_fn, make_fetch_env

    monkeypatch.delitem(gym.registry, "FetchStack2-v0")  # as in a process that never imported envs
    makers = [
        lambda: make_fetch_env("FetchStack2-v0"),
        lambda: make_fetch_env("FetchStack2-v0", parallel=True),
        lambda: FetchEnv("FetchStack2-v0"),
        lambda: fetch_reward_fn("FetchStack2-v0"),
    ]
    for make in makers:
        with pytest.raises(RuntimeError, match=r"FetchStack2-v0 is not registered .* `import envs` first"):
            make()
    with pytest.raises(ValueError, match="FetchStack7-v0"):
        make_fetch_env("FetchStack7-v0")
