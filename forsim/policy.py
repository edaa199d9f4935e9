"""The traffic policy in closed loop: BatchedTrafficEnv observation -> every CBV slot's trajectory.

``TrafficPolicy`` featurizes each occupied CBV slot of the observed Scene, runs the planner once for
all slots, picks a candidate per slot with the acting rule (``greedy``: the highest score, as at
evaluation and in RIFT's collection; ``sample``: drawn from the categorical over the valid candidates,
as PPO collects; ``forsim.algos.common.select_action``) and writes the chosen world-frame trajectory as
the env's action. It also writes what fine-tuning needs from the policy that acted, under ``"agents"``
with batch ``[n]`` (one row per slot; G = n_ref x n_lon candidates, reference-major):

- ``action [n, T, 6]`` world-frame trajectory; ``action_index [n]`` the executed candidate;
  ``action_log_prob [n]`` its log-probability under the acting policy;
- ``candidates [n, G, T, 6]`` every candidate (world frame), ``logits [n, G]``, ``cand_valid [n, G]``,
  ``query [n, G, D]`` (the scoring head's input), ``embedding [n, D]`` (for value networks) and
  ``ref_index [n, R]`` (the Scene lane of each reference line, -1 if missing).

Empty slots get zeros (their rows are masked by ``("agents", "mask")``).
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn

from forsim.algos.common import select_action
from forsim.device import policy_call
from forsim.envs.batched import GROUP
from forsim.features import featurize, to_world
from forsim.models.planner import Planner
from forsim.scene import Scene


def scene_of(td: TensorDictBase) -> Scene:
    """The observed Scene (a nested TensorDict under ``"scene"``) as a ``Scene``."""
    return Scene.from_tensordict(td["scene"])


class TrafficPolicy(nn.Module):
    """Planner-driven CBV policy for ``BatchedTrafficEnv`` (see the module docstring)."""

    def __init__(self, planner: Planner, cfg_model, mode: str = "greedy") -> None:
        super().__init__()
        if mode not in ("greedy", "sample"):
            raise ValueError(f"acting rule {mode!r}: 'greedy' or 'sample'")
        self.planner, self.cfg_model, self.mode = planner, cfg_model, mode

    @torch.no_grad()
    def plan(self, td: TensorDictBase) -> TensorDict:
        """Every slot's candidates and scores (``[*E, n]`` TensorDict, zeros for empty slots); ``td`` is a
        ``BatchedTrafficEnv`` observation ``[E]`` (or one world's, ``[]``)."""
        agent_index = td[GROUP, "agent_index"]  # [*E, n]
        mask = td[GROUP, "mask"] & (agent_index >= 0)
        scene = scene_of(td)
        if scene.batch_size:  # [E] worlds: each world's slots centre on its own scene
            scene = scene.unsqueeze(-1)
        feats = featurize(scene, agent_index.clamp_min(0), self.cfg_model).reshape(-1)  # [*E * n]
        out = self.planner(feats)
        origin = feats["origin"]
        traj = to_world(out["trajectories"].flatten(1, 2), origin[:, None, :2], origin[:, None, 2])
        plan = TensorDict(
            candidates=traj, logits=out["logits"].flatten(1), cand_valid=out["valid"].flatten(1),
            query=out["query"].flatten(1, 2), embedding=out["embedding"], ref_index=feats["ref_index"],
            batch_size=feats.batch_size,
        ).reshape(mask.shape)
        plan.masked_fill_(~mask, 0)
        plan["cand_valid"] &= mask[..., None]
        plan["ref_index"].masked_fill_(~mask[..., None], -1)
        return plan

    @torch.no_grad()
    def forward(self, td: TensorDictBase) -> TensorDictBase:
        policy_call(self.planner, td, GROUP, self._act)  # on the planner's device
        return td

    def _act(self, td: TensorDictBase) -> None:
        plan = self.plan(td)
        valid = plan["cand_valid"]
        has = valid.any(-1)
        # Empty slots act on a dummy all-valid row (their action is ignored by the env and masked).
        index, logp = select_action(plan["logits"], valid | ~has[..., None], sample=self.mode == "sample")
        chosen = plan["candidates"].gather(-3, index[..., None, None, None].expand(
            *index.shape, 1, *plan["candidates"].shape[-2:]))[..., 0, :, :]
        td.set((GROUP, "action"), chosen.masked_fill(~has[..., None, None], 0.0))
        td.set((GROUP, "action_index"), index.masked_fill(~has, 0))
        td.set((GROUP, "action_log_prob"), logp.masked_fill(~has, 0.0))
        for key, value in plan.items():
            td.set((GROUP, key), value)
