"""FREA's CBV policy (``frea/gym_carla/net.py``, ``scenario_policy/rl/ppo.py``) and its critic.

The actor is an MLP ``24 -> hidden (ReLU) -> 2`` for the mean of a Gaussian with a state-independent
log-std (a parameter, initialised to ``log_std_init``), as a torchrl ``ProbabilisticActor``
(``IndependentNormal``, keys ``observation -> loc, scale -> action, action_log_prob``); the critic is an
MLP ``24 -> hidden -> 1`` as a ``ValueOperator`` (``observation -> state_value``).

:class:`FREAPolicy` drives ``BatchedTrafficEnv`` with ``cbv_control="direct"``: per occupied slot it builds the
observation (:func:`forsim.frea.observation.cbv_observation`), draws a raw action ``u [n, 2]`` and sends the
control ``clip(u * limits, -limits, limits)``, i.e. acceleration ``3 u0`` [m/s^2] and steering ``0.3 u1``
[rad]. Acting rules: ``sample`` (training: ``u`` from the Gaussian), ``greedy`` (evaluation: ``u =
tanh(mean)``, as FREA evaluates), ``random`` (the feasibility data: ``u`` uniform in ``[-1, 1]^2``).
It writes under ``"agents"`` (batch ``[n]``; ``[E, n]`` on the batched world): ``action [n, 2]`` (the control,
zeros for empty slots), ``observation [n, 24]``, ``raw_action [n, 2]`` and ``action_log_prob [n]`` (of ``u``
under the Gaussian).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.collectors import Collector
from torchrl.modules import ProbabilisticActor, ValueOperator
from torchrl.modules.distributions import IndependentNormal

from forsim.device import policy_call
from forsim.envs.batched import GROUP
from forsim.frea.nets import mlp
from forsim.frea.observation import cbv_observation, goal_point
from forsim.policy import scene_of

OBS_DIM = 24
ACTION_DIM = 2
ACTING_RULES = ("sample", "greedy", "random")


class GaussianHead(nn.Module):
    """``observation [..., 24] -> (loc [..., 2], scale [..., 2])``: MLP mean, state-independent std."""

    def __init__(self, hidden: Sequence[int], log_std_init: float = 0.0):
        super().__init__()
        self.mean = mlp(OBS_DIM, hidden, ACTION_DIM)
        self.log_std = nn.Parameter(torch.full((ACTION_DIM,), float(log_std_init)))

    def forward(self, observation: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        loc = self.mean(observation)
        return loc, self.log_std.exp().expand_as(loc)


def make_actor(hidden: Sequence[int], log_std_init: float = 0.0) -> ProbabilisticActor:
    head = TensorDictModule(GaussianHead(hidden, log_std_init), in_keys=["observation"], out_keys=["loc", "scale"])
    return ProbabilisticActor(head, in_keys=["loc", "scale"], out_keys=["action"], distribution_class=IndependentNormal,
                              return_log_prob=True, log_prob_key="action_log_prob")


def make_critic(hidden: Sequence[int]) -> ValueOperator:
    return ValueOperator(mlp(OBS_DIM, hidden, 1), in_keys=["observation"])


def collect(env, policy: nn.Module, steps: int) -> TensorDict:
    """``steps`` decision steps of ``env`` driven by ``policy`` (a torchrl ``Collector``; episodes reset as
    they end): the batch ``[steps]``."""
    collector = Collector(env, policy, frames_per_batch=steps, total_frames=steps,
                          auto_register_policy_transforms=False)
    try:
        return next(iter(collector))
    finally:
        collector.shutdown()


class FREAPolicy(nn.Module):
    """The CBV policy in closed loop (module docstring).

    Args: ``actor`` (:func:`make_actor`), ``limits`` ``(acceleration, steering)`` of the control,
    ``goal_distance`` [m] of the AV's goal point, ``mode`` one of ``ACTING_RULES``."""

    def __init__(self, actor: ProbabilisticActor, limits: Sequence[float], goal_distance: float, mode: str = "sample"):
        super().__init__()
        if mode not in ACTING_RULES:
            raise ValueError(f"acting rule {mode!r}: one of {ACTING_RULES}")
        self.actor, self.mode, self.goal_distance = actor, mode, float(goal_distance)
        self.register_buffer("limits", torch.tensor([float(x) for x in limits]))

    def observe(self, td: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        """``observation [*B, n, 24]`` of every slot and ``mask [*B, n]`` (slot holds a CBV); ``B`` the env's batch
        (``[E]`` for ``BatchedTrafficEnv``; ``[]`` for one world's observation)."""
        scene = scene_of(td)
        index = td[GROUP, "agent_index"]
        mask = td[GROUP, "mask"] & (index >= 0)
        goal_xy, goal_yaw = goal_point(scene, self.goal_distance)
        return cbv_observation(scene, torch.where(mask, index, -1), goal_xy, goal_yaw), mask

    @torch.no_grad()
    def forward(self, td: TensorDictBase) -> TensorDictBase:
        policy_call(self, td, GROUP, self._act)  # on the actor's device
        return td

    def _act(self, td: TensorDictBase) -> None:
        obs, mask = self.observe(td)
        slots = obs.shape[:-1]  # [n], or [E, n] on the batched world
        log_prob = torch.zeros(slots, device=obs.device)
        if self.mode == "random":
            raw = torch.rand(*slots, ACTION_DIM, device=obs.device) * 2.0 - 1.0
        else:
            dist = self.actor.get_dist(TensorDict(observation=obs, batch_size=slots))
            raw = torch.tanh(dist.mean) if self.mode == "greedy" else dist.sample()
            log_prob = dist.log_prob(raw)
        control = torch.maximum(torch.minimum(raw * self.limits, self.limits), -self.limits)
        td.set((GROUP, "action"), control * mask[..., None])
        td.set((GROUP, "observation"), obs)
        td.set((GROUP, "raw_action"), raw * mask[..., None])
        td.set((GROUP, "action_log_prob"), log_prob * mask)
