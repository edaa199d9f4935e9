"""Fine-tuning algorithms: one torchrl ``LossModule`` per ``algo=`` choice, and the rule-based teacher.

``make_loss(cfg.algo, planner)`` builds the configured loss from ``cfg.algo.loss`` (a ``_partial_``
node; None for ``il``: nothing is trained). What each loss needs the trainer to add to the collected
batch is its class attribute ``needs`` (a set of :class:`Need`), not found by name.
Every loss trains only ``planner.score_head`` (RIFT's ``pi_head``), plus the value net for ``ppo`` /
``rtr``; ``loss.parameters()`` are exactly those trainable parameters (give them to the optimiser).
A loss returns a TensorDict of scalar ``loss_*`` terms (the sum is what to back-propagate) and
diagnostics (no ``loss_`` prefix, detached).

========================  ===========================================================================
``algo``                  loss terms
========================  ===========================================================================
``rift`` RIFTLoss         ``loss_objective``: per-candidate ratio over the group, clip 0.2, dual clip 3
``grpo`` GRPOLoss         ``loss_objective`` (clip, no dual clip) + ``loss_kl`` = 0.2 x exact KL(pi||pi_ref)
``ppo`` PPOLoss           torchrl ``ClipPPOLoss``: ``loss_objective``, ``loss_critic``, ``loss_entropy``
``reinforce``             ``loss_objective`` = -mean(log pi(a) (G - mean G))
``sft`` SFTLoss           ``loss_sft`` = cross-entropy to ``teacher_index``
``rtr`` RTRLoss           5 x each PPO term (sparse reward) + ``loss_sft``
``rs`` RSLoss             REINFORCE on the return of ``sparse + 0.2 x teacher_reward``
``il``                    None (make_loss returns None; the loop skips fine-tuning)
========================  ===========================================================================

Data contract: the collected batch, a TensorDict with batch ``[b]``, one row per (real step, CBV
slot) that holds a CBV. G = n_ref x n_lon candidates, flattened reference-major from the planner's
``[R, Nl]`` (candidate ``i`` is reference ``i // n_lon``); D = d_model.

every algo
    ``"query" [b, G, D]`` float: the old planner's decoder output for the CBV (detached; the trainable
    ScoreHead recomputes the logits from it). ``"valid" [b, G]`` bool: the candidate's reference
    exists. ``"action" [b]`` int64: the executed candidate, in ``[0, G)``.
rift, grpo
    ``"old_logits" [b, G]``: the old policy's ScoreHead logits at collection.
    ``"group_advantage" [b, G]``: :func:`forsim.reward.group_advantage` of the forward-simulated
    returns of every candidate (named apart from torchrl's GAE ``"advantage" [b, 1]``).
    grpo also ``"ref_logits" [b, G]``: the frozen pre-trained ScoreHead's logits on the same query.
ppo, rtr (torchrl names)
    ``"action_log_prob" [b]``: log-probability of the sampled ``action`` under the old policy (what
    :func:`forsim.algos.common.make_actor` / ``select_action(sample=True)`` return).
    ``"embedding" [b, D]`` and ``("next", "embedding") [b, D]``: planner embeddings now and at the next
    real step (value net input and GAE bootstrap). ``("next", "reward")``, ``("next", "done")``,
    ``("next", "terminated")`` ``[b, 1]``: ``done`` ends a CBV tenure (terminated: collision, off-road,
    episode end; otherwise truncated: CBV released, slot reassigned, end of the collected window).
    ``loss.value_estimator(batch)`` (torchrl's GAE) then writes ``"advantage"``, ``"value_target"``,
    ``"state_value"`` ``[b, 1]``.
reinforce, rs
    ``("next", "reward")``, ``("next", "done")`` as above; ``loss.compute_returns(batch)`` writes
    ``"return" [b]``. rs also ``"teacher_reward" [b]`` (:func:`forsim.algos.teacher.teacher_reward`).
sft, rtr
    ``"teacher_index" [b]`` int64 (:func:`forsim.algos.teacher.teacher_candidate`; -1 = no label).

The value estimator and ``compute_returns`` run on the *time-ordered* collected batch (last batch dim
= time, e.g. ``[slots, T]``, or a flat ``[b]`` laid out tenure by tenure) before it goes into the replay
buffer, since mini-batches are sampled without order. The real-step reward in ``("next", "reward")`` is
``cfg.algo.step_reward`` (a reward config: dense for ppo / reinforce, sparse for rtr / rs); ``cfg.algo.act`` is the
acting rule in collection (``greedy`` or ``sample``, :func:`forsim.algos.common.select_action`).
"""

from __future__ import annotations

from typing import Any

from torch import nn

from forsim.algos.common import GroupClipLoss, Need, make_actor, select_action
from forsim.algos.grpo import GRPOLoss
from forsim.algos.ppo import PPOLoss, ValueNet
from forsim.algos.reinforce import REINFORCELoss
from forsim.algos.rift import RIFTLoss
from forsim.algos.rs import RSLoss
from forsim.algos.rtr import RTRLoss
from forsim.algos.sft import SFTLoss
from forsim.algos.teacher import Teacher, TeacherDecision, candidate_speed, teacher_candidate, teacher_reward

__all__ = [
    "GroupClipLoss", "RIFTLoss", "GRPOLoss", "PPOLoss", "ValueNet", "REINFORCELoss", "RSLoss", "RTRLoss",
    "SFTLoss", "Teacher", "TeacherDecision", "Need", "make_loss", "make_teacher", "make_actor", "select_action",
    "loss_needs", "uses_forward_simulation", "candidate_speed", "teacher_candidate", "teacher_reward",
]




def make_loss(cfg_algo: Any, planner: nn.Module):
    """The loss of ``cfg.algo``: its ``loss`` node (a ``_partial_`` constructor) given the planner, or None
    when the algo has none (``il``: nothing to train). PPO / RTR build their value net; reach it as
    ``loss.value_net``."""
    if cfg_algo.get("loss") is None:
        return None
    from hydra.utils import instantiate

    return instantiate(cfg_algo.loss, _convert_="all")(planner)


def make_teacher(cfg_algo: Any, horizon: int, dt: float) -> Teacher | None:
    """The IDM + MOBIL teacher of ``cfg.algo.teacher`` (sft, rtr, rs: ``conf/teacher/``), None for the
    other algos. ``horizon`` (``cfg.model.horizon``) steps of ``dt`` (``cfg.env.dt``) give the target speed."""
    if cfg_algo.get("teacher") is None:
        return None
    from hydra.utils import instantiate

    return instantiate(cfg_algo.teacher)(horizon=horizon, dt=dt)


def loss_needs(cfg_algo: Any) -> frozenset[Need]:
    """What the configured loss needs from the trainer (its class's ``needs``), without building it. A loss
    class that declares none (``algo=frea``'s torchrl ``ClipPPOLoss``, trained by its own stage) needs nothing."""
    if cfg_algo.get("loss") is None:
        return frozenset()
    from hydra.utils import get_class

    return getattr(get_class(cfg_algo.loss._target_), "needs", frozenset())


def uses_forward_simulation(cfg_algo: Any) -> bool:
    """Whether the algo scores candidates by forward simulation (reads ``cfg.rollout`` and ``cfg.others``)."""
    return Need.GROUP_ADVANTAGE in loss_needs(cfg_algo)
