"""DDPG for goal-conditioned tasks as in openai/baselines ``her`` (the code path of Nair et al.)."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torch.func import functional_call
from torchrl.objectives import LossModule

from torchrl_demo.modules.networks import GoalActor, GoalCritic
from torchrl_demo.objectives.bc import Reduction, demo_mask, q_filtered_bc
from torchrl_demo.objectives.targets import check_target_range

__all__ = ["GoalDDPGLoss"]


class GoalDDPGLoss(LossModule):
    """DDPG loss with target actor and critic, optionally clipped targets (``target_range``) and an action
    L2 penalty; Q-filtered BC on demo rows unless ``lambda_bc=0`` (the default ``None`` is 1/N_D and
    needs an ``is_demo`` mask: plain DDPG+HER passes ``lambda_bc=0``).

    Critic: ``y = clip(r_t + gamma * (1 - terminated) * Q'(s_{t+1}, g, pi'(s_{t+1}, g)), lo, hi)``
    with ``r_t = r(ag(s_{t+1}), g)`` as stored (or relabelled by HER), ``(lo, hi) = target_range``
    (:func:`~torchrl_demo.objectives.value_bounds` of the reward function's ``reward_range``:
    ``[-1/(1-gamma), 0]`` for sparse Fetch rewards), and ``loss_value = mean (y - Q(s_t, g, a_t))^2``.
    Time-limit truncation is *not* a terminal state: the target bootstraps through it (Fetch
    episodes are only truncated), as baselines does.

    Actor: ``loss_actor = lambda_rl * (-mean Q(s, g, pi(s, g)) + action_l2 * mean ((pi - c) / h)^2)``
    with ``c, h`` the centre and half-width of the action bounds (baselines' ``pi / max_u`` for
    symmetric bounds), and the critic's weights detached (the actor loss never moves the critic).

    With demonstrations (Nair et al. 2018; baselines' ``bc_loss``/``q_filter``), rows flagged by
    ``is_demo`` add ``loss_bc = lambda_bc * sum_demo ||pi(s) - a||^2 * 1[Q(s, a) > Q(s, pi(s))]``
    (the indicator only with ``q_filter=True``; :func:`~torchrl_demo.objectives.q_filtered_bc`, the
    function :class:`~torchrl_demo.objectives.QFilteredBCLoss` uses, with the same defaults:
    ``lambda_bc=None`` is the paper's ``1 / N_D``, N_D the demo rows of the batch). The critic loss
    stays the MSE over all rows, demos included. As in TorchRL, the quantity to back-propagate is
    the sum of the ``loss_*`` entries.

    Clipped double Q (TD3; Fujimoto et al. 2018): with a critic of several Q-networks
    (:class:`~torchrl_demo.modules.QEnsemble`, ``make_actor_critic(..., critics=2)``) the target
    is the minimum of the target critics, ``loss_value`` is the sum of each network's MSE, and the
    actor's ``Q(s, pi(s))`` and the Q-filter's both values are the minimum too, so the filter
    compares the demonstration with the actor under the same pessimistic estimate. (TD3 uses the
    first network for the actor; the minimum here keeps the actor loss and the filter on one value.)

    Targets are explicit copies of the networks (sharing the normalisers); update them with
    :meth:`update_targets` (``polyak = 0.95`` is baselines', i.e. TorchRL's ``tau = 0.05``).

    Why this class and not TorchRL's ``DDPGLoss``: the same method composed from TorchRL's pieces
    (``DDPGLoss(delay_actor=True, delay_value=True)`` + :class:`ClippedTD0Estimator` +
    :class:`ActionL2Loss` + :class:`QFilteredBCLoss` in a :class:`CombinedLoss`, ``SoftUpdate``;
    docs/guide.md) gives the same updates (``tests/objectives/test_torchrl_equivalence.py``) but
    is slower per update (docs/performance.md, "The loss: GoalDDPGLoss against the TorchRL
    composition"). The pieces cannot share work: the action penalty and the BC term each run the
    actor again (TorchRL's actor loss does not expose ``pi(s)``) and the Q-filter asks the critic
    through a parameter swap, where this class computes ``pi(s)`` and ``Q(s, pi(s))`` once for the
    actor loss, the penalty, the filter and BC.
    Training is update-bound (docs/performance.md), so the recipe keeps this class.

    Args:
        actor: a :class:`~torchrl_demo.modules.GoalActor`.
        critic: a :class:`~torchrl_demo.modules.GoalCritic`.

    Keyword Args:
        gamma: discount.
        target_range: ``(lo, hi)`` to clip the critic targets to, e.g.
            ``value_bounds(reward_fn.reward_range, gamma)``; None: no clipping.
        action_l2: weight of the action penalty.
        polyak: default coefficient of :meth:`update_targets`.
        lambda_rl: weight of the RL part of the actor loss (paper: 1e-3 with demos, 1 without).
        lambda_bc: weight of the behaviour-cloning sum over demo rows; None (default): 1 / N_D
            (the paper's; 1 with ``bc_reduction="mean"``); 0: no BC term and no demo mask needed.
        q_filter: clone only demo rows where ``Q(s, a) > Q(s, pi(s))``.
        q_filter_margin: clone where ``Q(s, a) + margin > Q(s, pi(s))`` (0: the paper's filter).
        q_filter_return: the filter's value of a demo action is ``max(Q(s, a), G)``, ``G`` the demonstration's
            own discounted return from ``s`` under the row's goal (``return_to_go``, written by
            ``HERSampler(return_gamma=gamma)``): a demonstration that goes on to reach the goal is cloned
            where the critic rates the actor below what the demonstration achieved, however the critic rates
            the demonstration's single action (as self-imitation learning's ``max(R - V, 0)``).
        bc_reduction: "sum" over the accepted demo rows (paper) or "mean" over them.

    Examples:
        >>> import torch
        >>> from torchrl_demo.modules import make_actor_critic
        >>> from torchrl_demo.objectives import GoalDDPGLoss
        >>> from torchrl_demo.testing import PointGoalEnv  # observation 3, goal 2, action 2 in [-1, 1]
        >>> _, actor, critic = make_actor_critic(3, 2, -torch.ones(2), torch.ones(2), hidden=(8,))
        >>> loss = GoalDDPGLoss(actor, critic, lambda_bc=0.0, target_range=(-10.0, 0.0))  # DDPG+HER, no BC
        >>> out = loss(PointGoalEnv(num_envs=4).rollout(10, break_when_any_done=False).reshape(-1))
        >>> sorted(key for key in out.keys() if key.startswith("loss_"))
        ['loss_actor', 'loss_value']
    """

    @dataclass
    class _AcceptedKeys:
        """Keys read by the loss.

        Attributes:
            observation: the observation entry (``next`` is prepended for ``s_{t+1}``).
            desired_goal: the goal entry, read at ``t`` and under ``next``.
            action: the action taken at ``t``.
            reward: reward of the transition.
            terminated: true terminal states (no bootstrap); truncation is ignored on purpose.
            is_demo: bool mask of demonstration rows (read unless ``lambda_bc == 0``).
            return_to_go: the demo rows' discounted returns ``[B, 1]`` (read with ``q_filter_return``).
            value_target: the critic targets ``y_t`` ``[B, 1]``, if the batch has them (e.g.
                computed by :meth:`value_target` for several batches at once, as
                :func:`~torchrl_demo.trainers.update` does); otherwise computed here.
        """

        observation: NestedKey = "observation"
        desired_goal: NestedKey = "desired_goal"
        action: NestedKey = "action"
        reward: NestedKey = ("next", "reward")
        terminated: NestedKey = ("next", "terminated")
        is_demo: NestedKey = "is_demo"
        value_target: NestedKey = "value_target"
        return_to_go: NestedKey = "return_to_go"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(
        self,
        actor: GoalActor,
        critic: GoalCritic,
        *,
        gamma: float = 0.98,
        target_range: tuple[float, float] | None = None,
        action_l2: float = 1.0,
        polyak: float = 0.95,
        lambda_rl: float = 1.0,
        lambda_bc: float | None = None,
        q_filter: bool = True,
        q_filter_margin: float = 0.0,
        q_filter_return: bool = False,
        bc_reduction: Reduction = "sum",
    ):
        super().__init__()
        if not 0.0 < gamma < 1.0:
            raise ValueError(f"GoalDDPGLoss: gamma must be in (0, 1), got {gamma!r}.")
        if action_l2 < 0:
            raise ValueError(f"GoalDDPGLoss: action_l2 must be >= 0, got {action_l2!r}.")
        self._set_deprecated_ctor_keys()
        self.actor = actor
        self.critic = critic
        self.target_actor = actor.target_copy()
        self.target_critic = critic.target_copy()
        self.gamma = float(gamma)
        self.target_range = check_target_range(target_range, "GoalDDPGLoss")
        self.action_l2 = float(action_l2)
        if not 0.0 <= polyak <= 1.0:
            raise ValueError(f"GoalDDPGLoss: polyak must be in [0, 1], got {polyak!r}.")
        self.polyak = float(polyak)
        if lambda_rl < 0 or (lambda_bc is not None and lambda_bc < 0) or lambda_rl == lambda_bc == 0:
            raise ValueError(
                f"GoalDDPGLoss: lambda_rl and lambda_bc must be >= 0 (lambda_bc may be None: 1/N_D) and not both 0, "
                f"got {lambda_rl!r}, {lambda_bc!r}."
            )
        self.lambda_rl, self.q_filter = float(lambda_rl), bool(q_filter)
        self.lambda_bc = None if lambda_bc is None else float(lambda_bc)
        if bc_reduction not in ("sum", "mean"):
            raise ValueError(f"GoalDDPGLoss: bc_reduction must be 'sum' or 'mean', got {bc_reduction!r}.")
        self.bc_reduction = bc_reduction
        if q_filter_margin < 0:
            raise ValueError(f"GoalDDPGLoss: q_filter_margin must be >= 0, got {q_filter_margin!r}.")
        self.q_filter_margin = float(q_filter_margin)
        if q_filter_return and not q_filter:
            raise ValueError("GoalDDPGLoss: q_filter_return changes the Q-filter; it needs q_filter=True.")
        self.q_filter_return = bool(q_filter_return)

    @property
    def uses_bc(self) -> bool:
        """True unless ``lambda_bc == 0``: then there is no BC term and batches need no ``is_demo``."""
        return self.lambda_bc != 0

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @property
    def in_keys(self) -> list:
        """Entries :meth:`forward` reads."""
        k = self.tensor_keys
        keys = [
            k.observation,
            k.desired_goal,
            k.action,
            self._next(k.observation),
            self._next(k.desired_goal),
            k.reward,
            k.terminated,
        ]
        return keys + ([k.is_demo] if self.uses_bc else []) + ([k.return_to_go] if self.q_filter_return else [])

    def _next(self, key: NestedKey) -> tuple:
        return ("next",) + ((key,) if isinstance(key, str) else tuple(key))

    def value_target(self, td: TensorDictBase) -> torch.Tensor:
        """``y_t`` for each row, shape ``[B, 1]`` (no gradient)."""
        k = self.tensor_keys
        with torch.no_grad():
            obs_next = td.get(self._next(k.observation))
            goal_next = td.get(self._next(k.desired_goal))
            # clipped double Q: the smallest of the target critics' values (one critic: itself)
            q_next = self.target_critic(obs_next, goal_next, self.target_actor(obs_next, goal_next)).amin(-1, keepdim=True)
            reward = td.get(k.reward).reshape(q_next.shape)
            not_terminal = (~td.get(k.terminated).reshape(q_next.shape).bool()).to(q_next.dtype)
            target = reward + self.gamma * not_terminal * q_next
            if self.target_range is not None:
                target = target.clamp(*self.target_range)
        return target

    def actor_terms(self, td: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        """``(pi(s), Q(s, pi(s)))`` with the critic's parameters detached; both ``[B, ...]``."""
        k = self.tensor_keys
        obs, goal = td.get(k.observation), td.get(k.desired_goal)
        pi = self.actor(obs, goal)
        frozen = {name: p.detach() for name, p in self.critic.named_parameters()}
        q_pi = functional_call(self.critic, frozen, (obs, goal, pi), strict=False).amin(-1, keepdim=True)
        return pi, q_pi

    def forward(self, td: TensorDictBase) -> TensorDict:
        k = self.tensor_keys
        if not self.uses_critic:  # plain behaviour cloning: no critic to train or to ask
            pi = self.actor(td.get(k.observation), td.get(k.desired_goal))
            out = self._bc_terms(td, pi, None, None)
            return TensorDict(out, batch_size=[])
        target = td.get(k.value_target, None)
        if target is None:
            target = self.value_target(td)
        q = self.critic(td.get(k.observation), td.get(k.desired_goal), td.get(k.action))
        # one MSE per critic, summed (TD3); with one critic the plain MSE
        loss_value = (target - q).pow(2).mean() if q.shape[-1] == 1 else (target - q).pow(2).mean(0).sum()
        q = q.amin(-1, keepdim=True)  # what the filter and the diagnostics compare: the pessimistic value
        pi, q_pi = self.actor_terms(td)
        scaled = (pi - self.actor.scale.center) / self.actor.scale.half_range
        out = {
            "loss_value": loss_value,
            "loss_actor": self.lambda_rl * (-q_pi.mean() + self.action_l2 * scaled.pow(2).mean()),
            "q_value": q.detach().mean(),
            "q_pi": q_pi.detach().mean(),
            "target_value": target.mean(),
        }
        if self.uses_bc:
            out.update(self._bc_terms(td, pi, q.detach(), q_pi.detach()))
        return TensorDict(out, batch_size=[])

    @property
    def uses_critic(self) -> bool:
        """False only for plain BC (``lambda_rl == 0`` without Q-filter): then :meth:`forward`
        returns ``loss_bc`` alone and the critic is neither trained nor evaluated."""
        return self.lambda_rl > 0 or (self.uses_bc and self.q_filter)

    def _bc_terms(self, td, pi, q, q_pi) -> dict:
        k = self.tensor_keys
        demo = demo_mask(
            td, k.is_demo, f"GoalDDPGLoss(lambda_bc={self.lambda_bc})", hint="pass lambda_bc=0 to train without demonstrations"
        )
        returns = None
        if self.q_filter_return:
            returns = td.get(k.return_to_go, None)
            if returns is None:
                raise KeyError(
                    f"GoalDDPGLoss(q_filter_return=True): the batch has no {k.return_to_go!r} entry; sample the demo "
                    "rows with HERSampler(return_gamma=gamma)."
                )
            returns = returns.reshape(q.shape)[demo].to(q.dtype)
        out = q_filtered_bc(
            pi[demo],
            td.get(k.action)[demo],
            None if q is None else q[demo],
            None if q_pi is None else q_pi[demo],
            lambda_bc=self.lambda_bc,
            use_q_filter=self.q_filter,
            reduction=self.bc_reduction,
            margin=self.q_filter_margin,
            demo_return=returns,
        )
        out["demo_rows"] = demo.sum().to(torch.float32)
        return out

    @torch.no_grad()
    def update_targets(self, polyak: float | None = None) -> None:
        """``target <- polyak * target + (1 - polyak) * online`` for actor and critic weights."""
        polyak = self.polyak if polyak is None else polyak
        if not 0.0 <= polyak <= 1.0:
            raise ValueError(f"update_targets: polyak must be in [0, 1], got {polyak!r}.")
        for online, target in ((self.actor.net, self.target_actor.net), (self.critic.net, self.target_critic.net)):
            for p, tp in zip(online.parameters(), target.parameters()):
                tp.lerp_(p, 1.0 - polyak)
