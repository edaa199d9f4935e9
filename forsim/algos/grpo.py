"""GRPO over candidate groups: RIFT's per-candidate ratio and clip without the dual clip, minus
``kl_coef`` (0.2) x a KL to the frozen pre-trained policy.

The KL (``algo.loss.kl``): ``rift`` (the default), RIFT's ``grpo_trainer.py`` ``get_grpo_loss``:
``F.kl_div(log pi, pi_ref, reduction="none")``, i.e. ``pi_ref_i (log pi_ref_i - log pi_i)`` per candidate, averaged
with the objective over the valid candidates: ``KL(pi_ref || pi) / G``, the other direction and about G times
weaker than ``exact``: ``sum_i pi_i (log pi_i - log pi_ref_i)`` per row, averaged over rows (forsim's first
reading; DeepSeek's k3 estimator stands in for it only where the support cannot be enumerated).

Batch keys: ``query``, ``valid``, ``old_logits``, ``group_advantage`` (as RIFT) and
``ref_logits [b, G]``: the frozen pre-trained ScoreHead's logits on the same query.
"""

from __future__ import annotations

from torch import nn

from forsim.algos.common import GroupClipLoss, Need

__all__ = ["GRPOLoss"]


class GRPOLoss(GroupClipLoss):
    """``loss_objective = -E_s[(1/G) sum_i min(rho_i A_i, clip(rho_i) A_i)]``,
    ``loss_kl = kl_coef * KL term`` (module docstring), plus diagnostics (see :class:`GroupClipLoss`)."""

    needs = frozenset({Need.REF_LOGITS, Need.GROUP_ADVANTAGE})

    def __init__(self, policy: nn.Module, clip_epsilon: float = 0.2, dual_clip: float | None = None,
                 kl_coef: float = 0.2, kl: str = "rift"):
        super().__init__(policy, clip_epsilon=clip_epsilon, dual_clip=dual_clip, kl_coef=kl_coef, kl=kl)
