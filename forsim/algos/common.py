"""Pieces shared by the fine-tuning losses: the categorical policy over candidates, the group-relative
clipped surrogate (RIFT / GRPO), the acting rule, and what a loss needs from the trainer (``Need``).

Shapes: ``b`` rows (one per valid (real step, CBV slot)), ``G`` candidates per row, ``D`` = d_model.
The policy over one row's candidates is the categorical ``log_softmax`` of the ScoreHead's logits over
the valid candidates; invalid ones are masked with ``MASKED_LOGIT`` (probability exactly 0).
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.modules import ProbabilisticActor
from torchrl.objectives import LossModule

from forsim.models.planner import MASKED_LOGIT, ScoreHead

__all__ = [
    "ScoreLogits",
    "GroupClipLoss",
    "masked_log_softmax",
    "categorical_kl",
    "categorical_entropy",
    "group_surrogate",
    "masked_mean",
    "Need",
    "select_action",
    "make_actor",
    "score_head_of",
]


class Need(StrEnum):
    """What a loss needs the trainer to add to the collected rows before the replay buffer; each loss
    declares its set as the class attribute ``needs`` (``forsim.finetune.FineTuner.rows`` adds them in
    this order)."""

    TEACHER = "teacher"  # teacher_index / teacher_reward: the IDM + MOBIL teacher (cfg.algo.teacher)
    REF_LOGITS = "ref_logits"  # the frozen pre-trained ScoreHead's logits on the same query
    ADVANTAGE = "advantage"  # torchrl's GAE, the loss's value_estimator, on the time-ordered batch
    RETURNS = "returns"  # the loss's compute_returns (torchrl's reward2go) on the time-ordered batch
    GROUP_ADVANTAGE = "group_advantage"  # forward-simulated returns of every candidate, group-normalised


def score_head_of(policy: nn.Module) -> ScoreHead:
    """The trainable part of a policy: ``planner.score_head`` for a ``Planner``, a ``ScoreHead`` as is."""
    head = policy if isinstance(policy, ScoreHead) else getattr(policy, "score_head", None)
    if not isinstance(head, ScoreHead):
        raise TypeError(f"expected a Planner (with .score_head) or a ScoreHead, got {type(policy).__name__}")
    return head


def masked_log_softmax(logits: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """``[..., G]`` log-probabilities of the categorical over the valid candidates (invalid: ~-1e8)."""
    return logits.masked_fill(~valid, MASKED_LOGIT).log_softmax(-1)


def masked_mean(x: torch.Tensor, mask: torch.Tensor, dim: int | None = None) -> torch.Tensor:
    """Mean of ``x`` over the ``mask`` entries (along ``dim``, or all); 0 where nothing is masked in."""
    x = torch.where(mask, x, torch.zeros_like(x))
    if dim is None:
        return x.sum() / mask.sum().clamp_min(1)
    return x.sum(dim) / mask.sum(dim).clamp_min(1)


def categorical_kl(logp: torch.Tensor, logq: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Exact ``KL(p || q) = sum_i p_i (log p_i - log q_i)`` over the valid candidates: ``[..., G] -> [...]``."""
    terms = logp.exp() * (logp - logq)
    return torch.where(valid, terms, torch.zeros_like(terms)).sum(-1)


def categorical_entropy(logp: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """``-sum_i p_i log p_i`` over the valid candidates: ``[..., G] -> [...]``."""
    terms = -logp.exp() * logp
    return torch.where(valid, terms, torch.zeros_like(terms)).sum(-1)


def group_surrogate(
    log_ratio: torch.Tensor, advantage: torch.Tensor, clip_epsilon: float, dual_clip: float | None = None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per-candidate clipped surrogate ``psi(rho, A)`` of the paper's Eq. (rift_loss), elementwise.

    ``psi = min(rho A, clip(rho, 1 - eps, 1 + eps) A)``, and with a dual clip ``c``, for ``A < 0``:
    ``max(psi, c A)`` (bounds the loss of a candidate whose ratio exploded while its advantage is
    negative). Returns ``psi``, the clipped mask (``rho`` outside ``1 +- eps``) and the dual-clip
    mask (``A < 0`` and ``c A`` is the active bound).
    """
    ratio = log_ratio.exp()
    clipped_ratio = ratio.clamp(1.0 - clip_epsilon, 1.0 + clip_epsilon)
    psi = torch.minimum(ratio * advantage, clipped_ratio * advantage)
    clipped = (ratio - 1.0).abs() > clip_epsilon
    if dual_clip is None:
        return psi, clipped, torch.zeros_like(clipped)
    bound = dual_clip * advantage
    dual = (advantage < 0) & (bound > psi)
    psi = torch.where(advantage < 0, torch.maximum(psi, bound), psi)
    return psi, clipped, dual


def select_action(logits: torch.Tensor, valid: torch.Tensor, sample: bool,
                  generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """The acting rule: the candidate executed by a CBV. ``logits, valid [..., G]`` ->
    ``action [...]`` int64 and its log-probability ``[...]``. ``sample``: draw from the categorical
    (PPO, REINFORCE, RS, RTR: on-policy gradient estimators need it); otherwise the highest score
    (RIFT, GRPO, SFT, IL: greedy, as the planner is deployed)."""
    logp = masked_log_softmax(logits, valid)
    if sample:
        flat = logp.reshape(-1, logp.shape[-1]).exp()
        action = torch.multinomial(flat, 1, generator=generator).view(logp.shape[:-1])
    else:
        action = logp.argmax(-1)
    return action, logp.gather(-1, action.unsqueeze(-1)).squeeze(-1)


class ScoreLogits(nn.Module):
    """The ScoreHead as a two-input module for ``TensorDictModule``: ``query [b, G, D]``,
    ``valid [b, G]`` -> ``logits [b, G]`` (``MASKED_LOGIT`` where invalid)."""

    def __init__(self, head: ScoreHead):
        super().__init__()
        self.head = head

    def forward(self, query: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        return self.head(query, valid)


def make_actor(policy: nn.Module, query_key="query", valid_key="valid", action_key="action") -> ProbabilisticActor:
    """torchrl actor: ``(query, valid) -> logits -> Categorical -> action`` (the candidate index in
    ``[0, G)``) plus ``"action_log_prob"`` (``return_log_prob``; tensordict 0.15's non-aggregated
    log-prob key), from the policy's ScoreHead. Sampling follows torchrl's exploration type
    (``RANDOM``: sample, ``DETERMINISTIC``: the mode, i.e. the argmax)."""
    module = TensorDictModule(ScoreLogits(score_head_of(policy)), in_keys=[query_key, valid_key], out_keys=["logits"])
    return ProbabilisticActor(module, in_keys=["logits"], out_keys=[action_key],
                              distribution_class=torch.distributions.Categorical, return_log_prob=True)


# The reference-KL term of a group loss: "rift", RIFT's grpo_trainer.py (F.kl_div(log pi, pi_ref, reduction="none")
# averaged over the valid (row, candidate) pairs: KL(pi_ref || pi) / G); "exact", KL(pi || pi_ref) per row, averaged.
KL_FORMS = ("rift", "exact")


class GroupClipLoss(LossModule):
    """Group-relative clipped policy loss over every candidate of a CBV's group (RIFT, GRPO).

    ``L = -mean_rows( (1/G_valid) sum_{i valid} psi(rho_i, A_i) ) + kl_coef * KL term``
    with ``rho_i = pi(i | s) / pi_old(i | s)``; rows without a valid candidate are left out. The KL term
    (:data:`KL_FORMS`): ``kl="exact"``, ``mean_rows KL(pi || pi_ref)``; ``kl="rift"``, RIFT's
    ``mean_{valid (row, i)} pi_ref_i (log pi_ref_i - log pi_i)``, i.e. ``KL(pi_ref || pi) / G_valid``.

    Keys (``set_keys`` renames them): ``query [b, G, D]``, ``valid [b, G]``, ``old_logits [b, G]``,
    ``group_advantage [b, G]`` and, when ``kl_coef > 0``, ``ref_logits [b, G]``.
    Output: ``loss_objective`` (and ``loss_kl``), plus diagnostics ``clip_fraction``,
    ``dual_clip_fraction``, ``ratio_mean / ratio_min / ratio_max``, ``kl_old`` (exact KL(pi_old || pi)),
    ``kl_ref`` (exact KL(pi || pi_ref), when ref_logits are given), ``entropy``, ``advantage_std``.
    """

    @dataclass
    class _AcceptedKeys:
        query: str = "query"
        valid: str = "valid"
        old_logits: str = "old_logits"
        ref_logits: str = "ref_logits"
        group_advantage: str = "group_advantage"

    default_keys = _AcceptedKeys
    needs = frozenset({Need.GROUP_ADVANTAGE})

    def __init__(self, policy: nn.Module, clip_epsilon: float = 0.2, dual_clip: float | None = None,
                 kl_coef: float = 0.0, kl: str = "exact"):
        super().__init__()
        if dual_clip is not None and dual_clip <= 1.0:
            raise ValueError(f"dual_clip={dual_clip}: the dual-clip constant c must be > 1")
        if kl not in KL_FORMS:
            raise ValueError(f"kl={kl!r}: one of {', '.join(KL_FORMS)}")
        self.score_head = score_head_of(policy)
        self.clip_epsilon, self.dual_clip, self.kl_coef = float(clip_epsilon), dual_clip, float(kl_coef)
        self.kl = kl

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        k = self.tensor_keys
        valid = tensordict.get(k.valid).bool()
        logits = self.score_head(tensordict.get(k.query), valid)
        logp = masked_log_softmax(logits, valid)
        logp_old = masked_log_softmax(tensordict.get(k.old_logits), valid).detach()
        adv = tensordict.get(k.group_advantage).detach()
        log_ratio = torch.where(valid, logp - logp_old, torch.zeros_like(logp))
        psi, clipped, dual = group_surrogate(log_ratio, adv, self.clip_epsilon, self.dual_clip)
        rows = valid.any(-1)
        objective = masked_mean(psi, valid, dim=-1)  # (1/G) sum_i over the valid candidates
        out = TensorDict(loss_objective=-masked_mean(objective, rows))
        ref = tensordict.get(k.ref_logits, None)
        if ref is not None:
            ref_logp = masked_log_softmax(ref, valid).detach()
            kl_ref = categorical_kl(logp, ref_logp, valid)
            if self.kl_coef > 0 and self.kl == "exact":
                out["loss_kl"] = self.kl_coef * masked_mean(kl_ref, rows)
            elif self.kl_coef > 0:  # RIFT's F.kl_div(log pi, pi_ref), elementwise, averaged over the valid candidates
                elementwise = ref_logp.exp() * (ref_logp - logp)
                out["loss_kl"] = self.kl_coef * masked_mean(elementwise, valid)
            out["kl_ref"] = masked_mean(kl_ref, rows).detach()
        elif self.kl_coef > 0:
            raise KeyError(f"kl_coef={self.kl_coef} needs the frozen reference policy's logits under {k.ref_logits!r}")
        with torch.no_grad():
            ratio = log_ratio.exp()
            out["clip_fraction"] = masked_mean(clipped.float(), valid)
            out["dual_clip_fraction"] = masked_mean(dual.float(), valid)
            out["ratio_mean"] = masked_mean(ratio, valid)
            out["ratio_max"] = torch.where(valid, ratio, -torch.inf).max() if valid.any() else ratio.new_ones(())
            out["ratio_min"] = torch.where(valid, ratio, torch.inf).min() if valid.any() else ratio.new_ones(())
            out["kl_old"] = masked_mean(categorical_kl(logp_old, logp, valid), rows)
            out["entropy"] = masked_mean(categorical_entropy(logp, valid), rows)
            out["advantage_std"] = adv[valid].std() if valid.sum() > 1 else adv.new_zeros(())
        return out
