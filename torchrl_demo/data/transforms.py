"""A replay-buffer transform that keeps the in-network normalisers up to date with what is written."""

from __future__ import annotations

from tensordict import TensorDictBase
from torchrl.envs.transforms import Transform

__all__ = ["NormalizerUpdate"]


class NormalizerUpdate(Transform):
    """On every write to the replay buffer it is attached to, updates an actor's observation and goal
    normalisers from a HER-relabelled sample of the written episodes (as baselines does after each
    batch: :func:`~torchrl_demo.trainers.update_normalizers`); sampled batches pass unchanged.

    TorchRL calls a buffer's transforms inverted (``_inv_call``) on ``extend``, so this also works where
    a collector writes the buffer itself (``Collector(replay_buffer=rb, replay_write_mode="trajectory")``,
    whole episodes per write), where the loop never sees the new episodes: nothing re-reads the storage,
    which would break once it wraps. It updates the actor of the process that writes: with an in-process
    collector that is the learner's; a collector whose worker processes write a shared buffer would update
    the workers' copies.

    Args:
        actor: a :class:`~torchrl_demo.modules.GoalActor` (its ``obs_norm`` and ``goal_norm`` are updated;
            the critic shares them).
        sampler: the buffer's :class:`~torchrl_demo.data.HERSampler` (its relabelling draws the sample).

    Keyword Args:
        num_samples: transitions drawn per write (None: as many as were written).

    Examples:
        >>> import torch
        >>> from torchrl.data import TensorDictReplayBuffer
        >>> from torchrl_demo.data import HERSampler, NormalizerUpdate, PackedTensorStorage
        >>> from torchrl_demo.modules import make_actor_critic
        >>> from torchrl_demo.testing import PointGoalEnv
        >>> env = PointGoalEnv(num_envs=4)
        >>> _, actor, _ = make_actor_critic(3, 2, -torch.ones(2), torch.ones(2), hidden=(16,))
        >>> sampler = HERSampler(env.reward_fn)
        >>> rb = TensorDictReplayBuffer(storage=PackedTensorStorage(1000), sampler=sampler)
        >>> rb = rb.append_transform(NormalizerUpdate(actor, sampler))
        >>> _ = rb.extend(env.rollout(10, break_when_any_done=False).reshape(-1))
        >>> int(actor.obs_norm.count)       # one relabelled sample per written transition
        40
    """

    def __init__(self, actor, sampler, *, num_samples: int | None = None):
        super().__init__(in_keys=[], out_keys=[])
        # not submodules: the buffer's transform must not own (nor save) the actor's weights
        object.__setattr__(self, "_actor", actor)
        object.__setattr__(self, "_sampler", sampler)
        self.num_samples = num_samples

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        from torchrl_demo.trainers.learning import update_normalizers  # noqa: PLC0415 (import cycle: trainers imports data)

        update_normalizers(self._actor, self._sampler, tensordict.reshape(-1), self.num_samples)
        return tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict
