"""Centre-agent rollout paradigms (paper Sec. III-B; docs/architecture.md).

Each branch of the forward simulation starts by following its own t=0 candidate (the branch's
*reference*). What happens afterwards is the paradigm:

| paradigm            | re-plans | physics      | candidate followed after each virtual re-plan        |
|---------------------|----------|--------------|------------------------------------------------------|
| perfect_tracking    | no       | none         | the reference, its points taken as the states        |
| trajectory_tracking | no       | PID + bicycle| the reference (RIFT / PDM-Closed)                    |
| max_likelihood      | yes      | PID + bicycle| the highest-score new candidate                      |
| mode_consistent     | yes      | PID + bicycle| the new candidate with the reference's index         |
| aligned (ForSim)    | yes      | PID + bicycle| the new candidate with least time-aligned ADE to ref |

``replan_period`` [s] is the virtual step: the centre re-plans (if it does) and the other agents are
re-predicted (``others=stepwise``) every ``replan_period``; it is a multiple of ``dt``, so the paradigms
that never re-plan keep it too (it times the stepwise prediction of the other agents).

A paradigm only *selects*; the loop that featurizes, plans and propagates is ``forward.py``. A new
paradigm is one subclass of ``CenterParadigm`` declaring ``replans`` and ``physics`` (and ``select`` if it
re-plans), plus ``conf/rollout/<name>.yaml`` with its ``_target_``, ``name`` and ``replan_period``.

Time alignment: trajectory point ``k`` of a plan made at frame ``p`` is due at frame ``p + k + 1``.
A re-plan at frame ``f`` (``elapsed = f`` frames after t=0) therefore lines its point ``j`` up with the
reference's point ``f + j``.
"""

from __future__ import annotations

import abc

import torch


def _argmax_valid(logits: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """``[..., G] -> [...]``: index of the highest valid logit (0 if none is valid)."""
    return torch.where(valid, logits, torch.full_like(logits, -torch.inf)).argmax(-1)


class CenterParadigm(abc.ABC):
    """What the forward simulation asks of a centre paradigm; a subclass declares, as class attributes:

    - ``replans``: whether the planner is called at the virtual steps after t=0, ``select`` then
      picking the candidate to follow (a re-planning subclass must define ``select``);
    - ``physics``: whether the centre's states come from PID + bicycle tracking the followed plan
      (else the reference's own points are the states: no controller, no re-plan).

    ``replan_period`` [s] is the virtual step (a multiple of ``dt``); ``name`` is the config's
    (``rollout.name``: logs, errors), the class's name where the paradigm is built directly.
    """

    @property
    @abc.abstractmethod
    def replans(self) -> bool: ...

    @property
    @abc.abstractmethod
    def physics(self) -> bool: ...

    def __init__(self, replan_period: float = 0.5, name: str | None = None) -> None:
        self.replan_period = float(replan_period)
        self.name = name or type(self).__name__

    def __init_subclass__(cls, **kwargs) -> None:
        super().__init_subclass__(**kwargs)
        if getattr(cls, "replans", None) is True and cls.select is CenterParadigm.select:
            raise TypeError(f"{cls.__name__} re-plans: it must define select()")

    def select(self, logits: torch.Tensor, valid: torch.Tensor, candidates: torch.Tensor,
               reference: torch.Tensor, reference_index: torch.Tensor, elapsed: int) -> torch.Tensor:
        """Index ``[...]`` of the new candidate to follow (re-planning paradigms only).

        logits, valid: ``[..., G]`` scores of the candidates planned at the branch's virtual state;
        candidates: ``[..., G, T, 6]`` those candidates in the world frame; reference: ``[..., T, 6]``
        the branch's t=0 candidate (world frame); reference_index: ``[...]`` its index at t=0;
        elapsed: frames since t=0 (the reference's point ``elapsed`` is due when the new point 0 is).
        """
        raise NotImplementedError(f"{type(self).__name__} does not re-plan")

    def __repr__(self) -> str:
        return f"{type(self).__name__}(replan_period={self.replan_period})"


class PerfectTracking(CenterParadigm):
    replans, physics = False, False


class TrajectoryTracking(CenterParadigm):
    replans, physics = False, True


class MaxLikelihood(CenterParadigm):
    replans, physics = True, True

    def select(self, logits, valid, candidates, reference, reference_index, elapsed):
        return _argmax_valid(logits, valid)


class ModeConsistent(CenterParadigm):
    replans, physics = True, True

    def select(self, logits, valid, candidates, reference, reference_index, elapsed):
        # The reference's own index; if that reference line vanished at the virtual state (e.g. no
        # left lane any more), fall back to the most likely candidate rather than an invalid one.
        keep = valid.gather(-1, reference_index.unsqueeze(-1)).squeeze(-1)
        return torch.where(keep, reference_index, _argmax_valid(logits, valid))


def aligned_ade(candidates: torch.Tensor, reference: torch.Tensor, elapsed: int) -> torch.Tensor:
    """Time-aligned ADE ``[..., G]`` between new candidates ``[..., G, T, 6]`` planned ``elapsed``
    frames after the reference ``[..., T, 6]`` was: the reference's remaining points
    ``reference[elapsed:]`` against each candidate's first ``T - elapsed`` points (world frame)."""
    T = reference.shape[-2]
    n = T - elapsed
    if n <= 0:
        raise ValueError(f"elapsed={elapsed} frames leaves no reference points (horizon {T})")
    ref = reference[..., elapsed:, :2].unsqueeze(-3)  # [..., 1, n, 2]
    return torch.linalg.vector_norm(candidates[..., :n, :2] - ref, dim=-1).mean(-1)


class Aligned(CenterParadigm):
    replans, physics = True, True

    def select(self, logits, valid, candidates, reference, reference_index, elapsed):
        ade = aligned_ade(candidates, reference, elapsed)
        return torch.where(valid, ade, torch.full_like(ade, torch.inf)).argmin(-1)
