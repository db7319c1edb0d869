"""Goal-conditioned actor and critic MLPs with in-network normalisation."""

from __future__ import annotations

import copy
from collections.abc import Sequence

import torch
from tensordict.nn import TensorDictModule
from torch import nn

from torchrl_demo.modules.attention import ATTENTION_HIDDEN, ATTENTION_QUERY_HIDDEN, BlockAttentionNet
from torchrl_demo.modules.mlp import mlp
from torchrl_demo.modules.normalizer import RunningNormalizer

__all__ = ["GoalActor", "GoalCritic", "QEnsemble", "make_actor_critic"]


class QEnsemble(nn.Module):
    """Independent Q-networks on the same input, their outputs side by side: ``[..., len(nets)]``
    (two for clipped double Q: :class:`~torchrl_demo.objectives.GoalDDPGLoss` takes the minimum).

    Args:
        nets: two or more modules ``[..., in] -> [..., 1]``.

    Examples:
        >>> import torch
        >>> from torchrl_demo.modules import QEnsemble, mlp
        >>> q = QEnsemble([mlp(5, 1, (8,)), mlp(5, 1, (8,))])
        >>> q(torch.zeros(3, 5)).shape
        torch.Size([3, 2])
    """

    def __init__(self, nets: Sequence[nn.Module]):
        super().__init__()
        if len(nets) < 2:
            raise ValueError(f"QEnsemble: needs at least 2 networks, got {len(nets)}.")
        self.nets = nn.ModuleList(nets)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.cat([net(x) for net in self.nets], -1)


class _ActionScale(nn.Module):
    def __init__(self, low: torch.Tensor, high: torch.Tensor):
        super().__init__()
        low, high = torch.as_tensor(low, dtype=torch.float32), torch.as_tensor(high, dtype=torch.float32)
        if not bool((high > low).all()):
            raise ValueError(f"Action bounds must satisfy high > low, got low={low.tolist()}, high={high.tolist()}.")
        self.register_buffer("center", (high + low) / 2)
        self.register_buffer("half_range", (high - low) / 2)


class GoalActor(nn.Module):
    """``pi(s, g) = center + half_range * tanh(net([norm_o(s), norm_g(g)]))``.

    The normalisers are submodules (saved with the actor) and are shared, by reference, with the
    critic and the target networks built by :meth:`target_copy`. :func:`make_actor_critic` builds it.

    Args:
        net: ``[..., obs_dim + goal_dim] -> [..., action_dim]`` (an :func:`mlp` or a
            :class:`~torchrl_demo.modules.BlockAttentionNet`).
        obs_norm, goal_norm: :class:`RunningNormalizer` of the observation and of the goal.
        scale: the action bounds' centre and half-range (buffers ``center``, ``half_range``).

    Examples:
        >>> import torch
        >>> from torchrl_demo.modules import make_actor_critic
        >>> _, actor, _ = make_actor_critic(4, 2, -torch.ones(2), torch.ones(2), hidden=(8,))
        >>> actor(torch.zeros(3, 4), torch.zeros(3, 2)).shape
        torch.Size([3, 2])
    """

    def __init__(self, net: nn.Module, obs_norm: RunningNormalizer, goal_norm: RunningNormalizer, scale: _ActionScale):
        super().__init__()
        self.net, self.obs_norm, self.goal_norm, self.scale = net, obs_norm, goal_norm, scale

    def forward(self, observation: torch.Tensor, desired_goal: torch.Tensor) -> torch.Tensor:
        x = torch.cat([self.obs_norm(observation), self.goal_norm(desired_goal)], -1)
        return self.scale.center + self.scale.half_range * torch.tanh(self.net(x))

    def target_copy(self) -> "GoalActor":
        """A copy with its own ``net`` weights and the same normalisers (baselines' target nets)."""
        net = _clone_net(self.net)
        return GoalActor(net, self.obs_norm, self.goal_norm, self.scale)


class GoalCritic(nn.Module):
    """``Q(s, g, a) = net([norm_o(s), norm_g(g), (a - center) / half_range])``, shape ``[..., 1]``
    (``[..., n]`` when ``net`` is a :class:`QEnsemble` of n networks).

    Under ``torch.autocast`` the output layer of each network runs in float32, so Q values are float32.
    :func:`make_actor_critic` builds it.

    Args:
        net: ``[..., obs_dim + goal_dim + action_dim] -> [..., 1]`` (an :func:`mlp`), or a
            :class:`QEnsemble` of such networks.
        obs_norm, goal_norm: the actor's normalisers (shared).
        scale: the actor's action scale (shared).

    Examples:
        >>> import torch
        >>> from torchrl_demo.modules import make_actor_critic
        >>> _, _, critic = make_actor_critic(4, 2, -torch.ones(2), torch.ones(2), hidden=(8,), critics=2)
        >>> critic(torch.zeros(3, 4), torch.zeros(3, 2), torch.zeros(3, 2)).shape
        torch.Size([3, 2])
    """

    def __init__(self, net: nn.Module, obs_norm: RunningNormalizer, goal_norm: RunningNormalizer, scale: _ActionScale):
        super().__init__()
        self.net, self.obs_norm, self.goal_norm, self.scale = net, obs_norm, goal_norm, scale

    def forward(self, observation: torch.Tensor, desired_goal: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        a = (action - self.scale.center) / self.scale.half_range
        x = torch.cat([self.obs_norm(observation), self.goal_norm(desired_goal), a], -1)
        nets = self.net.nets if isinstance(self.net, QEnsemble) else [self.net]
        return torch.cat([_float32_output(net, x) for net in nets], -1)

    def target_copy(self) -> "GoalCritic":
        return GoalCritic(_clone_net(self.net), self.obs_norm, self.goal_norm, self.scale)


def _float32_output(net: nn.Module, x: torch.Tensor) -> torch.Tensor:
    """``net(x)`` whose output layer runs in float32 even under ``torch.autocast``: a bfloat16 Q value
    has a spacing of 0.06-0.125 at |Q| of 10-30, as large as the Q differences the Q-filter compares and
    the TD errors the critic learns from, so the last layer and every Q value stay float32 (the hidden
    layers keep autocast's speed)."""
    if not isinstance(net, nn.Sequential) or not torch.is_autocast_enabled(x.device.type):
        return net(x)
    hidden = net[:-1](x)
    with torch.autocast(x.device.type, enabled=False):
        return net[-1](hidden.float())


def _clone_net(net: nn.Module) -> nn.Module:
    clone = copy.deepcopy(net)
    for p in clone.parameters():
        p.requires_grad_(False)
    return clone


def make_actor_critic(
    obs_dim: int,
    goal_dim: int,
    action_low: torch.Tensor,
    action_high: torch.Tensor,
    *,
    hidden: Sequence[int] = (256, 256, 256),
    norm_eps: float = 0.01,
    norm_clip: float = 5.0,
    actor: str = "mlp",
    n_blocks: int | None = None,
    critics: int = 1,
    critic_layer_norm: bool = False,
    attention_query_hidden: Sequence[int] = ATTENTION_QUERY_HIDDEN,
    attention_hidden: Sequence[int] = ATTENTION_HIDDEN,
    observation_key: str = "observation",
    goal_key: str = "desired_goal",
    action_key: str = "action",
) -> tuple[TensorDictModule, GoalActor, GoalCritic]:
    """Builds the actor and critic (sharing one pair of normalisers).

    ``actor="mlp"``: the actor's ``net`` is an MLP of widths ``hidden``; ``actor="attention"``: the
    paper's attention network over the ``n_blocks`` (block, goal) slots of a stacking observation
    (:class:`~torchrl_demo.modules.attention.BlockAttentionNet`; ``hidden`` then sizes the critic
    only). Either way the actor is a :class:`GoalActor` (normalisers, ``tanh`` and action scale,
    target copies, checkpoints, BC: all the same).

    Args:
        obs_dim, goal_dim: sizes of the observation and of the desired goal.
        action_low, action_high: the action bounds (``env.action_spec.space.low/high``).

    Keyword Args:
        hidden: hidden widths of the MLPs.
        norm_eps, norm_clip: the normalisers' ``eps`` and ``clip`` (:class:`RunningNormalizer`).
        actor: ``"mlp"`` or ``"attention"``.
        n_blocks: the stacking task's block count (``actor="attention"`` only).
        critics: 1, or 2 for a :class:`QEnsemble` of two MLPs (clipped double Q, as TD3).
        critic_layer_norm: LayerNorm in the critic's hidden layers (:func:`mlp`).
        attention_query_hidden, attention_hidden: the attention actor's query and policy networks'
            hidden widths (``actor="attention"`` only; :class:`BlockAttentionNet`).
        observation_key, goal_key, action_key: the keys of ``policy``.

    Returns:
        ``(policy, actor, critic)``: ``policy`` is the actor as a ``TensorDictModule``
        (``[observation, desired_goal] -> action``) for envs and collectors; ``actor``/``critic`` are
        the plain modules used by :class:`~torchrl_demo.objectives.GoalDDPGLoss`.
    """
    action_low = torch.as_tensor(action_low, dtype=torch.float32)
    action_dim = action_low.numel()
    obs_norm = RunningNormalizer(obs_dim, eps=norm_eps, clip=norm_clip)
    goal_norm = RunningNormalizer(goal_dim, eps=norm_eps, clip=norm_clip)
    scale = _ActionScale(action_low, action_high)
    if actor == "mlp":
        actor_net = mlp(obs_dim + goal_dim, action_dim, hidden)
    elif actor == "attention":
        if n_blocks is None:
            raise ValueError("make_actor_critic: actor='attention' needs n_blocks (the stacking task's block count).")
        actor_net = BlockAttentionNet(n_blocks, action_dim, query_hidden=attention_query_hidden, hidden=attention_hidden)
        if actor_net.in_dim != obs_dim + goal_dim:
            raise ValueError(
                f"make_actor_critic: a {n_blocks}-block attention actor reads {actor_net.in_dim} entries, the env "
                f"gives observation {obs_dim} + goal {goal_dim}."
            )
    else:
        raise ValueError(f"make_actor_critic: actor must be 'mlp' or 'attention', got {actor!r}.")
    actor = GoalActor(actor_net, obs_norm, goal_norm, scale)
    if critics < 1:
        raise ValueError(f"make_actor_critic: critics must be >= 1, got {critics!r}.")
    q_nets = [mlp(obs_dim + goal_dim + action_dim, 1, hidden, layer_norm=critic_layer_norm) for _ in range(critics)]
    critic = GoalCritic(q_nets[0] if critics == 1 else QEnsemble(q_nets), obs_norm, goal_norm, scale)
    policy = TensorDictModule(actor, in_keys=[observation_key, goal_key], out_keys=[action_key])
    return policy, actor, critic
