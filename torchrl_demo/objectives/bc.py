"""Behaviour cloning on demonstrations, with the Q-filter of Nair et al. (2018).

The math lives in three pure functions (:func:`q_filter`, :func:`bc_loss`, :func:`q_filtered_bc`);
:class:`QFilteredBCLoss` wraps them as a TorchRL ``LossModule`` that composes with TorchRL's
``DDPGLoss`` / ``TD3Loss`` (same actor and value networks), and
:class:`~torchrl_demo.objectives.GoalDDPGLoss` calls :func:`q_filtered_bc` on the values it has
already computed.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule

__all__ = ["q_filter", "bc_loss", "q_filtered_bc", "QFilteredBCLoss"]

Reduction = Literal["sum", "mean"]


def q_filter(q_demo_action: torch.Tensor, q_policy_action: torch.Tensor, margin: float = 0.0) -> torch.Tensor:
    """``1[Q(s, a_demo) + margin > Q(s, pi(s))]`` per row (bool, no gradient): clone the demonstrator
    only where the critic rates its action above the actor's (paper, eq. "Q-Filter"; ``margin=0``);
    a ``margin > 0`` also clones where the actor's value exceeds the demonstrator's by less than it.

    Args:
        q_demo_action: ``Q(s, a_demo)``, ``[B]`` or ``[B, ...]``.
        q_policy_action: ``Q(s, pi(s))``, the same shape.
        margin: >= 0.

    Returns:
        A bool tensor ``[B]`` (a row of several values is kept if any of them passes).

    Examples:
        >>> import torch
        >>> from torchrl_demo.objectives import q_filter
        >>> q_filter(torch.tensor([[-3.0], [-5.0]]), torch.tensor([[-4.0], [-4.0]]))
        tensor([ True, False])
    """
    if q_demo_action.shape != q_policy_action.shape:
        raise ValueError(
            f"q_filter: Q(s, a) and Q(s, pi(s)) must have the same shape, got {tuple(q_demo_action.shape)} "
            f"and {tuple(q_policy_action.shape)}."
        )
    if margin < 0:
        raise ValueError(f"q_filter: margin must be >= 0, got {margin!r}.")
    keep = (
        q_demo_action.detach() + margin > q_policy_action.detach()
        if margin
        else (q_demo_action.detach() > q_policy_action.detach())
    )
    return keep.reshape(q_demo_action.shape[0], -1).any(-1)


def _squared_error(policy_action: torch.Tensor, demo_action: torch.Tensor) -> torch.Tensor:
    """``||pi(s_i) - a_i||^2`` per row, ``[B]``."""
    if policy_action.shape != demo_action.shape:
        raise ValueError(
            f"bc_loss: policy and demo actions must have the same shape, got {tuple(policy_action.shape)} and "
            f"{tuple(demo_action.shape)}."
        )
    return (policy_action - demo_action).pow(2).reshape(policy_action.shape[0], -1).sum(-1)


def bc_loss(policy_action: torch.Tensor, demo_action: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """``sum_i ||pi(s_i) - a_i||^2 * mask_i`` over the rows (a sum, as in the paper and baselines;
    weight it with ``1 / N_D`` to get a per-demo mean).

    Args:
        policy_action: ``pi(s_i)``, ``[B, ...]``.
        demo_action: ``a_i``, the same shape.
        mask: ``[B]`` (bool or float) rows to count; None: every row.

    Returns:
        A scalar tensor, with gradient to ``policy_action``.
    """
    per_row = _squared_error(policy_action, demo_action)
    if mask is not None:
        per_row = per_row * mask.to(per_row.dtype)
    return per_row.sum()


def demo_mask(td: TensorDictBase, key: NestedKey, owner: str, hint: str | None = None) -> torch.Tensor:
    """The flat bool ``is_demo`` mask of a batch; a clear error naming ``owner`` if it is missing."""
    demo = td.get(key, None)
    if demo is None:
        raise KeyError(
            f"{owner}: the batch has no demo mask {key!r} (torchrl_demo.data.DemoMixReplayBuffer writes it)"
            + (f"; {hint}." if hint else ".")
        )
    return demo.reshape(-1).bool()


def q_filtered_bc(
    policy_action: torch.Tensor,
    demo_action: torch.Tensor,
    q_demo_action: torch.Tensor | None,
    q_policy_action: torch.Tensor | None,
    *,
    lambda_bc: float | None = None,
    use_q_filter: bool = True,
    reduction: Reduction = "sum",
    margin: float = 0.0,
    demo_return: torch.Tensor | None = None,
) -> dict[str, torch.Tensor]:
    """The weighted BC term on demo rows only, and its detached diagnostics.

    ``loss_bc = lambda_bc * sum_i ||pi(s_i) - a_i||^2 * 1[Q(s_i, a_i) > Q(s_i, pi(s_i))]``
    (``reduction="sum"``, the paper and baselines) or ``lambda_bc * mean`` of the same over the
    accepted rows (``reduction="mean"``; 0 when none is accepted). The mask has no gradient.

    ``margin``: the filter's :func:`q_filter` margin (0: the paper's strict comparison).
    ``demo_return``: the demonstrations' own discounted returns from ``s_i``; the filter then compares
    ``max(Q(s_i, a_i), G_i)`` with ``Q(s_i, pi(s_i))`` (the diagnostics keep the critic's ``Q(s_i, a_i)``).

    ``lambda_bc=None`` (default) normalises per demo row once: ``1 / N_D`` (N_D = the demo rows
    given, the paper's weight) for the sum; 1 for the mean, which is already per row.

    Args:
        policy_action: ``pi(s_i)`` of the demo rows, ``[N_D, ...]``.
        demo_action: their demonstrated actions, the same shape.
        q_demo_action, q_policy_action: ``Q(s_i, a_i)`` and ``Q(s_i, pi(s_i))``; None without the filter.

    Keyword Args:
        lambda_bc: the weight (None: as above).
        use_q_filter: apply the Q-filter (False: every demo row is cloned).
        reduction: ``"sum"`` or ``"mean"``.
        margin: the filter's margin.
        demo_return: ``G_i`` of the demo rows, ``q_demo_action``'s shape (None: the critic's value alone).

    Returns:
        A dict: ``loss_bc`` (with gradient to ``policy_action`` only) and, detached, ``bc_accept``
        (fraction of demo rows the filter accepts; 1 without filter), ``bc_error`` (mean squared
        action error over all demo rows) and ``q_demo_minus_pi`` (mean ``Q(s, a) - Q(s, pi(s))``;
        only with Q values).
    """
    if reduction not in ("sum", "mean"):
        raise ValueError(f"q_filtered_bc: reduction must be 'sum' or 'mean', got {reduction!r}.")
    if lambda_bc is not None and lambda_bc < 0:
        raise ValueError(f"q_filtered_bc: lambda_bc must be >= 0, got {lambda_bc!r}.")
    n = policy_action.shape[0]
    if use_q_filter:
        if q_demo_action is None or q_policy_action is None:
            raise ValueError("q_filtered_bc: the Q-filter needs Q(s, a_demo) and Q(s, pi(s)).")
        demo_value = q_demo_action if demo_return is None else torch.maximum(q_demo_action, demo_return)
        keep = q_filter(demo_value, q_policy_action, margin)
    else:
        keep = torch.ones(n, dtype=torch.bool, device=policy_action.device)
    per_row = _squared_error(policy_action, demo_action)
    total = (per_row * keep.to(per_row.dtype)).sum()
    if lambda_bc is not None:
        weight = float(lambda_bc)
    else:  # one per-row normalisation: the mean has it already, so no second division by N_D
        weight = 1.0 / max(n, 1) if reduction == "sum" else 1.0
    if reduction == "mean":
        total = total / keep.sum().clamp_min(1)
    zero = policy_action.new_zeros(())
    with torch.no_grad():
        out = {
            "bc_accept": keep.float().mean() if n else zero,
            "bc_error": per_row.mean() if n else zero,
        }
        if q_demo_action is not None and q_policy_action is not None:
            out["q_demo_minus_pi"] = (q_demo_action - q_policy_action).mean() if n else zero
    return {"loss_bc": weight * total, **out}


class QFilteredBCLoss(LossModule):
    """Q-filtered behaviour cloning on the demo rows of a batch, as a TorchRL ``LossModule``.

    It reads the same ``actor_network`` and ``value_network`` as TorchRL's ``DDPGLoss`` or
    ``TD3Loss`` (TensorDictModules writing ``action`` and ``state_action_value``), so the
    paper's actor objective ``lambda_rl * J_RL + lambda_bc * L_BC`` is::

        ddpg = DDPGLoss(actor, critic, delay_actor=True, delay_value=True)  # or TD3Loss(...)
        bc = QFilteredBCLoss.from_loss_module(ddpg)  # lambda_bc = 1/N_D by default
        loss = CombinedLoss([ddpg, bc], weights={"loss_actor": lambda_rl})

    (docs/guide.md has the whole method: clipped TD(0) targets, the action penalty, soft updates.)

    Only rows with ``is_demo`` enter; the demo rows stay in the batch for the critic loss. The
    filter compares ``Q(s, a_demo)`` and ``Q(s, pi(s))`` from the *current* critic, strictly,
    without gradient; the critic's weights are detached, so ``loss_bc`` moves the actor only.

    TorchRL's ``TD3Loss`` keeps its twin critics' weights in ``qvalue_network_params`` (new
    tensors, not the module's): build the BC loss with :meth:`from_loss_module` (or pass
    ``value_params``) so that the filter asks the critics being trained; a row's Q is then the
    minimum over the critics (``q_reduce="first"``: the first, as TD3's actor loss uses).
    ``DDPGLoss`` shares the module's weights, so both ways are the same there.

    Args:
        actor_network: module writing ``action`` from the observation entries.
        value_network: module writing ``state_action_value`` from observation entries and ``action``.

    Keyword Args:
        lambda_bc: weight of the BC term; None (default): 1 / (demo rows in the batch), the paper's
            1/N_D, for ``reduction="sum"``, and 1 for ``"mean"`` (see :func:`q_filtered_bc`).
        q_filter: apply the Q-filter (False: plain BC on every demo row).
        reduction: "sum" (paper/baselines) or "mean" over the accepted rows.
        q_reduce: how Q values of stacked critics are reduced: "min" or "first".
        value_params: the critic weights to evaluate ``value_network`` with (e.g. a TorchRL loss's
            ``qvalue_network_params``, stacked over critics); None: the module's own.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.modules import ValueOperator
        >>> from torchrl_demo.modules import make_actor_critic
        >>> from torchrl_demo.objectives import QFilteredBCLoss
        >>> policy, _, critic = make_actor_critic(3, 2, -torch.ones(2), torch.ones(2), hidden=(8,))
        >>> bc = QFilteredBCLoss(policy, ValueOperator(critic, in_keys=["observation", "desired_goal", "action"]))
        >>> batch = TensorDict(observation=torch.randn(6, 3), desired_goal=torch.randn(6, 2), action=torch.rand(6, 2),
        ...                    is_demo=torch.tensor([True, True, False, False, False, False]), batch_size=[6])
        >>> bc(batch)["demo_rows"]  # the BC term counts the two demo rows only
        tensor(2.)
    """

    @dataclass
    class _AcceptedKeys:
        """Keys read and written by the loss.

        Attributes:
            action: the demonstrated action (input) and the actor's output key.
            state_action_value: the value network's output.
            is_demo: bool mask of the demonstration rows.
        """

        action: NestedKey = "action"
        state_action_value: NestedKey = "state_action_value"
        is_demo: NestedKey = "is_demo"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(
        self,
        actor_network: TensorDictModule,
        value_network: TensorDictModule,
        *,
        lambda_bc: float | None = None,
        q_filter: bool = True,
        reduction: Reduction = "sum",
        q_reduce: Literal["min", "first"] = "min",
        value_params: TensorDictBase | None = None,
    ):
        super().__init__()
        if lambda_bc is not None and lambda_bc < 0:
            raise ValueError(f"QFilteredBCLoss: lambda_bc must be >= 0 or None, got {lambda_bc!r}.")
        if reduction not in ("sum", "mean"):
            raise ValueError(f"QFilteredBCLoss: reduction must be 'sum' or 'mean', got {reduction!r}.")
        if q_reduce not in ("min", "first"):
            raise ValueError(f"QFilteredBCLoss: q_reduce must be 'min' or 'first', got {q_reduce!r}.")
        self._set_deprecated_ctor_keys()
        self.actor_network = actor_network
        self.value_network = value_network
        self.lambda_bc, self.use_q_filter, self.reduction, self.q_reduce = lambda_bc, bool(q_filter), reduction, q_reduce
        # not registered: these weights belong to (and are optimised through) the RL loss
        self.__dict__["value_params"] = value_params

    @classmethod
    def from_loss_module(cls, loss: LossModule, **kwargs) -> "QFilteredBCLoss":
        """The BC loss on the actor and critic(s) of a TorchRL ``DDPGLoss`` or ``TD3Loss``.

        (Not ``from_loss``: TorchRL's ``LossModule`` metaclass wraps every public method whose
        name ends in "loss" as a forward.)"""
        if hasattr(loss, "qvalue_network_params"):
            return cls(loss.actor_network, loss.qvalue_network, value_params=loss.qvalue_network_params, **kwargs)
        if hasattr(loss, "value_network_params"):
            return cls(loss.actor_network, loss.value_network, value_params=loss.value_network_params, **kwargs)
        raise TypeError(
            f"QFilteredBCLoss.from_loss_module: {type(loss).__name__} has neither value_network_params (DDPGLoss) nor "
            "qvalue_network_params (TD3Loss); build QFilteredBCLoss(actor_network, value_network) directly."
        )

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @property
    def in_keys(self) -> list:
        """Entries :meth:`forward` reads."""
        keys = list(self.actor_network.in_keys) + [self.tensor_keys.action, self.tensor_keys.is_demo]
        if self.use_q_filter:
            keys += [k for k in self.value_network.in_keys if k != self.tensor_keys.action]
        return list(dict.fromkeys(keys))

    def _q(self, td: TensorDictBase) -> torch.Tensor:
        """``Q(s, a)`` ``[B, 1]`` with the critic weights detached (reduced over stacked critics)."""
        params = self.value_params if self.value_params is not None else TensorDict.from_module(self.value_network)
        params = params.detach()
        stacked = [params[i] for i in range(params.batch_size[0])] if params.batch_dims else [params]
        values = []
        for p in stacked[: 1 if self.q_reduce == "first" else None]:
            with p.to_module(self.value_network):
                value = self.value_network(td.copy()).get(self.tensor_keys.state_action_value)
            values.append(value.reshape(value.shape[0], -1))
        return torch.stack(values).min(0).values

    def forward(self, td: TensorDictBase) -> TensorDict:
        k = self.tensor_keys
        demo = demo_mask(td, k.is_demo, "QFilteredBCLoss")
        demo_rows = td[demo]
        demo_action = demo_rows.get(k.action)
        pi = self.actor_network(demo_rows.select(*self.actor_network.in_keys).copy()).get(k.action)
        q_demo = q_pi = None
        if self.use_q_filter:
            with torch.no_grad():  # the mask has no gradient: build no graph for it
                q_demo = self._q(demo_rows)
                q_pi = self._q(demo_rows.copy().set(k.action, pi.detach()))
        out = q_filtered_bc(
            pi,
            demo_action,
            q_demo,
            q_pi,
            lambda_bc=self.lambda_bc,
            use_q_filter=self.use_q_filter,
            reduction=self.reduction,
        )
        out["demo_rows"] = demo.sum().to(pi.dtype)  # counted on the batch's device
        return TensorDict(out, batch_size=[])
