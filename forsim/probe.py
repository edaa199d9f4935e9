"""How far fine-tuning moved the policy, measured on a fixed probe set of held-out real states.

The probe set is drawn once per run seed: ``budget.probe.episodes`` episodes of the
closed-loop world (the run's real domain, ``world``) (``cfg.env``, its own IDM drivers) on the ``"probe"`` episode seeds
(:func:`forsim.demos.episode_seeds`: disjoint from the driving logs', collection's and evaluation's),
one state per decision step, and as centre every vehicle within ``budget.pretrain.radius`` of the AV
(where CBVs are chosen), at most ``budget.probe.states`` (state, vehicle) pairs drawn with a fixed
generator. Every row of a seed is measured on the same states.

Only the scoring head changes in fine-tuning, so the planner's decoder output (``query [M, G, D]``) on
the probe pairs is computed once; each measurement is then one ScoreHead call. Per iteration:

- ``probe/kl_to_il`` [nats]: mean over pairs of the exact ``KL(pi || pi_IL)`` between the current and
  the pre-trained categorical over the valid candidates;
- ``probe/greedy_changed`` [fraction]: pairs whose highest-score candidate differs from the
  pre-trained policy's;
- ``probe/entropy`` [nats]: mean entropy of the current policy.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

import torch

from forsim.algos.common import categorical_entropy, categorical_kl, masked_log_softmax
from forsim.budget import stage_problems
from forsim.checks import check
from forsim.device import module_device
from forsim.models.planner import Planner

log = logging.getLogger(__name__)


@dataclass
class ProbeSet:
    """The pre-trained policy's view of the probe pairs: ``query [M, G, D]``, ``valid [M, G]`` and the
    pre-trained log-probabilities ``ref_logp [M, G]``."""

    query: torch.Tensor
    valid: torch.Tensor
    ref_logp: torch.Tensor

    @classmethod
    @torch.no_grad()
    def from_cfg(cls, cfg: Any, pretrained: Planner) -> ProbeSet:
        from forsim.demos import episode_seeds, world_logs
        from forsim.features import featurize
        from forsim.pretrain import make_samples

        p = cfg.budget.probe
        check(stage_problems("probe", p))
        seeds = episode_seeds("probe", int(cfg.seed), int(p.episodes))
        logs = world_logs(cfg, seeds, float(p.duration), progress=False)  # the real domain's own drivers
        pairs = make_samples(logs, 1, radius=float(cfg.budget.pretrain.radius))
        generator = torch.Generator().manual_seed(int(cfg.seed))
        pairs = pairs[torch.randperm(len(pairs), generator=generator, device=generator.device)[: int(p.states)]]
        was_training = pretrained.training
        pretrained.eval()
        # The logs are the host's; the probe's queries live with the planner (cfg.device).
        features = featurize(logs["scene"][pairs[:, 0]], pairs[:, 1], cfg.model).to(module_device(pretrained))
        out = pretrained(features)
        pretrained.train(was_training)
        query, valid = out["query"].flatten(1, 2), out["valid"].flatten(1)
        keep = valid.any(-1)
        query, valid = query[keep], valid[keep]
        log.info("probe set: %d (state, vehicle) pairs from %d episodes", len(query), len(seeds))
        return cls(query, valid, masked_log_softmax(pretrained.score_head(query, valid), valid))

    def __len__(self) -> int:
        return len(self.query)

    @torch.no_grad()
    def measure(self, planner: Planner) -> dict[str, float]:
        """``probe/kl_to_il``, ``probe/greedy_changed``, ``probe/entropy`` of ``planner``'s scoring head."""
        logp = masked_log_softmax(planner.score_head(self.query, self.valid), self.valid)
        return {
            "probe/kl_to_il": float(categorical_kl(logp, self.ref_logp, self.valid).mean()),
            "probe/greedy_changed": float((logp.argmax(-1) != self.ref_logp.argmax(-1)).float().mean()),
            "probe/entropy": float(categorical_entropy(logp, self.valid).mean()),
        }
