"""FREA (Chen et al., CoRL 2024, "Feasibility-Guided Generation of Safety-Critical Scenarios with Reasonable
Adversariality"): the pure-RL row of Table I, ported from the authors' CARLA code (CurryChen77/FREA).

Its recipe replaces the driving logs, pre-training and fine-tuning of the other rows (``forsim.run``)::

    feasibility = feasibility_stage(cfg)               # AV transitions -> Q_h, V_h (cached by config hash)
    policy = frea_stage(cfg, feasibility, run_dir)     # PPO from scratch, feasibility-guided advantages
    evaluate_stage(cfg, policy, run_dir)               # the CBVs driven by tanh(mean), as every row

Modules: :mod:`~forsim.frea.observation` (what the networks see, the goal point, the constraint),
:mod:`~forsim.frea.feasibility` (HJ reachability model, offline training, cache), :mod:`~forsim.frea.switch`
(how feasibility enters the advantage: ``algo.feasibility_mode`` adv | rs | none), :mod:`~forsim.frea.reward`,
:mod:`~forsim.frea.policy` (Gaussian actor, critic, the env policy) and :mod:`~forsim.frea.ppo` (the trainer).
"""

from forsim.frea.feasibility import FeasibilityModel, feasibility_stage
from forsim.frea.ppo import frea_stage

__all__ = ["FeasibilityModel", "feasibility_stage", "frea_stage", "uses_frea"]


def uses_frea(cfg_algo) -> bool:
    """Whether the algo runs FREA's own stages instead of logs, pre-training and fine-tuning."""
    return cfg_algo.get("name") == "frea"
