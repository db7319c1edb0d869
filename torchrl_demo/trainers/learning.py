"""The learning steps of DDPG+HER: split collector batches into episodes, update the normalisers
from relabelled samples, draw the training batches and take the gradient steps.

Each function takes the state it touches explicitly, so that collection and learning can later run
in different processes without rewriting the algorithm.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from time import perf_counter

import torch
from tensordict import TensorDictBase
from torchrl.data import ReplayBuffer

from torchrl_demo.data.her import HERSampler
from torchrl_demo.data.mixing import DemoMixReplayBuffer
from torchrl_demo.modules.networks import GoalActor
from torchrl_demo.objectives.ddpg import GoalDDPGLoss

__all__ = [
    "DDPGOptimizers",
    "final_step_success",
    "sample_batches",
    "split_episodes",
    "update",
    "update_normalizers",
]


@dataclass
class DDPGOptimizers:
    """The actor's and the critic's optimisers, saved and loaded together (:meth:`adam` builds the
    recipe's).

    Args:
        actor: the optimiser of the actor's network.
        critic: the optimiser of the critic's network.

    Examples:
        >>> import torch
        >>> from torchrl_demo.modules import make_actor_critic
        >>> from torchrl_demo.objectives import GoalDDPGLoss
        >>> from torchrl_demo.trainers import DDPGOptimizers
        >>> _, actor, critic = make_actor_critic(3, 2, -torch.ones(2), torch.ones(2), hidden=(8,))
        >>> optim = DDPGOptimizers.adam(GoalDDPGLoss(actor, critic, lambda_bc=0.0), actor_lr=1e-3, critic_lr=1e-3)
        >>> sorted(optim.state_dict())
        ['actor', 'critic']
    """

    actor: torch.optim.Optimizer
    critic: torch.optim.Optimizer

    @classmethod
    def adam(
        cls,
        loss: GoalDDPGLoss,
        *,
        actor_lr: float,
        critic_lr: float,
        weight_decay: float = 0.0,
        critic_weight_decay: float | None = None,
    ):
        """Adam on the online networks' weights only (targets and normalisers are not trained);
        ``critic_weight_decay`` None: ``weight_decay`` on both networks."""
        critic_wd = weight_decay if critic_weight_decay is None else critic_weight_decay
        return cls(
            torch.optim.Adam(loss.actor.net.parameters(), lr=actor_lr, weight_decay=weight_decay, fused=True),
            torch.optim.Adam(loss.critic.net.parameters(), lr=critic_lr, weight_decay=critic_wd, fused=True),
        )

    def state_dict(self) -> dict:
        return {"actor": self.actor.state_dict(), "critic": self.critic.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])


def split_episodes(batch: TensorDictBase, done_key=("next", "done")) -> TensorDictBase:
    """Flattens a collector batch ``[n_envs, T]`` into whole consecutive episodes ``[n_envs * T]``.

    Raises if an env's row does not end with a finished episode: HER needs whole episodes, so
    ``frames_per_batch`` must be a multiple of ``n_envs * episode_length`` with fixed-length
    episodes (Fetch: 50 steps, never terminated).

    Args:
        batch: a collector batch ``[n_envs, T]``.
        done_key: where episode ends are read.

    Returns:
        ``batch.reshape(-1)``.
    """
    done = batch.get(done_key)
    last = done.reshape(*batch.shape, -1).any(-1)[..., -1]
    if not bool(last.all()):
        raise ValueError(
            f"split_episodes: a row of the collector batch (shape {tuple(batch.shape)}) does not end an "
            "episode; set frames_per_batch to a multiple of num_envs * episode length."
        )
    return batch.reshape(-1)


def final_step_success(episodes: TensorDictBase, success_key=("next", "is_success"), done_key=("next", "done")) -> float:
    """Mean of ``is_success`` at the last step of each episode in flat ``episodes``.

    Args:
        episodes: flat whole episodes ``[n]``.
        success_key, done_key: where success and episode ends are read.

    Returns:
        A float in ``[0, 1]``.
    """
    done = episodes.get(done_key).reshape(episodes.shape[0], -1).any(-1)
    return float(episodes.get(success_key).reshape(-1)[done].double().mean())


@torch.no_grad()
def update_normalizers(actor: GoalActor, sampler: HERSampler, episodes: TensorDictBase, num_samples: int | None = None):
    """Updates the observation / goal normalisers from a HER-relabelled sample of new episodes.

    As baselines: ``num_samples`` defaults to the number of new transitions; goals are the
    relabelled ones, so the goal statistics cover achieved goals too.

    Args:
        actor: the :class:`~torchrl_demo.modules.GoalActor` whose ``obs_norm`` and ``goal_norm`` to update.
        sampler: the :class:`~torchrl_demo.data.HERSampler` that relabels the sample
            (:meth:`~torchrl_demo.data.HERSampler.sample_episodes`).
        episodes: the new flat whole episodes.
        num_samples: rows to draw; None: ``episodes.shape[0]``.
    """
    sample = sampler.sample_episodes(episodes, num_samples or episodes.shape[0])
    actor.obs_norm.update(sample.get("observation"))
    actor.goal_norm.update(sample.get(sampler.desired_goal_key))


def update(
    loss: GoalDDPGLoss,
    optim: DDPGOptimizers,
    buffer: ReplayBuffer | DemoMixReplayBuffer,
    num_updates: int,
    *,
    target_every: int | None = None,
    updates_before: int = 0,
    device: torch.device | str | None = None,
    autocast: torch.dtype | None = None,
    timing: dict[str, float] | None = None,
    max_rows: int = 32768,
    target_rows: int = 2048,
) -> dict[str, float]:
    """``num_updates`` gradient steps on batches from ``buffer``, with target updates (``loss.polyak``):
    one after the last step (``target_every=None``), or one after every step whose count since the run's
    start (``updates_before`` + its place in this call) is a multiple of ``target_every``.

    ``buffer``: a :class:`~torchrl_demo.data.DemoMixReplayBuffer` (agent rows, then demo rows flagged
    ``is_demo``, in every batch) or a plain replay buffer (batches of its own ``batch_size``: the demo
    buffer alone for BC).

    How it is fast (bench/train_throughput.py) without changing what is computed:

    - the batches of all the steps are drawn in one call per buffer (``num_updates`` times the rows,
      at most ``max_rows`` per call): the same distribution as one draw per step (every row
      is drawn independently, and the buffers do not change between the steps of a cycle), for
      one pass of sampling and relabelling bookkeeping instead of ``num_updates``;
    - the critic targets of all the steps are computed before the first step, by forward passes
      of the target networks over ``target_rows`` rows at a time (``loss.value_target``; the loss
      reads them from the batch's ``value_target`` entry): the target networks and the
      normalisers do not change during the steps (the target update comes after the last one), so
      each step gets the targets it would compute itself (to float32 rounding of the larger
      matrix products); how large a pass pays: docs/performance.md, "The fast loop: what was
      measured and changed". With ``target_every`` the steps between two target updates are such a
      stretch each.

    Args:
        loss: the :class:`~torchrl_demo.objectives.GoalDDPGLoss`.
        optim: its :class:`DDPGOptimizers`.
        buffer: the replay buffer the batches are drawn from (above).
        num_updates: gradient steps (>= 0).

    Keyword Args:
        target_every: gradient steps per target update (>= 1), counted over calls with
            ``updates_before``; None: one target update at the end of the call.
        updates_before: gradient steps of the run before this call (read with ``target_every``).
        device: where the networks are (the batches are moved there, from pinned memory for CUDA);
            None: the buffers' device.
        autocast: e.g. ``torch.bfloat16``: the steps' forward passes under ``torch.autocast`` of
            that dtype (matrix products in it; weights, optimiser states and targets stay float32).
        timing: seconds are added to its ``"replay_sampling"``, ``"update_math"`` and
            ``"target_update"`` entries.
        max_rows: rows drawn per sampling call at most.
        target_rows: rows per forward pass of the critic targets.

    Returns:
        The mean of each loss/metric term over the steps (floats).
    """
    if num_updates < 0:
        raise ValueError(f"update: num_updates must be >= 0, got {num_updates}.")
    if target_every is not None and target_every < 1:
        raise ValueError(f"update: target_every must be >= 1 or None, got {target_every}.")
    totals: dict[str, float] = {}
    clock = {"replay_sampling": 0.0, "update_math": 0.0, "target_update": 0.0}
    if target_every is None:
        stretches = [(num_updates, True)]  # (steps, then a target update)
    else:
        cuts = list(range(target_every - updates_before % target_every, num_updates + 1, target_every))
        bounds = [0, *cuts]
        stretches = [(b - a, True) for a, b in zip(bounds, bounds[1:])]
        if bounds[-1] < num_updates:
            stretches.append((num_updates - bounds[-1], False))
    for steps, then_target in stretches:
        _steps(
            loss,
            optim,
            buffer,
            steps,
            device=device,
            autocast=autocast,
            max_rows=max_rows,
            target_rows=target_rows,
            totals=totals,
            clock=clock,
        )
        if then_target:
            t3 = perf_counter()
            loss.update_targets()
            clock["target_update"] += perf_counter() - t3
    if timing is not None:
        for key, value in clock.items():
            timing[key] = timing.get(key, 0.0) + value
    # one device->host transfer at the end instead of one per term and step
    return {key: float(value) / max(num_updates, 1) for key, value in totals.items()}


def _steps(
    loss, optim, buffer, num_updates: int, *, device, autocast, max_rows: int, target_rows: int, totals: dict, clock: dict
) -> None:
    """``num_updates`` gradient steps of :func:`update` with fixed target networks, their terms summed into
    ``totals`` and their seconds into ``clock``."""
    rows = buffer.rows if isinstance(buffer, DemoMixReplayBuffer) else buffer.batch_size
    per_call = max(1, max_rows // max(rows, 1))
    device_type = torch.device(device).type if device is not None else "cpu"
    pin = device_type == "cuda"  # host-to-device copies from page-locked memory, asynchronous
    done = 0
    while done < num_updates:
        n = min(per_call, num_updates - done)
        t0 = perf_counter()
        batches = sample_batches(buffer, n, keys=loss.in_keys)
        if device is not None:
            batches = (batches.pin_memory() if pin else batches).to(device, non_blocking=True)
        t1 = perf_counter()
        if loss.uses_critic:
            # fixed target networks and normalisers between target updates: the targets of many steps per pass
            flat = batches.reshape(-1)
            with torch.autocast(device_type, dtype=autocast, enabled=autocast is not None):
                targets = [loss.value_target(flat[i : i + target_rows]) for i in range(0, flat.shape[0], target_rows)]
            batches.set(loss.tensor_keys.value_target, torch.cat(targets).float().reshape(n, -1, 1))
        for batch in batches.unbind(0):
            with torch.autocast(device_type, dtype=autocast, enabled=autocast is not None):
                out = loss(batch)
            optim.actor.zero_grad(set_to_none=True)
            optim.critic.zero_grad(set_to_none=True)
            sum(value for key, value in out.items() if key.startswith("loss_")).backward()
            optim.actor.step()
            optim.critic.step()
            for key, value in out.items():
                totals[key] = totals.get(key, 0.0) + value.detach()
        t2 = perf_counter()
        clock["replay_sampling"] += t1 - t0
        clock["update_math"] += t2 - t1
        done += n


def sample_batches(buffer: ReplayBuffer | DemoMixReplayBuffer, num_batches: int, *, keys: list | None = None) -> TensorDictBase:
    """``num_batches`` training batches ``[num_batches, rows]`` drawn in one call per buffer: of a
    :class:`~torchrl_demo.data.DemoMixReplayBuffer`, its agent rows then its demo rows per batch; of
    a plain replay buffer, its own ``batch_size`` rows. ``keys``: the entries to keep (None: the mix's
    own choice; every entry but ``index`` of a plain buffer's rows)."""
    if not (isinstance(num_batches, int) and num_batches >= 1):
        raise ValueError(f"sample_batches: num_batches must be an int >= 1, got {num_batches!r}.")
    if isinstance(buffer, DemoMixReplayBuffer):
        return buffer.sample(num_batches, keys=keys)
    with warnings.catch_warnings():
        # TorchRL warns whenever sample(n) differs from the buffer's batch_size: here it always does, on purpose
        warnings.filterwarnings("ignore", message="Got conflicting batch_sizes")
        batch = buffer.sample(num_batches * buffer.batch_size)
    batch = batch.select(*keys) if keys is not None else batch.exclude("index")
    return batch.reshape(num_batches, buffer.batch_size)
