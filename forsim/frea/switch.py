"""How feasibility enters FREA's PPO (``frea/scenario/scenario_policy/rl/fppo_adv.py``, ``fppo_rs.py``).

``feasibility_mode``:

- ``adv`` (FREA): not a penalty but a switch of advantages. ``A_h`` is GAE (torchrl's functional
  ``generalized_advantage_estimate``) on ``delta_h = V_h(s) - Q_hat(s')``, ``Q_hat = max(M, V_h(s'))``
  where the transition leaves a violated constraint (``h(s') < h(s)``, as FREA's code has it) and
  ``V_h(s')`` otherwise; ``A_r`` and ``A_h`` are each normalised, then (:func:`switched_advantage`)
  ``A = [V_h(s) > 0] A_h + [V_h(s) <= 0] ([V_h(s') <= 0] A_r + [V_h(s') > 0] A_h)``: outside the AV's
  largest feasible region, or leaving it, the CBV is pushed back towards it; inside, it is adversarial.
- ``rs``: reward shaping, ``r - clamp(V_h(s'), 0, scale) / scale`` where ``V_h(s') > 0``
  (:func:`shaped_reward`), advantage ``A_r``;
- ``none``: plain adversarial PPO on ``A_r``.

Tensors are ``[..., T, 1]`` with time the second-to-last dim, as torchrl's value functionals take them.
"""

from __future__ import annotations

import torch
from torchrl.objectives.value.functional import generalized_advantage_estimate

_EPS = 1e-5  # FREA's advantage normalisation epsilon


def feasibility_advantage(value: torch.Tensor, next_value: torch.Tensor, violated: torch.Tensor,
                          next_violated: torch.Tensor, done: torch.Tensor, gamma: float, lmbda: float,
                          unsafe: float) -> torch.Tensor:
    """``A_h [..., T, 1]``: GAE of ``delta_h = V_h(s) - Q_hat(s')`` (module docstring), cut where ``done``.

    ``value``, ``next_value``: ``V_h(s)``, ``V_h(s')``; ``violated``, ``next_violated``: the constraint at
    ``s`` and ``s'`` (bool); ``unsafe``: M."""
    q_hat = torch.where(violated & ~next_violated, next_value.clamp_min(unsafe), next_value)
    delta = value - q_hat
    zero = torch.zeros_like(delta)
    # With zero state values GAE's delta is its "reward": the recursion A_t = delta_t + gamma lmbda A_{t+1}.
    advantage, _ = generalized_advantage_estimate(gamma, lmbda, zero, zero, delta, done, done)
    return advantage


def normalize(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """``(x - mean) / (std + 1e-5)`` over the entries where ``mask`` (the others set to 0)."""
    picked = x[mask]
    if picked.numel() < 2:
        return torch.where(mask, x - picked.mean() if picked.numel() else x, torch.zeros_like(x))
    return torch.where(mask, (x - picked.mean()) / (picked.std() + _EPS), torch.zeros_like(x))


def switched_advantage(reward_adv: torch.Tensor, feasibility_adv: torch.Tensor, value: torch.Tensor,
                       next_value: torch.Tensor) -> torch.Tensor:
    """FREA's surrogate advantage from the (normalised) ``A_r`` and ``A_h`` and ``V_h(s)``, ``V_h(s')``."""
    inside, next_inside = value <= 0, next_value <= 0
    return torch.where(inside & next_inside, reward_adv, feasibility_adv)


def shaped_reward(reward: torch.Tensor, next_value: torch.Tensor, scale: float) -> torch.Tensor:
    """FREA-RS: ``reward - clamp(V_h(s'), 0, scale) / scale`` (nothing taken inside the feasible region)."""
    return reward - next_value.clamp(0.0, scale) / scale
