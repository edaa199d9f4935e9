"""The rules of ``algo=frea``'s keys (``conf/algo/frea.yaml``, ``conf/feasibility/``) and its budget
(``budget.frea``). The stages check them where they start (the PPO trainer :class:`forsim.frea.ppo.FREATrainer`,
the feasibility fit :func:`forsim.frea.feasibility.train_feasibility`, the reward
:class:`forsim.frea.reward.FREAReward`); apart from FREA's modules, which import torch and torchrl, so that the
config check reads them at once (:mod:`forsim.checks`)."""

from __future__ import annotations

from forsim.checks import MISSING, Rules, is_whole, lookup

FEASIBILITY_MODES = ("adv", "rs", "none")  # algo.feasibility_mode (forsim.frea.switch says what each does)
BUDGET_COUNTS = ("iterations", "steps_per_iteration", "feasibility.steps", "feasibility.updates")


def feasibility_problems(f, key: str = "algo.feasibility") -> list[str]:
    """``algo.feasibility`` (the HJ-reachability model and its offline fit): the constraint's margin, the
    logging radius, the mini-batch, the discounts and the constraint's two values."""
    r = Rules(f, key)
    r.positive("delta")
    r.positive("radius")
    r.whole("batch_size")
    r.fraction("expectile")
    r.fraction("tau", closed=True)
    r.fraction("gamma")
    unsafe, safe = r.number("unsafe"), r.number("safe")
    if unsafe is not MISSING and safe is not MISSING and not safe <= 0 < unsafe:
        r.add(f"{r.key('unsafe')}={unsafe!r} and safe={safe!r}: the constraint h must be > 0 where violated and "
              "<= 0 elsewhere (the LFR is V_h <= 0)")
    return r.problems


def reward_problems(reward, key: str = "algo.reward") -> list[str]:
    """``algo.reward`` (:class:`forsim.frea.reward.FREAReward`): a goal radius > 0."""
    r = Rules(reward, key)
    r.positive("goal_radius")
    return r.problems


def algo_problems(cfg_algo, key: str = "algo") -> list[str]:
    """``cfg.algo`` of ``algo=frea``: the feasibility mode, the control limits, the goal and shaping scales, the
    GAE discounts, the reward (:func:`reward_problems`) and the feasibility model (:func:`feasibility_problems`)."""
    r = Rules(cfg_algo, key)
    r.one_of("feasibility_mode", FEASIBILITY_MODES)
    for name in ("control_limits.acceleration", "control_limits.steering", "goal_distance", "shaping_scale"):
        r.positive(name)
    for name in ("gae.gamma", "gae.lmbda"):
        r.fraction(name, closed=True)
    return (r.problems + reward_problems(lookup(cfg_algo, "reward"), f"{key}.reward")
            + feasibility_problems(lookup(cfg_algo, "feasibility"), f"{key}.feasibility"))


def budget_problems(budget, key: str = "budget.frea") -> list[str]:
    """``budget.frea``: its counts, and on ``world=torch`` (``budget.frea.torch``: each key null or absent keeps
    the one above) the worlds and counts there, the steps of an iteration shared evenly by the worlds."""
    r = Rules(budget, key)
    for name in BUDGET_COUNTS:
        r.whole(name)
    for name in (*BUDGET_COUNTS, "worlds"):
        r.whole(f"torch.{name}", nullable=True, optional=True)
    worlds, steps = lookup(budget, "torch.worlds"), lookup(budget, "torch.steps_per_iteration")
    steps = lookup(budget, "steps_per_iteration") if steps is None or steps is MISSING else steps
    if is_whole(worlds) and is_whole(steps) and steps % worlds:
        r.add(f"{key}.torch.steps_per_iteration={steps} is not a multiple of {key}.torch.worlds={worlds}: on "
              "world=torch the worlds collect the same number each")
    return r.problems


def frea_problems(cfg) -> list[str]:
    """Every rule of ``algo=frea``: its algo keys and its budget."""
    return algo_problems(lookup(cfg, "algo")) + budget_problems(lookup(cfg, "budget.frea"))
