"""The collector hook: forward simulation over a whole collected batch, writing advantages into it.

Forward simulation is a pure function of the real states and two frozen networks, so it runs over
all collected (step, CBV) pairs at once after collection rather than step by step inside it; with the
old policy frozen during collection that is Algorithm 1 exactly. ``ForwardSimulationHook`` is a
``TensorDictModuleBase``: given a collected batch ``[*B]`` (``BatchedTrafficEnv`` + ``TrafficPolicy`` keys, e.g. a
collector's ``[E, T]``) it writes ``("agents", "returns")`` and ``("agents", "group_advantage")`` ``[*B, n, G]``
(zeros for empty slots), usable as a collector's ``postproc``; ``rows`` does the same for already flattened rows.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase

from forsim.envs.batched import GROUP
from forsim.policy import scene_of
from forsim.rollout.forward import ForwardSimulator
from forsim.scene import Scene


class ForwardSimulationHook(TensorDictModuleBase):
    in_keys = ["scene", (GROUP, "mask"), (GROUP, "agent_index"), (GROUP, "candidates"), (GROUP, "cand_valid")]
    out_keys = [(GROUP, "returns"), (GROUP, "group_advantage")]

    def __init__(self, simulator: ForwardSimulator, chunk: int = 512) -> None:
        super().__init__()
        self.simulator, self.chunk = simulator, int(chunk)

    @classmethod
    def from_cfg(cls, cfg, planner, predictor) -> ForwardSimulationHook:
        return cls(ForwardSimulator.from_cfg(cfg, planner, predictor))

    def simulate(self, scene: Scene, center: torch.Tensor, candidates: torch.Tensor,
                 valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Returns and group advantages ``[b, G]`` of ``b`` (state, CBV) pairs, in chunks of states."""
        out = self.simulate_rows(scene, center, candidates, valid)
        return out["returns"], out["group_advantage"]

    def simulate_rows(self, scene: Scene, center: torch.Tensor, candidates: torch.Tensor, valid: torch.Tensor,
                      executed: torch.Tensor | None = None) -> TensorDict:
        """``returns``, ``group_advantage [b, G]`` of ``b`` (state, CBV) pairs, in chunks of states; with the executed
        candidates ``executed [b]``, also their virtual rollouts: ``virtual_center_states [b, T, F]`` and
        ``virtual_collision [b, T]`` (the fidelity curve's virtual side, :func:`forsim.fidelity.stage_a_scalars`), and
        ``virtual_conflict [b]``: some valid candidate of the group collides in the forward simulation (a row where the
        collision term can decide the advantages)."""
        parts = []
        for i in range(0, center.shape[0], self.chunk):
            sl = slice(i, i + self.chunk)
            out = self.simulator(scene[sl], center[sl], candidates[sl], valid[sl])
            part = TensorDict(returns=out["returns"], group_advantage=out["advantages"], batch_size=out.shape[:1])
            if executed is not None:
                k = torch.arange(out.shape[0], device=executed.device)
                part["virtual_center_states"] = out["center_states"][k, executed[sl]]
                part["virtual_collision"] = out["collision"][k, executed[sl]]
                part["virtual_conflict"] = (out["collision"].any(-1) & valid[sl]).any(-1)
            parts.append(part)
        if not parts:  # nothing collected (no CBV in the window)
            empty = torch.zeros(valid.shape, dtype=torch.float32, device=valid.device)
            return TensorDict(returns=empty, group_advantage=empty.clone(), batch_size=valid.shape[:1])
        return torch.cat(parts)

    def rows(self, rows: TensorDictBase, scenes: Scene) -> TensorDictBase:
        """Flat rows ``[b]`` (``agent_index``, ``candidates``, ``valid``, the executed ``action``) with their scenes
        ``[b]``: writes ``returns``, ``group_advantage`` and the executed candidates' virtual rollouts
        (:meth:`simulate_rows`)."""
        rows.update(self.simulate_rows(scenes, rows["agent_index"], rows["candidates"], rows["valid"],
                                       rows.get("action", None)))
        return rows

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        agents = td[GROUP]  # [*B, n]
        mask = agents["mask"] & (agents["agent_index"] >= 0)
        held = mask.nonzero(as_tuple=True)  # the (*B, slot) index of every held slot
        G = agents["cand_valid"].shape[-1]
        returns = agents["cand_valid"].new_zeros(*mask.shape, G, dtype=torch.float32)
        adv = torch.zeros_like(returns)
        if len(held[0]):
            r, a = self.simulate(scene_of(td)[held[:-1]], agents["agent_index"][mask], agents["candidates"][mask],
                                 agents["cand_valid"][mask])
            returns[mask], adv[mask] = r, a
        agents.set("returns", returns)
        agents.set("group_advantage", adv)
        return td
