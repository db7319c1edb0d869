"""The fast update step (torchrl_demo.trainers.update): one draw per buffer for all the
steps of a cycle and the critic targets of all steps computed before the first, against a plain
reference loop that draws and computes per step; and its bfloat16 mode.

The reference is written here from the loss's public pieces (one draw per buffer and one
``loss(batch)`` per step, targets computed inside), not from ``update``'s code.
"""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import TensorDictReplayBuffer

from torchrl_demo.data import DemoMixReplayBuffer, HERSampler, PackedTensorStorage
from torchrl_demo.data.demos import IS_DEMO_KEY, make_demo_buffer
from torchrl_demo.envs import SparseGoalReward
from torchrl_demo.modules import make_actor_critic
from torchrl_demo.objectives import GoalDDPGLoss
from torchrl_demo.trainers import DDPGOptimizers, sample_batches, update

T, OBS, GOAL = 10, 7, 3


def _episodes(n: int, seed: int) -> TensorDict:
    """``n`` consecutive synthetic episodes whose next-entries continue their entries (as HERSampler checks)."""
    g = torch.Generator().manual_seed(seed)
    rows = n * T

    def walk(d):
        x = torch.randn(n, T + 1, d, generator=g)
        return x[:, :-1].reshape(rows, d), x[:, 1:].reshape(rows, d)

    obs, next_obs = walk(OBS)
    ag, next_ag = walk(GOAL)
    goal = torch.randn(n, 1, GOAL, generator=g).expand(n, T, GOAL).reshape(rows, GOAL)
    done = torch.zeros(rows, 1, dtype=torch.bool)
    done[T - 1 :: T] = True
    reward = -(torch.rand(rows, 1, generator=g) > 0.3).float()
    return TensorDict(
        {
            "observation": obs,
            "achieved_goal": ag,
            "desired_goal": goal,
            "action": torch.rand(rows, 4, generator=g) * 2 - 1,
            "next": {
                "observation": next_obs,
                "achieved_goal": next_ag,
                "desired_goal": goal.clone(),
                "reward": reward,
                "done": done,
                "terminated": torch.zeros_like(done),
                "truncated": done.clone(),
                "is_success": (reward == 0).float(),
            },
        },
        [rows],
    )


def _setup(seed: int = 0, with_demos: bool = True):
    torch.manual_seed(seed)
    reward_fn = SparseGoalReward(0.5)
    buffer = TensorDictReplayBuffer(
        storage=PackedTensorStorage(1000),
        sampler=HERSampler(reward_fn, k=4.0),
        batch_size=32,
        generator=torch.Generator().manual_seed(1),
    )
    buffer.extend(_episodes(20, seed=2))
    demos = None
    if with_demos:
        demos = make_demo_buffer(_episodes(8, seed=3), reward_fn, batch_size=16, generator=torch.Generator().manual_seed(4))
    policy, actor, critic = make_actor_critic(OBS, GOAL, -torch.ones(4), torch.ones(4), hidden=(32, 32))
    # normaliser statistics that matter (not the identity)
    actor.obs_norm.update(torch.randn(200, OBS) * 3 + 1)
    actor.goal_norm.update(torch.randn(200, GOAL) * 2)
    loss = GoalDDPGLoss(
        actor,
        critic,
        target_range=(-50.0, 0.0),
        lambda_rl=1e-3 if with_demos else 1.0,
        lambda_bc=None if with_demos else 0.0,
        polyak=0.9,
    )
    optim = DDPGOptimizers.adam(loss, actor_lr=1e-3, critic_lr=1e-3)
    return loss, optim, buffer, demos


def _mix(buffer, demos, batch_size=32, demo_batch_size=16):
    return DemoMixReplayBuffer(buffer, demos, batch_size=batch_size, demo_batch_size=demo_batch_size if demos is not None else 0)


def _state(loss) -> dict:
    return {k: v.detach().clone() for k, v in loss.state_dict().items()}


def _reference_update(loss, optim, buffer, demos, n, batch_size, demo_batch_size, target=True):
    """One draw and one full loss (its targets inside) per step; the draws are the rows ``update`` draws at
    once: the same generators, consumed in the same order, cut per step. Then a target update (``target``)."""
    agent_rows = buffer.sample(n * batch_size)
    demo_rows = demos.sample(n * demo_batch_size) if demos is not None else None
    for i in range(n):
        batch = agent_rows[i * batch_size : (i + 1) * batch_size].select(*[k for k in loss.in_keys if k != IS_DEMO_KEY])
        batch.set(IS_DEMO_KEY, torch.zeros(batch_size, dtype=torch.bool))
        if demo_rows is not None:
            d = demo_rows[i * demo_batch_size : (i + 1) * demo_batch_size].select(*batch.keys(True, True))
            batch = torch.cat([batch, d])
        out = loss(batch)
        optim.actor.zero_grad(set_to_none=True)
        optim.critic.zero_grad(set_to_none=True)
        sum(v for k, v in out.items() if k.startswith("loss_")).backward()
        optim.actor.step()
        optim.critic.step()
    if target:
        loss.update_targets()


@pytest.mark.parametrize("with_demos", [True, False])
def test_update_equals_one_draw_and_one_target_per_step(with_demos):
    loss_a, optim_a, buffer_a, demos_a = _setup(with_demos=with_demos)
    loss_b, optim_b, buffer_b, demos_b = _setup(with_demos=with_demos)
    start = _state(loss_a)
    assert all(torch.equal(start[k], v) for k, v in _state(loss_b).items())
    n = 6
    for _ in range(2):  # two cycles: the second starts from moved target networks
        update(loss_a, optim_a, _mix(buffer_a, demos_a), n)
        _reference_update(loss_b, optim_b, buffer_b, demos_b, n, 32, 16 if with_demos else 0)
    after_a, after_b = _state(loss_a), _state(loss_b)
    moved = [k for k in after_a if not torch.equal(after_a[k], start[k])]
    assert any(k.startswith("actor.net") for k in moved) and any(k.startswith("target_critic") for k in moved)
    for k in after_a:
        torch.testing.assert_close(after_a[k], after_b[k], rtol=1e-5, atol=1e-6, msg=k)


def test_target_every_counts_gradient_steps_across_calls():
    """Two calls of 10 steps with a target update every 4 steps of the run: target updates after steps 4, 8,
    12, 16 and 20, the networks as a per-step loop that updates its targets there."""
    loss_a, optim_a, buffer_a, demos_a = _setup()
    loss_b, optim_b, buffer_b, demos_b = _setup()
    calls = []
    real = loss_a.update_targets
    loss_a.update_targets = lambda: (calls.append(1), real())[1]
    update(loss_a, optim_a, _mix(buffer_a, demos_a), 10, target_every=4, updates_before=0)
    assert len(calls) == 2  # after steps 4 and 8; steps 9-10 wait for the next call
    update(loss_a, optim_a, _mix(buffer_a, demos_a), 10, target_every=4, updates_before=10)
    assert len(calls) == 5
    # the draws of each stretch between target updates come in one call per buffer, as in update
    for steps, target in [(4, True), (4, True), (2, False), (2, True), (4, True), (4, True)]:
        _reference_update(loss_b, optim_b, buffer_b, demos_b, steps, 32, 16, target=target)
    after_a, after_b = _state(loss_a), _state(loss_b)
    for k in after_a:
        torch.testing.assert_close(after_a[k], after_b[k], rtol=1e-5, atol=1e-6, msg=k)


@pytest.mark.parametrize(
    ("n", "every", "before", "expected"), [(40, 40, 0, 1), (80, 40, 80, 2), (40, 30, 20, 2), (5, 40, 0, 0), (0, 40, 0, 0)]
)
def test_target_every_number_of_target_updates(n, every, before, expected):
    loss, optim, buffer, demos = _setup()
    calls = []
    real = loss.update_targets
    loss.update_targets = lambda: (calls.append(1), real())[1]
    update(loss, optim, _mix(buffer, demos), n, target_every=every, updates_before=before)
    assert len(calls) == expected
    with pytest.raises(ValueError, match="target_every must be >= 1"):
        update(loss, optim, _mix(buffer, demos), 1, target_every=0)


def test_update_draws_in_several_calls_when_rows_exceed_max_rows():
    loss_a, optim_a, buffer_a, demos_a = _setup()
    loss_b, optim_b, buffer_b, demos_b = _setup()
    draws = []
    real = buffer_a.sample

    def counting(*args, **kwargs):
        draws.append(args[0] if args else kwargs.get("batch_size"))
        return real(*args, **kwargs)

    buffer_a.sample = counting
    terms = update(loss_a, optim_a, _mix(buffer_a, demos_a), 5, max_rows=2 * 48)
    assert draws == [64, 64, 32]  # 2 + 2 + 1 steps of 32 agent rows
    assert set(terms) >= {"loss_value", "loss_actor", "loss_bc", "demo_rows"} and terms["demo_rows"] == 16


def test_sample_batches_shape_and_demo_flags():
    _, _, buffer, demos = _setup()
    batches = sample_batches(_mix(buffer, demos), 4, keys=["observation", "action"])
    assert batches.shape == (4, 48)
    flags = batches.get(IS_DEMO_KEY)
    assert not flags[:, :32].any() and flags[:, 32:].all()
    assert set(batches.keys()) == {"observation", "action", IS_DEMO_KEY}
    assert sample_batches(buffer, 3).shape == (3, 32)  # the buffer's own batch size, no demos
    with pytest.raises(ValueError, match="num_batches must be an int >= 1"):
        sample_batches(buffer, 0)


def test_timing_parts_are_filled():
    loss, optim, buffer, demos = _setup()
    timing = {}
    update(loss, optim, _mix(buffer, demos), 3, timing=timing)
    assert set(timing) == {"replay_sampling", "update_math", "target_update"} and all(v > 0 for v in timing.values())


def test_bfloat16_updates_stay_close_to_float32():
    """Under bfloat16 autocast the weights stay float32 and move like the float32 steps, to bfloat16's
    precision: the same steps from the same start end close (not equal: otherwise autocast did nothing)."""
    loss_a, optim_a, buffer_a, demos_a = _setup()
    loss_b, optim_b, buffer_b, demos_b = _setup()
    start = _state(loss_a)
    terms_a = update(loss_a, optim_a, _mix(buffer_a, demos_a), 4)
    terms_b = update(loss_b, optim_b, _mix(buffer_b, demos_b), 4, autocast=torch.bfloat16)
    a, b = _state(loss_a), _state(loss_b)
    assert all(v.dtype == start[k].dtype for k, v in b.items())  # float32 weights, float64 normaliser sums
    net = [k for k in a if k.startswith(("actor.net", "critic.net"))]
    assert any(not torch.equal(a[k], b[k]) for k in net)
    for k in net:
        step_a, step_b = a[k] - start[k], b[k] - start[k]
        # Adam's first steps are about lr in size: bfloat16 may flip small ones, not the bulk of them
        assert (step_a - step_b).abs().mean() < 0.25 * step_a.abs().mean() + 1e-7, k
    assert terms_b["loss_value"] == pytest.approx(terms_a["loss_value"], rel=0.05)


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_update_on_cuda_matches_cpu():
    """--train.device cuda: networks on the GPU, storage on the CPU, batches moved per draw."""
    loss_a, optim_a, buffer_a, demos_a = _setup()
    loss_b, optim_b, buffer_b, demos_b = _setup()
    loss_b.to("cuda")
    optim_b = DDPGOptimizers.adam(loss_b, actor_lr=1e-3, critic_lr=1e-3)
    update(loss_a, optim_a, _mix(buffer_a, demos_a), 4)
    update(loss_b, optim_b, _mix(buffer_b, demos_b), 4, device="cuda")
    assert buffer_b.storage.device == torch.device("cpu")
    a, b = _state(loss_a), _state(loss_b)
    for k in a:
        assert b[k].device.type == "cuda"
        torch.testing.assert_close(a[k], b[k].cpu(), rtol=1e-4, atol=1e-5, msg=k)
