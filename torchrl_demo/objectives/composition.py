"""Pieces that make TorchRL's own ``DDPGLoss`` the paper's (baselines ``her``) DDPG with demos.

TorchRL's ``DDPGLoss(delay_actor=True, delay_value=True)`` with a :class:`ClippedTD0Estimator`
and ``SoftUpdate(tau=0.05)`` is baselines' critic; these pieces add the rest:

- :class:`ActionL2Loss`: the actor's action penalty ``mean (pi / max_u)^2``;
- :class:`CombinedLoss`: several losses on one batch, with named ``loss_*`` terms weighted
  (``lambda_rl`` on ``loss_actor`` and ``loss_action_l2``) instead of a hand-written sum;
- :func:`tie_target_buffers`: TorchRL's target networks hold a *copy* of every buffer
  (in-network normaliser statistics), which ``SoftUpdate`` never updates (it moves parameters
  only); this makes the targets read the online buffers, as baselines' target networks share the
  normaliser.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torchrl.modules import ValueOperator
from torchrl.objectives import DDPGLoss, LossModule, SoftUpdate

from torchrl_demo.objectives.bc import QFilteredBCLoss
from torchrl_demo.objectives.targets import ClippedTD0Estimator

__all__ = ["ActionL2Loss", "CombinedLoss", "tie_target_buffers", "torchrl_method_loss"]


class ActionL2Loss(LossModule):
    """``loss_action_l2 = weight * mean_{rows, dims} ((pi(s) - center) / half_range)^2``.

    baselines ``her``'s ``action_l2 * mean(square(pi / max_u))``, generalised to asymmetric
    bounds: ``center = (high + low) / 2``, ``half_range = (high - low) / 2`` (for ``[-u, u]`` it is
    exactly ``pi / u``). The gradient reaches the actor only.

    Args:
        actor_network: module writing ``action`` from the observation entries.

    Keyword Args:
        low, high: the action bounds (tensors or numbers broadcastable to the action).
        weight: the penalty's weight (baselines: ``action_l2 = 1.0``).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl_demo.objectives import ActionL2Loss
        >>> pi = TensorDictModule(torch.tanh, in_keys=["observation"], out_keys=["action"])  # pi = 0 here
        >>> ActionL2Loss(pi, low=0.0, high=2.0)(TensorDict(observation=torch.zeros(4, 2), batch_size=[4]))["loss_action_l2"]
        tensor(1.)
    """

    @dataclass
    class _AcceptedKeys:
        """Keys read by the loss.

        Attributes:
            action: the actor's output key.
        """

        action: NestedKey = "action"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(self, actor_network: TensorDictModule, *, low, high, weight: float = 1.0):
        super().__init__()
        low, high = torch.as_tensor(low, dtype=torch.float32), torch.as_tensor(high, dtype=torch.float32)
        if low.shape != high.shape or not bool((high > low).all()):
            raise ValueError(
                f"ActionL2Loss: bounds must have one shape and high > low, got low={low.tolist()}, high={high.tolist()}."
            )
        if not weight >= 0:
            raise ValueError(f"ActionL2Loss: weight must be >= 0, got {weight!r}.")
        self._set_deprecated_ctor_keys()
        self.actor_network = actor_network
        self.register_buffer("center", (high + low) / 2)
        self.register_buffer("half_range", (high - low) / 2)
        self.weight = float(weight)

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @property
    def in_keys(self) -> list:
        """Entries :meth:`forward` reads."""
        return list(self.actor_network.in_keys)

    def forward(self, td: TensorDictBase) -> TensorDict:
        pi = self.actor_network(td.select(*self.actor_network.in_keys).copy()).get(self.tensor_keys.action)
        scaled = (pi - self.center) / self.half_range
        return TensorDict({"loss_action_l2": self.weight * scaled.pow(2).mean()}, batch_size=[])


class CombinedLoss(LossModule):
    """Runs ``losses`` on the same batch and merges their outputs; ``weights`` scales named terms.

    ``CombinedLoss([ddpg, action_l2, bc], weights={"loss_actor": 1e-3, "loss_action_l2": 1e-3})``
    returns every entry of the three outputs, with ``loss_actor`` and ``loss_action_l2``
    multiplied by ``lambda_rl = 1e-3``: the paper's ``lambda_rl * J_RL + lambda_bc * L_BC`` with
    the critic loss unweighted. As with any TorchRL loss, back-propagate the sum of its ``loss_*``
    entries. Each loss gets its own shallow copy of the batch (TorchRL losses write into it).

    Two losses writing the same entry, or a weight naming no ``loss_*`` entry of the output, is
    an error (nothing is silently overwritten or ignored).

    Args:
        losses: the ``LossModule`` s, run in order, each on its own shallow copy of the batch.

    Keyword Args:
        weights: ``{"loss_<name>": weight}`` (>= 0) for the terms to scale; the others keep weight 1.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl_demo.objectives import ActionL2Loss, CombinedLoss
        >>> pi = TensorDictModule(torch.tanh, in_keys=["observation"], out_keys=["action"])
        >>> loss = CombinedLoss([ActionL2Loss(pi, low=0.0, high=2.0)], weights={"loss_action_l2": 1e-3})
        >>> loss(TensorDict(observation=torch.zeros(4, 2), batch_size=[4]))["loss_action_l2"]
        tensor(0.0010)
    """

    def __init__(self, losses: Sequence[LossModule], *, weights: Mapping[str, float] | None = None):
        super().__init__()
        losses = list(losses)
        if not losses or not all(isinstance(loss, LossModule) for loss in losses):
            raise TypeError(f"CombinedLoss: losses must be a non-empty list of LossModules, got {losses!r}.")
        weights = dict(weights or {})
        for key, w in weights.items():
            if not key.startswith("loss_") or not float(w) >= 0:
                raise ValueError(f"CombinedLoss: weights must map loss_* entries to numbers >= 0, got {key!r}: {w!r}.")
        self.losses = torch.nn.ModuleList(losses)
        self.weights = {key: float(w) for key, w in weights.items()}

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @property
    def in_keys(self) -> list:
        """Entries the losses read."""
        return list(dict.fromkeys(k for loss in self.losses for k in loss.in_keys))

    def forward(self, td: TensorDictBase) -> TensorDict:
        out: dict = {}
        for loss in self.losses:
            for key, value in loss(td.copy()).items():
                if key in out:
                    raise KeyError(f"CombinedLoss: {type(loss).__name__} writes {key!r}, which another loss wrote too.")
                out[key] = value
        missing = set(self.weights) - set(out)
        if missing:
            raise KeyError(f"CombinedLoss: weights for {sorted(missing)} but no loss returns them (got {sorted(out)}).")
        for key, w in self.weights.items():
            out[key] = w * out[key]
        return TensorDict(out, batch_size=[])


def tie_target_buffers(loss: LossModule) -> LossModule:
    """Makes each ``target_<name>_params`` of a TorchRL loss read the *online* buffers.

    ``DDPGLoss(delay_actor=True, delay_value=True)`` clones every parameter and buffer into its
    target parameters; ``SoftUpdate`` then moves only the parameters, so buffers such as the
    running statistics of an in-network normaliser stay frozen at their value when the loss was
    built. After this call a target buffer *is* its online buffer (shared storage: the updates
    of the normaliser are seen at once, as baselines' target networks share the normaliser).
    Call it once the loss is on its device (``.to()`` makes new buffer tensors, which unties
    them) and before its first forward (the loss caches its target parameters).

    Args:
        loss: a TorchRL loss with ``target_<name>_params`` (e.g. ``DDPGLoss(..., delay_actor=True,
            delay_value=True)``); ``ValueError`` if none of them holds a buffer.

    Returns:
        ``loss`` itself.
    """
    tied = 0
    for name, _ in list(loss.named_children()):
        if not (name.startswith("target_") and name.endswith("_params")):
            continue
        # through _modules: getattr on a target warns until a target updater is attached
        target, source = loss._modules[name], loss._modules[name[len("target_") :]]
        for key, value in source.items(True, True):
            if not isinstance(value, torch.nn.Parameter):
                target.set(key, value)
                tied += 1
    if not tied:
        raise ValueError(f"tie_target_buffers: {type(loss).__name__} has no target parameters holding buffers.")
    return loss


def torchrl_method_loss(
    policy,
    critic,
    *,
    action_low,
    action_high,
    gamma: float = 0.98,
    target_range: tuple[float, float] | None = None,
    lambda_rl: float = 1e-3,
    action_l2: float = 1.0,
    tau: float = 0.05,
    **bc_kwargs,
):
    """The paper's method on TorchRL's own ``DDPGLoss`` (the composition docs/guide.md spells out):
    ``DDPGLoss(delay_actor=True, delay_value=True)`` with tied target buffers, a
    :class:`~torchrl_demo.objectives.ClippedTD0Estimator` (``gamma``, ``target_range``), the action
    penalty and :class:`~torchrl_demo.objectives.QFilteredBCLoss` (``bc_kwargs``), weighted by
    :class:`CombinedLoss` (``lambda_rl`` on the RL actor terms).

    Args:
        policy: the actor as a ``TensorDictModule`` writing ``action``.
        critic: a module ``(observation, desired_goal, action) -> Q``, wrapped in a ``ValueOperator``.

    Keyword Args:
        action_low, action_high: the action bounds of the penalty (:class:`ActionL2Loss`).
        gamma: the discount of the TD(0) targets.
        target_range: ``(lo, hi)`` the targets are clipped to (:func:`~torchrl_demo.objectives.value_bounds`).
        lambda_rl: the weight of ``loss_actor`` and ``loss_action_l2``.
        action_l2: the penalty's own weight.
        tau: ``SoftUpdate``'s ``tau`` (baselines' polyak 0.95 is 0.05).
        **bc_kwargs: go to :meth:`QFilteredBCLoss.from_loss_module` (``lambda_bc``, ``q_filter``, ...).

    Returns:
        ``(loss, ddpg, updater)``: the combined loss, its ``DDPGLoss`` and a ``SoftUpdate(ddpg, tau=tau)``.
    """
    value = ValueOperator(critic, in_keys=["observation", "desired_goal", "action"])
    ddpg = tie_target_buffers(DDPGLoss(policy, value, delay_actor=True, delay_value=True))
    ddpg.make_value_estimator(ClippedTD0Estimator, gamma=gamma, value_network=ddpg.actor_critic, target_range=target_range)
    loss = CombinedLoss(
        [
            ddpg,
            ActionL2Loss(policy, low=action_low, high=action_high, weight=action_l2),
            QFilteredBCLoss.from_loss_module(ddpg, **bc_kwargs),
        ],
        weights={"loss_actor": lambda_rl, "loss_action_l2": lambda_rl},
    )
    return loss, ddpg, SoftUpdate(ddpg, tau=tau)
