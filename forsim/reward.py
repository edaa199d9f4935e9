"""Stepwise reward model, discounted returns and group-relative advantages (paper Sec. III-D).

The dense reward is RIFT's ``DenseRewardModel`` (docs/reference.md) evaluated per frame of a rollout;
the sparse one is its infraction penalty (:class:`DenseRewardModel`, :class:`SparseRewardModel`: a reward
config's ``_target_`` picks one). Both serve the virtual rollouts (forward simulation) and
the executed real transitions (``BatchedTrafficEnv``'s per-slot reward), so there is one implementation.

Lateral offset d and heading offset theta: in the forward simulation, as RIFT computes them
(``reward.lane_terms: reference``, the default), each candidate's own planned points against its own reference
line (RIFT's ``traj_evaluator.py`` ``get_ref_line_info``: the candidate of reference line r against line r only;
:func:`forsim.rollout.forward.reference_lane_offsets`), so a lane change is scored against the lane it heads to;
or (``lane_terms: closest``) the rollout's states against their closest lane (highway-env's
``get_closest_lane_index``), which makes a lane change cheaper. The executed real transitions have no candidate:
their d and theta are always to the closest lane. The velocity term's upper bound ``v_max`` is the closest lane's
speed limit (``reward.v_max: null``, the default: highway-env's roads are faster than CARLA's towns), or a fixed
bound (``reward.v_max=20``: RIFT's CARLA setting; an ablation row, ``sweep=ablations``).
"""

from __future__ import annotations

import abc
import dataclasses
import math
from dataclasses import dataclass

import torch

from forsim.checks import check
from forsim.reward_checks import reward_problems
from forsim.scene import AgentFeature as AF
from forsim.scene import wrap_to_pi


@dataclass(frozen=True)
class DenseWeights:
    """RIFT's dense reward weights; every one is a key of ``conf/reward/dense.yaml``."""

    collision: float = -20.0  # plus -|v|
    offroad: float = -5.0
    comfort: float = -0.8
    comfort_acc: float = 4.0
    comfort_yaw_acc: float = 4.0
    lane_alignment: float = 0.5
    velocity_alignment: float = 0.05
    centering: float = -0.6
    velocity: float = 0.1
    velocity_min: float = 3.0
    v_max: float | None = None  # [m/s] the velocity term's upper bound; None: the closest lane's speed limit
    time: float = -0.1


def dense_terms(
    speed: torch.Tensor,
    acc: torch.Tensor,
    yaw_acc: torch.Tensor,
    d: torch.Tensor,
    theta: torch.Tensor,
    v_max: torch.Tensor,
    collision: torch.Tensor,
    offroad: torch.Tensor,
    w: DenseWeights = DenseWeights(),
) -> dict[str, torch.Tensor]:
    """Each term of the dense reward, elementwise over any shape ``[...]``.

    speed [m/s], acc [m/s^2] (longitudinal), yaw_acc [rad/s^2], d [m] lateral offset and theta [rad]
    heading offset to the lane, v_max [m/s] the lane's speed limit, collision / offroad bool.
    """
    v = speed.abs()
    d = d.abs()
    theta = theta.abs()
    cos = torch.cos(theta)
    zero = torch.zeros_like(cos)
    return {
        "collision": collision.float() * (w.collision - v),
        "offroad": offroad.float() * w.offroad,
        "comfort": w.comfort * ((acc.abs() > w.comfort_acc).float() + (yaw_acc.abs() > w.comfort_yaw_acc).float()),
        "lane_alignment": w.lane_alignment * (torch.minimum(cos, zero)
                                              + w.velocity_alignment * torch.minimum(v * cos, zero)
                                              + 0.25 * (1.0 - theta / (math.pi / 2))),
        "centering": w.centering * (cos > 0.5).float() * (d - 0.05 / torch.exp(d - 0.5)),
        "velocity": w.velocity * torch.clamp(cos, min=0.0) * ((v > w.velocity_min) & (v < v_max)).float() * v,
        "time": w.time * ((v > 0) | (acc.abs() > 0)).float(),
    }


def sparse_terms(collision: torch.Tensor, offroad: torch.Tensor, collision_w: float = -15.0,
                 offroad_w: float = -15.0) -> dict[str, torch.Tensor]:
    """RIFT's sparse infraction reward, elementwise over ``[...]``."""
    return {"collision": collision.float() * collision_w, "offroad": offroad.float() * offroad_w}


def discounted_return(reward: torch.Tensor, collision: torch.Tensor, gamma: float) -> torch.Tensor:
    """``sum_t gamma^t r_t`` over the last dim ``[..., T] -> [...]``, summing up to and including the
    first collision frame and nothing after it (a crashed branch earns nothing more)."""
    T = reward.shape[-1]
    discount = gamma ** torch.arange(T, dtype=reward.dtype, device=reward.device)
    collided_before = torch.cumsum(collision.long(), dim=-1) - collision.long() > 0
    return (reward * discount * (~collided_before)).sum(-1)


def group_advantage(returns: torch.Tensor, valid: torch.Tensor, eps: float = 1e-5) -> torch.Tensor:
    """Group-relative advantage ``(r - mean) / (std + eps)`` over the valid candidates of each group.

    returns, valid: ``[..., G]``. The std is the population one, as RIFT's ``np.std`` (``traj_evaluator.py``
    ``get_grpo_advantage``, docs/reference.md). Invalid candidates get 0; a group with a single valid candidate gets
    0 too.
    """
    valid = valid.bool()
    # In float64: returns of ~50 with a spread of a few cm would otherwise lose zero mean to rounding.
    returns64 = returns.double()
    n = valid.sum(-1, keepdim=True).clamp(min=1)
    r = torch.where(valid, returns64, 0.0)
    mean = r.sum(-1, keepdim=True) / n
    var = ((r - mean) ** 2 * valid).sum(-1, keepdim=True) / n
    adv = (returns64 - mean) / (var.sqrt() + eps)
    return torch.where(valid & (n > 1), adv, 0.0).to(returns.dtype)


def kinematics_from_states(states: torch.Tensor, dt: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Speed, longitudinal acceleration and yaw acceleration of frames 1..T of a state sequence.

    states: ``[..., T+1, F]`` (AgentFeature layout, frame 0 = the start). Returns three ``[..., T]``.
    Acceleration is the finite difference of speed; yaw acceleration the second difference of yaw
    (0 at frame 1, where the yaw rate before the start is unknown).
    """
    speed = states[..., 1:, AF.SPEED]
    acc = (states[..., 1:, AF.SPEED] - states[..., :-1, AF.SPEED]) / dt
    yaw_rate = wrap_to_pi(states[..., 1:, AF.YAW] - states[..., :-1, AF.YAW], "atan2") / dt
    yaw_acc = torch.cat([torch.zeros_like(yaw_rate[..., :1]), torch.diff(yaw_rate, dim=-1) / dt], dim=-1)
    return speed, acc, yaw_acc


class RewardModel(abc.ABC):
    """The configured reward, built by ``hydra.utils.instantiate(cfg.reward)``: the subclass that the config's
    ``_target_`` names (``reward=dense``: :class:`DenseRewardModel`, ``reward=sparse``: :class:`SparseRewardModel`),
    each with its own weights and terms.

    ``step_reward`` gives the per-frame reward ``[..., T]`` and ``returns`` the discounted return
    that stops after the first collision. ``name`` is the config's (``reward.name``: it labels the closed-loop
    scalars), the class's name where it is built directly; ``lane_terms`` (:data:`forsim.reward_checks.LANE_TERMS`)
    what the forward simulation measures d and theta against (module docstring). A subclass declares
    ``weight_names`` (the keys of its weights, checked by :func:`forsim.reward_checks.reward_problems`) and
    ``terms``.
    """

    weight_names: tuple[str, ...] = ()

    def __init__(self, name: str | None = None, gamma: float = 0.98, lane_terms: str = "reference",
                 **weights: float) -> None:
        check(reward_problems({"gamma": gamma, "lane_terms": lane_terms, **weights}, weights=self.weight_names,
                              model=f"{type(self).__name__} (reward={name})" if name else type(self).__name__))
        self.name, self.gamma, self.lane_terms = name or type(self).__name__, float(gamma), lane_terms

    @abc.abstractmethod
    def terms(self, speed, acc, yaw_acc, d, theta, v_max, collision, offroad) -> dict[str, torch.Tensor]:
        """Each reward term ``[...]`` (see ``dense_terms``)."""

    def step_reward(self, speed, acc, yaw_acc, d, theta, v_max, collision, offroad) -> torch.Tensor:
        return sum(self.terms(speed, acc, yaw_acc, d, theta, v_max, collision, offroad).values())

    def returns(self, reward: torch.Tensor, collision: torch.Tensor) -> torch.Tensor:
        return discounted_return(reward, collision, self.gamma)


class DenseRewardModel(RewardModel):
    """RIFT's stepwise dense reward (``conf/reward/dense.yaml``): :func:`dense_terms` with :class:`DenseWeights`."""

    weight_names = tuple(f.name for f in dataclasses.fields(DenseWeights))

    def __init__(self, name: str | None = None, gamma: float = 0.98, lane_terms: str = "reference",
                 **weights: float) -> None:
        super().__init__(name, gamma, lane_terms, **weights)
        self.weights = DenseWeights(**weights)

    def terms(self, speed, acc, yaw_acc, d, theta, v_max, collision, offroad) -> dict[str, torch.Tensor]:
        if self.weights.v_max is not None:  # a fixed bound (RIFT's CARLA setting: 20 m/s) instead of the lane's
            v_max = torch.full_like(v_max, self.weights.v_max)
        return dense_terms(speed, acc, yaw_acc, d, theta, v_max, collision, offroad, self.weights)


class SparseRewardModel(RewardModel):
    """RIFT's sparse infraction reward (``conf/reward/sparse.yaml``): :func:`sparse_terms`; it ignores the
    kinematics and the lane terms."""

    weight_names = ("collision", "offroad")

    def __init__(self, name: str | None = None, gamma: float = 0.98, lane_terms: str = "reference",
                 **weights: float) -> None:
        super().__init__(name, gamma, lane_terms, **weights)
        self.weights = {"collision": weights.get("collision", -15.0), "offroad": weights.get("offroad", -15.0)}

    def terms(self, speed, acc, yaw_acc, d, theta, v_max, collision, offroad) -> dict[str, torch.Tensor]:
        return sparse_terms(collision, offroad, self.weights["collision"], self.weights["offroad"])


def transition_reward(model: RewardModel, scene, states: torch.Tensor, collision: torch.Tensor,
                      offroad: torch.Tensor, dt: float) -> torch.Tensor:
    """Per-frame reward ``[..., K]`` of agents moving through ``states [..., K + 1, >=4]`` (frame 0 =
    before the first move; x, y, yaw, speed first as in ``AgentFeature``) with per-frame flags
    ``collision, offroad [..., K]``, lane terms from ``scene``'s closest lanes. Used for the executed
    real transition of each CBV in ``BatchedTrafficEnv``. (``scene.lane_terms`` is the forward simulation's
    too; here the heading offset is wrapped by atan2, as it always has been in the real world.)"""
    speed, acc, yaw_acc = kinematics_from_states(states, dt)
    d, theta, v_max, _ = scene.lane_terms(states[..., 1:, :2], states[..., 1:, AF.YAW], theta_wrap="atan2")
    return model.step_reward(speed, acc, yaw_acc, d, theta, v_max, collision, offroad)
