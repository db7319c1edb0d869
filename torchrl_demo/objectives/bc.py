"""Behaviour cloning on demonstrations, with the Q-filter of Nair et al. (2018)."""

from __future__ import annotations

import torch

__all__ = ["q_filter", "bc_loss"]


def q_filter(q_demo_action: torch.Tensor, q_policy_action: torch.Tensor) -> torch.Tensor:
    """``1[Q(s, a_demo) > Q(s, pi(s))]`` per row (bool, no gradient): clone the demonstrator only
    where the critic rates its action above the actor's (paper, eq. "Q-Filter")."""
    if q_demo_action.shape != q_policy_action.shape:
        raise ValueError(
            f"q_filter: Q(s, a) and Q(s, pi(s)) must have the same shape, got {tuple(q_demo_action.shape)} "
            f"and {tuple(q_policy_action.shape)}."
        )
    return (q_demo_action.detach() > q_policy_action.detach()).reshape(q_demo_action.shape[0], -1).any(-1)


def bc_loss(policy_action: torch.Tensor, demo_action: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """``sum_i ||pi(s_i) - a_i||^2 * mask_i`` over the rows (a sum, as in the paper and baselines;
    weight it with ``1 / N_D`` to get a per-demo mean)."""
    if policy_action.shape != demo_action.shape:
        raise ValueError(
            f"bc_loss: policy and demo actions must have the same shape, got {tuple(policy_action.shape)} and "
            f"{tuple(demo_action.shape)}."
        )
    per_row = (policy_action - demo_action).pow(2).reshape(policy_action.shape[0], -1).sum(-1)
    if mask is not None:
        per_row = per_row * mask.to(per_row.dtype)
    return per_row.sum()
