"""The virtual world's collision check (``forward.py``, step 5): the centre's bare box against the other agents'
boxes, those inflated as RIFT's trajectory evaluator inflates them (``collision=rift``, the default) or bare
(``collision=contact``).

RIFT (``traj_eval/traj_evaluator.py`` ``get_other_vehicle_rollout``, its constants in ``ego/pdm_lite/config.py``;
docs/reference.md): at forecast frame ``i`` of ``T``, an other vehicle moving at ``>= slow_speed`` has its half
length scaled by ``max(length_min, length_growth * i / T)`` and its half width by ``max(width_min,
width_growth * i / T)``, a slower one by ``slow_factor``; both then by ``ratio``. With RIFT's values (its default
call, ``near_lane_change=True``) a moving vehicle is 2.2 x as long (+2.75 m at each bumper of a 5 m car) and 1.1 x
as wide, growing to 1.43 x over the last quarter of the horizon: a virtual collision is a close cut-in or
tailgate, not contact alone. The centre agent's own box is not inflated (RIFT's ``track_propogate.py`` uses the
bare footprint).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch

from forsim.checks import check
from forsim.rollout.checks import collision_problems
from forsim.sim.collision import BOX_LENGTH, BOX_WIDTH


@dataclass(frozen=True)
class BoxInflation:
    """How the other agents' boxes grow in the virtual collision check (module docstring); every field is a key of
    ``conf/collision/<name>.yaml``. Factors scale the full length and width (RIFT scales half extents: the same)."""

    name: str = "rift"
    length_min: float = 2.0  # high_speed_min_extent_x_other_vehicle_lane_change
    length_growth: float = 1.2  # high_speed_min_extent_x_other_vehicle, x i / T
    width_min: float = 1.0  # high_speed_min_extent_y_other_vehicle
    width_growth: float = 1.3  # high_speed_extent_y_factor_other_vehicle, x i / T
    ratio: float = 1.1  # TrajEvaluator's bbox_inflation_ratio
    slow_speed: float = 1.0  # [m/s] extent_other_vehicles_bbs_speed_threshold
    slow_factor: float = 1.0  # slow_speed_extent_factor_ego

    def __post_init__(self) -> None:
        check(collision_problems(dataclasses.asdict(self)))

    @property
    def bare(self) -> bool:
        """Whether every box keeps its size at every frame (``collision=contact``)."""
        return (self.ratio == 1.0 and self.slow_factor == 1.0 and self.length_min == 1.0 and self.width_min == 1.0
                and self.length_growth <= 1.0 and self.width_growth <= 1.0)

    def factors(self, speed: torch.Tensor, frame: int, frames: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Length and width factors ``[...]`` of agents moving at ``speed [...]`` [m/s] at forecast frame ``frame``
        (0-based: the frame after ``frame + 1`` steps, RIFT's ``i``) of ``frames``."""
        progress = frame / frames
        fast = speed.abs() >= self.slow_speed
        length = torch.where(fast, max(self.length_min, self.length_growth * progress), self.slow_factor)
        width = torch.where(fast, max(self.width_min, self.width_growth * progress), self.slow_factor)
        return length * self.ratio, width * self.ratio

    def __call__(self, boxes: torch.Tensor, speed: torch.Tensor, frame: int, frames: int) -> torch.Tensor:
        """``boxes [..., 5]`` (x, y, yaw, length, width) of agents at ``speed [...]``, grown about their centres."""
        if self.bare:
            return boxes
        length, width = self.factors(speed, frame, frames)
        out = boxes.clone()
        out[..., BOX_LENGTH] = boxes[..., BOX_LENGTH] * length.to(boxes.dtype)
        out[..., BOX_WIDTH] = boxes[..., BOX_WIDTH] * width.to(boxes.dtype)
        return out


CONTACT = BoxInflation(name="contact", length_min=1.0, length_growth=0.0, width_min=1.0, width_growth=0.0,
                       ratio=1.0, slow_factor=1.0)
