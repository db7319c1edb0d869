"""Update speed: our GoalDDPGLoss vs the same method on TorchRL's own DDPGLoss, side by side.

    .venv/bin/python bench/loss_speed.py [--updates 400] [--threads 1] [--batch 256] [--demo-batch 128]

Both paths train the paper's method on the same batches (256 agent + 128 demo rows, FetchPickAndPlace
sizes: observation 25, goal 3, action 4), with 3x256 ReLU networks built by ``make_actor_critic``:

- ``goal``: ``GoalDDPGLoss`` (target actor and critic, clipped targets, action L2, Q-filtered BC)
  and ``update_targets`` (polyak 0.95);
- ``torchrl``: ``DDPGLoss(delay_actor=True, delay_value=True)`` + ``ClippedTD0Estimator``
  (gamma 0.98, targets in [-50, 0]) + ``ActionL2Loss`` + ``QFilteredBCLoss``, weighted by
  ``CombinedLoss`` (lambda_rl = 1e-3 on the actor terms), ``SoftUpdate(tau=0.05)``, networks as
  ``TensorDictModule`` / ``ValueOperator``, target buffers tied to the online normaliser.

One update = loss forward, backward of the sum of the ``loss_*`` terms, one Adam step on each of
the actor and the critic; a target update every 40 updates (baselines' cycle). The two paths run
in alternating blocks of 40 updates, so that load on the machine hits both alike; the script
prints the median time of a block per path and their ratio.
"""

from __future__ import annotations

import dataclasses
import statistics
import time

import torch
import tyro
from tensordict import TensorDict

from torchrl_demo.modules import make_actor_critic
from torchrl_demo.objectives import GoalDDPGLoss, torchrl_method_loss, value_bounds

OBS, GOAL, ACT = 25, 3, 4
GAMMA, LAMBDA_RL, TAU = 0.98, 1e-3, 0.05
BLOCK = 40  # updates per target update (baselines' n_batches)


def make_batches(n: int, batch: int, demo_batch: int, seed: int = 0) -> list[TensorDict]:
    g = torch.Generator().manual_seed(seed)
    rows = batch + demo_batch
    out = []
    for _ in range(n):
        out.append(
            TensorDict(
                {
                    "observation": torch.randn(rows, OBS, generator=g),
                    "desired_goal": torch.randn(rows, GOAL, generator=g),
                    "action": torch.rand(rows, ACT, generator=g) * 2 - 1,
                    "is_demo": torch.arange(rows) >= batch,
                    "next": {
                        "observation": torch.randn(rows, OBS, generator=g),
                        "desired_goal": torch.randn(rows, GOAL, generator=g),
                        "reward": -(torch.rand(rows, 1, generator=g) > 0.2).float(),
                        "done": torch.zeros(rows, 1, dtype=torch.bool),
                        "terminated": torch.zeros(rows, 1, dtype=torch.bool),
                        "truncated": torch.zeros(rows, 1, dtype=torch.bool),
                    },
                },
                [rows],
            )
        )
    return out


def networks(hidden, seed: int):
    torch.manual_seed(seed)
    policy, actor, critic = make_actor_critic(OBS, GOAL, -torch.ones(ACT), torch.ones(ACT), hidden=hidden)
    data = torch.randn(1000, OBS + GOAL)
    actor.obs_norm.update(data[:, :OBS])
    actor.goal_norm.update(data[:, OBS:])
    return policy, actor, critic


def adam(params):
    return torch.optim.Adam(params, lr=1e-3, fused=True)


def goal_path(hidden, demo_batch):
    _, actor, critic = networks(hidden, 0)
    loss = GoalDDPGLoss(
        actor,
        critic,
        gamma=GAMMA,
        lambda_rl=LAMBDA_RL,
        lambda_bc=1.0 / demo_batch,
        q_filter=True,
        target_range=value_bounds((-1.0, 0.0), GAMMA),
    )  # clipped, as the TorchRL path
    optims = [adam(actor.net.parameters()), adam(critic.net.parameters())]
    return loss, optims, loss.update_targets


def torchrl_path(hidden, demo_batch):
    policy, actor, critic = networks(hidden, 0)
    loss, _, updater = torchrl_method_loss(
        policy,
        critic,
        action_low=-torch.ones(ACT),
        action_high=torch.ones(ACT),
        gamma=GAMMA,
        target_range=value_bounds((-1.0, 0.0), GAMMA),
        lambda_rl=LAMBDA_RL,
        tau=TAU,
    )
    optims = [adam(actor.net.parameters()), adam(critic.net.parameters())]
    return loss, optims, updater.step


def block(loss, optims, target_update, batches) -> float:
    t0 = time.perf_counter()
    for batch in batches:
        out = loss(batch)
        for opt in optims:
            opt.zero_grad(set_to_none=True)
        sum(v for k, v in out.items() if k.startswith("loss_")).backward()
        for opt in optims:
            opt.step()
    target_update()
    return time.perf_counter() - t0


@dataclasses.dataclass
class Args:
    """The command line of ``bench/loss_speed.py``."""

    updates: int = 400
    """updates per path (a multiple of 40)"""
    threads: int = 1
    """torch threads"""
    batch: int = 256
    """agent rows per batch"""
    demo_batch: int = 128
    """demo rows per batch"""
    hidden: list[int] = dataclasses.field(default_factory=lambda: [256, 256, 256])
    """hidden layer widths of both networks"""


def cli(argv: list[str] | None = None) -> Args:
    """The parsed command line (``argv``, default ``sys.argv[1:]``)."""
    return tyro.cli(Args, args=argv, prog="python bench/loss_speed.py", description=__doc__)


def main(argv: list[str] | None = None) -> dict:
    args = cli(argv)
    torch.set_num_threads(args.threads)
    batches = make_batches(BLOCK, args.batch, args.demo_batch)
    paths = {"goal": goal_path(tuple(args.hidden), args.demo_batch), "torchrl": torchrl_path(tuple(args.hidden), args.demo_batch)}
    for path in paths.values():  # warm-up (allocator, first-call caches)
        block(*path, batches[:5])
    times = {name: [] for name in paths}
    for _ in range(max(args.updates // BLOCK, 1)):
        for name, path in paths.items():
            times[name].append(block(*path, batches))
    ms = {name: 1e3 * statistics.median(t) / BLOCK for name, t in times.items()}
    ratio = ms["torchrl"] / ms["goal"]
    print(
        f"threads={args.threads} batch={args.batch}+{args.demo_batch} hidden={args.hidden} "
        f"updates per path={len(times['goal']) * BLOCK}"
    )
    for name in paths:
        print(f"  {name:8s} {ms[name]:7.2f} ms/update (median over blocks of {BLOCK})")
    print(f"ratio torchrl/goal = {ratio:.2f}")
    return {"ms": ms, "ratio": ratio}


if __name__ == "__main__":
    main()
