"""Other-agent rollout paradigms (paper Sec. III-C) and the two ways an agent moves in a branch.

The AV is one of the other agents.

| paradigm        | predictor calls               | how an agent moves                                   |
|-----------------|-------------------------------|------------------------------------------------------|
| constant_action | none                          | its current acceleration and steering held, bicycle  |
| single          | once, at t=0 (once per state) | follows that one prediction for the whole horizon    |
| stepwise        | at every virtual re-plan      | follows the newest prediction until the next re-plan |

Agents the predictor does not cover (beyond its K nearest neighbours of the centre agent), and agents
whose prediction has run out (a horizon longer than the predictor's), move by constant action, holding
the control of their last frame; ``forward.py`` counts and logs them.

What "constant action" holds is the paradigm's ``held`` (``others.held``, :data:`HELD_CONTROLS`):

- ``rift`` (the default): RIFT's constant action in highway-env's terms (:func:`rift_held_acceleration`). RIFT
  holds CARLA's (steer, throttle, brake) through PDM-Lite's bicycle, where a throttle t gives ``+0.563 t``
  m/s^2 and only a full brake (``brake`` cast to an integer) gives ``-4.95`` m/s^2: close to constant velocity.
  Here the IDM acceleration ``a`` is the command: throttle ``a / COMFORT_ACC_MAX`` clipped to [0, 1], a full
  brake where ``a <= COMFORT_ACC_MIN`` (IDM's comfortable deceleration, -5 m/s^2); the steering is held.
- ``acceleration``: each agent's current acceleration and steering held as they are (forsim's first reading of
  "constant action").

The other agents' ADE of each choice, at 1, 2 and 4 s: ``python -m forsim.bench fidelity others.held=...``
(docs/reference.md).

A new paradigm is one subclass of ``OthersParadigm`` declaring ``uses_predictor`` and ``repredicts``, plus
``conf/others/<name>.yaml`` with its ``_target_`` and ``name``.

Motion primitives (any leading dims, ``AgentFeature`` layout ``[..., F]``):

- ``held_action_step``: one bicycle step under a given (held) control, ``forsim.sim.step_agents``.
- ``follow_points``: the next frame is a trajectory point ``[x, y, cos, sin, vx, vy]``: position,
  heading and speed ``|(vx, vy)|`` taken from it; ``ACC`` / ``STEER`` are the bicycle controls that
  explain the step (``dv / dt`` and the steering of the yaw change), so featurized histories keep the
  same meaning as in the real world (the control applied in the step that led to the frame).
"""

from __future__ import annotations

import abc

import torch

from forsim.rollout.checks import HELD_CONTROLS
from forsim.scene import AgentFeature as AF
from forsim.scene import wrap_to_pi
from forsim.sim import HALF_LENGTH, MAX_STEERING_ANGLE, step_agents
from forsim.sim.traffic import COMFORT_ACC_MAX, COMFORT_ACC_MIN

RIFT_THROTTLE_ACC = 0.5633837  # [m/s^2] PDM-Lite's throttle_acceleration, per unit throttle (docs/reference.md)
RIFT_BRAKE_ACC = -4.952399  # [m/s^2] PDM-Lite's brake_acceleration, a full brake


class OthersParadigm(abc.ABC):
    """What the forward simulation asks of an other-agent paradigm; a subclass declares, as class
    attributes:

    - ``uses_predictor``: whether the agents follow the predictor (from one call at t=0, once per
      state), else they all move by constant action;
    - ``repredicts``: whether every live branch is re-predicted at each virtual step after t=0 (needs
      ``uses_predictor``).

    ``name`` is the config's (``others.name``: logs, errors), the class's name where the paradigm is built
    directly.
    """

    @property
    @abc.abstractmethod
    def uses_predictor(self) -> bool: ...

    @property
    @abc.abstractmethod
    def repredicts(self) -> bool: ...

    def __init__(self, name: str | None = None, held: str = "acceleration") -> None:
        if held not in HELD_CONTROLS:
            raise ValueError(f"others.held={held!r}: one of {', '.join(HELD_CONTROLS)}")
        self.name, self.held = name or type(self).__name__, held

    def held_acceleration(self, acc: torch.Tensor) -> torch.Tensor:
        """The acceleration [m/s^2] held under constant action by agents whose current one is ``acc [...]``."""
        return rift_held_acceleration(acc) if self.held == "rift" else acc

    def __init_subclass__(cls, **kwargs) -> None:
        super().__init_subclass__(**kwargs)
        if getattr(cls, "repredicts", None) is True and getattr(cls, "uses_predictor", None) is False:
            raise TypeError(f"{cls.__name__} re-predicts: it must use the predictor")

    def __repr__(self) -> str:
        return f"{type(self).__name__}(held={self.held!r})"


class ConstantAction(OthersParadigm):
    uses_predictor, repredicts = False, False


class SinglePrediction(OthersParadigm):
    uses_predictor, repredicts = True, False


class StepwisePrediction(OthersParadigm):
    uses_predictor, repredicts = True, True


def rift_held_acceleration(acc: torch.Tensor) -> torch.Tensor:
    """RIFT's held (throttle, brake) for agents whose IDM acceleration is ``acc [...]`` [m/s^2] (module docstring):
    ``RIFT_BRAKE_ACC`` where ``acc <= COMFORT_ACC_MIN`` (a full brake), else ``RIFT_THROTTLE_ACC`` times the
    throttle ``clip(acc / COMFORT_ACC_MAX, 0, 1)``."""
    throttle = (acc / COMFORT_ACC_MAX).clamp(0.0, 1.0)
    return torch.where(acc <= COMFORT_ACC_MIN, torch.full_like(acc, RIFT_BRAKE_ACC), RIFT_THROTTLE_ACC * throttle)


def held_action_step(agents: torch.Tensor, acc: torch.Tensor, steer: torch.Tensor, dt: float) -> torch.Tensor:
    """``[..., F]`` frame -> next frame under controls ``acc``, ``steer`` ``[...]`` (bicycle)."""
    return step_agents(agents, acc, steer, dt)


def follow_points(agents: torch.Tensor, points: torch.Tensor, dt: float) -> torch.Tensor:
    """``[..., F]`` frame -> next frame placed on trajectory points ``[..., 6]`` (see module docstring).

    The yaw stays continuous with the previous frame's (unwrapped) yaw.
    """
    yaw0, v0 = agents[..., AF.YAW], agents[..., AF.SPEED]
    yaw = yaw0 + wrap_to_pi(torch.atan2(points[..., 3], points[..., 2]) - yaw0)
    speed = torch.hypot(points[..., 4], points[..., 5])
    # Bicycle: yaw' = v sin(beta) / half_length, beta = atan(tan(steer) / 2).
    moving = v0.abs() > 1e-3
    sin_beta = torch.where(moving, (yaw - yaw0) / dt * HALF_LENGTH / torch.where(moving, v0, 1.0), 0.0)
    sin_beta = sin_beta.clamp(-0.999, 0.999)
    tan_beta = sin_beta / torch.sqrt(1 - sin_beta**2)
    steer = torch.atan(2 * tan_beta).clamp(-MAX_STEERING_ANGLE, MAX_STEERING_ANGLE)
    out = agents.clone()
    out[..., AF.X] = points[..., 0]
    out[..., AF.Y] = points[..., 1]
    out[..., AF.YAW] = yaw
    out[..., AF.SPEED] = speed
    out[..., AF.ACC] = (speed - v0) / dt
    out[..., AF.STEER] = steer
    return out
