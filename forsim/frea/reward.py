"""FREA's adversarial CBV reward (``frea/gym_carla/envs/carla_env.py::_get_scenario_reward``,
``envs/utils.py::get_CBV_ego_reward``).

``r = clip(d_t - d_{t+1}, -c, c) + bonus [d_{t+1} < radius] - penalty [the CBV hit anything but the AV]``,
``d`` the distance [m] from the CBV to the AV's goal point (:func:`forsim.frea.observation.goal_point`),
each measured at its own step (the goal moves on with the AV), as CARLA's ``goal_CBV_dis`` is. Reaching
the goal ends the CBV's episode (FREA: success).

Where the port differs from CARLA: highway-env only flags that a vehicle crashed, not with whom; a CBV
collision counts as one with the AV when the AV crashed in the same step and the two boxes are within
``av_contact`` [m] of each other after it.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch

from forsim.checks import check
from forsim.frea.checks import reward_problems


@dataclass(frozen=True)
class FREAReward:
    """The constants of ``cfg.algo.reward``: ``progress_clip`` c [m], ``goal_radius`` [m], ``goal_bonus``,
    ``collision_penalty``, ``av_contact`` [m]."""

    progress_clip: float = 1.0
    goal_radius: float = 2.0
    goal_bonus: float = 15.0
    collision_penalty: float = 15.0
    av_contact: float = 0.5

    def __post_init__(self) -> None:
        check(reward_problems(dataclasses.asdict(self)))

    def reached(self, next_distance: torch.Tensor, present: torch.Tensor) -> torch.Tensor:
        """``[...]`` bool: the CBV (still ``present`` after the step) is within ``goal_radius`` of the goal."""
        return present & (next_distance < self.goal_radius)

    def __call__(self, distance: torch.Tensor, next_distance: torch.Tensor, present: torch.Tensor,
                 collision: torch.Tensor, hit_av: torch.Tensor) -> torch.Tensor:
        """The reward ``[...]`` of each transition.

        Args:
            distance, next_distance: ``d_t``, ``d_{t+1}`` [m]; present: the CBV is in the next Scene (else
                no progress term); collision: the CBV crashed in the step; hit_av: with the AV.
        """
        progress = (distance - next_distance).clamp(-self.progress_clip, self.progress_clip) * present
        return (progress + self.goal_bonus * self.reached(next_distance, present)
                - self.collision_penalty * (collision & ~hit_av))
