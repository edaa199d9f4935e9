"""FREA (Chen et al., CoRL 2024, "Feasibility-Guided Generation of Safety-Critical Scenarios with Reasonable
Adversariality"): the pure-RL row of Table I, ported from the authors' CARLA code (CurryChen77/FREA).

Its recipe (``algo.recipe: frea``, :mod:`forsim.recipes`) replaces the driving logs, pre-training and fine-tuning of
the other rows (``forsim.run``)::

    feasibility = feasibility_stage(cfg)               # AV transitions -> Q_h, V_h (cached by config hash)
    policy = frea_stage(cfg, feasibility, run_dir)     # PPO from scratch, feasibility-guided advantages
    evaluate_stage(cfg, policy, run_dir)               # the CBVs driven by tanh(mean), as every row

Modules: :mod:`~forsim.frea.checks` (the rules of its keys and budget), :mod:`~forsim.frea.nets` (its MLPs),
:mod:`~forsim.frea.observation` (what the networks see, the goal point, the constraint),
:mod:`~forsim.frea.feasibility` (HJ reachability model, offline training, cache), :mod:`~forsim.frea.switch`
(how feasibility enters the advantage: ``algo.feasibility_mode`` adv | rs | none), :mod:`~forsim.frea.reward`,
:mod:`~forsim.frea.policy` (Gaussian actor, critic, the env policy) and :mod:`~forsim.frea.ppo` (the trainer).
"""

from __future__ import annotations

_EXPORTS = {"FeasibilityModel": "feasibility", "feasibility_stage": "feasibility", "frea_stage": "ppo"}


def __getattr__(name: str):
    # Lazy, so that the rules of FREA's keys (forsim.frea.checks) are read without importing torch and torchrl.
    if name in _EXPORTS:
        from importlib import import_module

        return getattr(import_module(f"forsim.frea.{_EXPORTS[name]}"), name)
    raise AttributeError(f"module 'forsim.frea' has no attribute {name!r}")


__all__ = ["FeasibilityModel", "feasibility_stage", "frea_stage"]
