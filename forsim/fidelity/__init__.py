"""How faithful is each virtual world? The forward simulation's futures against the real ones.

The paper's claim is causal: a stepwise, reactive forward simulation gives virtual futures closer to the real
ones, so the group-relative advantages reward the candidates that really are safer. This package measures that
cause, for every (rollout x others) pair, on real closed-loop states of the run's real domain (the greedy
pre-trained policy on episode seeds of the probe range, after the probe set's own: never a training or an
evaluation seed):

- **Stage A** (every occupied CBV slot of every step whose horizon was observed): the virtual rollout of the
  candidate the policy executed against what the real world then did: the CBV's ADE and FDE, the other agents'
  ADE beside constant velocity's, virtual against real collisions within the horizon (recall, precision, recall
  by time to the real collision), the virtual return against the realised one (:data:`measures.STAGE_A`).
- **Stage B** (``world=torch``: states copied by indexing the batched world's tensors): each candidate g of a
  state executed for one decision step in its own copy of the real world, then the real policy re-plans greedily:
  the real Q^pi of g (also: re-planning as ``aligned`` does, and tracking g). Per pair: Spearman rho of the
  virtual returns with Q^pi within each group, collision recall and precision per candidate, and the share of
  candidates whose virtual advantage has the real advantage's sign (:data:`measures.STAGE_B`).

Every unit carries its episode's ``scenario`` (``env=mix`` draws one per episode seed, :mod:`forsim.envs.mix`), so
each scenario's units are measured alone too (:meth:`FidelityResult.by_scenario`), on the same states and models.

``python -m forsim.bench fidelity`` prints and saves both (:mod:`forsim.bench.fidelity`); fine-tuning logs Stage
A of each iteration's collected rows (``fidelity/*`` scalars, :func:`stage_a_scalars`).
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
import pandas as pd
import torch
from tensordict import TensorDict

from forsim.fidelity.measures import (
    MEASURES,
    STAGE_A,
    STAGE_B,
    centre_error,
    collision_parts,
    difference,
    stage_a_parts,
    stage_b_parts,
    summary,
)
from forsim.fidelity.real import (
    REAL_MODES,
    Window,
    candidate_lane_offsets,
    counterfactuals,
    play,
    realised_returns,
    stage_a_rows,
)
from forsim.rollout.forward import ForwardSimulator
from forsim.scene import Scene

log = logging.getLogger(__name__)

__all__ = ["MEASURES", "REAL_MODES", "STAGE_A", "STAGE_B", "WHOLE", "FidelityResult", "Window", "fidelity_seeds",
           "measure", "pair_config", "stage_a_scalars", "difference", "scenario_parts"]

# The bench's episodes: probe-range seeds from this index on (the probe set, forsim.probe, takes the first ones).
FIDELITY_SEED_INDEX = 50_000
SNAPSHOTS = 4  # Stage B's states are drawn at this many decision steps, spread over the episodes
WHOLE = "all"  # the ``scenario`` of a summary row over every unit (each scenario's own rows name it)


def fidelity_seeds(seed: int, episodes: int) -> list[int]:
    """The bench's highway-env episode seeds of run seed ``seed``: probe-range seeds after the probe set's."""
    from forsim.demos import episode_seeds

    return episode_seeds("probe", seed, FIDELITY_SEED_INDEX + episodes)[FIDELITY_SEED_INDEX:]


@dataclass
class FidelityResult:
    """Each pair's per-unit parts per stage (``parts[stage][pair]``, a ``scenario`` column naming each unit's
    episode's), their summary over every unit (:func:`measures.summary`), and what was measured on (``info``: rows,
    states, seconds, ``scenarios``: the scenarios the units come from, sorted as the tables sort them)."""

    parts: dict[str, dict[str, pd.DataFrame]]
    summary: pd.DataFrame
    info: dict = field(default_factory=dict)
    _by_scenario: pd.DataFrame | None = field(default=None, init=False, repr=False)  # computed once

    @property
    def scenarios(self) -> list[str]:
        return list(self.info.get("scenarios", []))

    def by_scenario(self) -> pd.DataFrame:
        """The summary of each scenario's units alone, ``scenario`` its first column, where the units come from more
        than one scenario (``env=mix``); else empty. Rows and intervals as :attr:`summary`'s; bootstrapped once."""
        if self._by_scenario is None:
            self._by_scenario = self._summarise_scenarios()
        return self._by_scenario

    def _summarise_scenarios(self) -> pd.DataFrame:
        if len(self.scenarios) < 2:
            return pd.DataFrame(columns=["scenario", *self.summary.columns])
        tables = []
        for name in self.scenarios:
            for stage in ("A", "B"):
                own = scenario_parts(self.parts[stage], name)
                measures = set(self.summary.measure[self.summary.stage == stage])
                if own and measures and all(len(f) for f in own.values()):
                    tables.append(summary(own, stage, measures).assign(scenario=name))
        if not tables:
            return pd.DataFrame(columns=["scenario", *self.summary.columns])
        return pd.concat(tables, ignore_index=True)[["scenario", *self.summary.columns]]


def scenario_parts(parts: Mapping[str, pd.DataFrame], scenario: str) -> dict[str, pd.DataFrame]:
    """Each pair's units of ``scenario`` alone (all of them for :data:`WHOLE`), the same units for every pair, so
    paired differences stay paired."""
    if scenario == WHOLE:
        return dict(parts)
    return {pair: frame[frame["scenario"] == scenario].reset_index(drop=True) for pair, frame in parts.items()}


@dataclass
class _StageB:
    """Stage B's states as they were drawn: the virtual side's inputs and the real references (``batched``: the
    real world can be copied, ``world=torch``)."""

    batched: bool = True
    scene: list = field(default_factory=list)
    world: list = field(default_factory=list)
    center: list = field(default_factory=list)
    candidates: list = field(default_factory=list)
    real: list = field(default_factory=list)

    def add(self, env, td, worlds, slots, policy, aligned, reward, horizon) -> None:
        from forsim.envs.batched import GROUP
        from forsim.policy import scene_of

        self.real.append(counterfactuals(env, td, worlds, slots, policy, aligned, reward, horizon, policy.cfg_model))
        self.scene.append(scene_of(td)[worlds])
        self.world.append(worlds)
        self.center.append(td[GROUP, "agent_index"][worlds, slots])
        self.candidates.append(td[GROUP, "candidates"][worlds, slots])

    def stacked(self):
        real = {k: torch.cat([r[k] for r in self.real]) for k in self.real[0]}
        return torch.cat(self.scene), torch.cat(self.center), torch.cat(self.candidates), real


def _snapshot_steps(steps: int) -> list[int]:
    """Stage B's decision steps: ``SNAPSHOTS`` spread over the episodes' ``steps`` (the first one, with no history
    yet, left out)."""
    return sorted({int(round(x)) for x in np.linspace(1, steps - 1, SNAPSHOTS)}) if steps > 1 else []


def pair_config(overrides: Sequence[str], rollout: str, others: str):
    """The config of one (rollout, others) pair: ``overrides`` (a run's, but its own ``rollout=`` / ``others=``
    choices) with the pair's choices, so that a key override of the groups (``others.held=...``,
    ``rollout.replan_period=...``) holds for every pair."""
    from forsim.config import compose

    kept = [o for o in overrides if o.split("=", 1)[0].lstrip("+~") not in ("rollout", "others")]
    return compose([*kept, f"rollout={rollout}", f"others={others}"])


def measure(overrides: Sequence[str], planner, predictor, pairs: Mapping[str, tuple[str, str]], episodes: int = 64,
            states: int = 128, steps: int | None = None, chunk: int = 512, progress: bool = True) -> FidelityResult:
    """Stage A on ``episodes`` closed-loop episodes of ``steps`` decision steps each (default the probe set's
    duration, ``budget.probe.duration``; each played on for a horizon's run-out), and Stage B on about ``states``
    of their states (``world=torch``; 0: none), for every pair of ``pairs`` (label -> (rollout, others)), each pair's
    config :func:`pair_config` of ``overrides`` (the real domain, the model sizes, the reward, the collision check
    and the horizon are theirs). ``planner``, ``predictor``: the (pre-trained) policy and predictor."""
    from hydra.utils import instantiate

    from forsim.config import compose

    t0 = time.perf_counter()
    cfg = compose(list(overrides))
    reward = instantiate(cfg.reward)
    aligned = instantiate(pair_config(overrides, "aligned", cfg.others.name).rollout)
    batch, stage_b, frames, scenarios = _closed_loop(cfg, planner, reward, aligned, episodes, states, steps)  # 1.
    t_play = time.perf_counter() - t0
    rows, scene, real_a = _stage_a_real(cfg, batch, frames, reward)  # 2.
    b_inputs = stage_b.stacked() if stage_b.real else None
    unit_scenario = {"A": scenarios[rows["world"].numpy()],  # each unit's episode's scenario
                     "B": scenarios[torch.cat(stage_b.world).numpy()] if b_inputs is not None else None}
    parts: dict[str, dict[str, pd.DataFrame]] = {"A": {}, "B": {}}
    for label, (center_name, others_name) in pairs.items():  # 3. each pair's virtual futures against the real ones
        t1 = time.perf_counter()
        sim = ForwardSimulator.from_cfg(pair_config(overrides, center_name, others_name), planner, predictor)
        parts["A"][label] = stage_a_parts(_executed(sim, scene, rows, chunk), real_a, float(cfg.env.dt)).assign(
            scenario=unit_scenario["A"])
        if b_inputs is not None:
            b_scene, b_center, b_cand, b_real = b_inputs
            out = _chunked(sim, b_scene, b_center, b_cand, b_real["valid"], chunk)
            parts["B"][label] = stage_b_parts(dict(out.items()), b_real, float(cfg.env.dt)).assign(
                scenario=unit_scenario["B"])
        log.info("fidelity %s: %.1f s", label, time.perf_counter() - t1)
        if progress:
            print(f"  {label}: simulated in {time.perf_counter() - t1:.1f} s", flush=True)
    table = pd.concat([summary(parts[s], s) for s in ("A", "B") if parts[s]], ignore_index=True)
    info = dict(rows=len(rows), states=0 if b_inputs is None else len(b_inputs[1]), episodes=episodes,
                steps=batch.batch_size[1] - math.ceil(int(cfg.model.horizon) / frames),
                world="torch" if stage_b.batched else "highway_env", play_s=t_play, total_s=time.perf_counter() - t0,
                scenarios=sorted(set(scenarios.tolist())))
    return FidelityResult(parts, table, info)


def _closed_loop(cfg, planner, reward, aligned, episodes: int, states: int, steps: int | None):
    """1. The greedy closed loop on the bench's seeds, ``steps`` decision steps (default the probe duration) and a
    horizon's run-out; on ``world=torch``, Stage B's copies at about ``states`` of its states. Returns the batch
    ``[E, S]``, the Stage B states (:class:`_StageB`), the frames per decision step and each world's scenario
    ``[E]`` (its one episode's: the worlds are not reset)."""
    from omegaconf import OmegaConf

    from forsim.envs.batched import GROUP, make_batched_env
    from forsim.policy import TrafficPolicy

    T = int(cfg.model.horizon)
    env = make_batched_env(cfg, batch=episodes, reward=reward)
    if steps is None:
        steps = round(float(cfg.budget.probe.duration) / float(cfg.env.decision_period))
    policy = TrafficPolicy(planner.eval(), cfg.model, mode="greedy")
    stage_b = _StageB(batched=OmegaConf.select(cfg, "world.name") == "torch")  # copies of highway-env's: too slow
    on_state = None
    if stage_b.batched and states > 0:
        snapshots = _snapshot_steps(steps)
        per_snapshot = math.ceil(states / max(len(snapshots), 1))
        generator = torch.Generator().manual_seed(int(cfg.seed))

        def on_state(t, env, td):
            if t not in snapshots:
                return
            ok = td[GROUP, "mask"] & (td[GROUP, "agent_index"] >= 0) & ~env.world.done[:, None]
            worlds, slots = ok.nonzero(as_tuple=True)
            pick = torch.randperm(len(worlds), generator=generator)[:per_snapshot]
            if len(pick):
                stage_b.add(env, td, worlds[pick], slots[pick], policy, aligned, reward, T)

    with torch.inference_mode():
        batch = play(env, policy, fidelity_seeds(int(cfg.seed), episodes), steps + math.ceil(T / env.frames), on_state)
    return batch, stage_b, env.frames, np.array(env.world.scenario_names(), dtype=object)


def _stage_a_real(cfg, batch, frames: int, reward):
    """2. Stage A's rows (:func:`stage_a_rows`), their scenes, and what the real world did (the real side of
    :func:`stage_a_parts`, the realised returns scored with the executed candidates' lane terms)."""
    T = int(cfg.model.horizon)
    rows = stage_a_rows(Window.from_batch(batch, frames, run_out=math.ceil(T / frames)), T)
    scene = Scene.from_tensordict(rows["scene"])
    r = torch.arange(len(rows))
    executed = rows["executed"][:, None]
    offsets = candidate_lane_offsets(reward, scene, rows["center"], rows["candidates"][r, rows["executed"]][:, None],
                                     executed, cfg.model)
    real = dict(future=rows["future"], future_valid=rows["future_valid"], collision=rows["collision"],
                center=rows["center"], current=scene.current, present=scene.current_valid,
                returns=realised_returns(reward, scene, rows["center"], rows["future"][r, rows["center"]],
                                         rows["collision"], float(cfg.env.dt), offsets))
    return rows, scene, real


def _executed(sim, scene: Scene, rows: TensorDict, chunk: int) -> dict[str, torch.Tensor]:
    """The virtual rollout of each row's executed candidate: ``center_states [R, T, F]``, ``agents [R, N, T, F]``,
    ``collision [R, T]``, ``returns [R]``."""
    outs = []
    for i in range(0, len(rows), chunk):
        sl = slice(i, i + chunk)
        ex = rows["executed"][sl]
        k = torch.arange(len(ex))
        out = sim.rollout(scene[sl], rows["center"][sl], rows["candidates"][sl][k, ex][:, None], ex[:, None],
                          rows["valid"][sl][k, ex][:, None])
        outs.append(out[:, 0].select("center_states", "agents", "collision", "returns"))
    out = torch.cat(outs)
    return {k: out[k] for k in ("center_states", "agents", "collision", "returns")}


def _chunked(sim, scene: Scene, center, candidates, valid, chunk: int) -> TensorDict:
    return torch.cat([sim(scene[i:i + chunk], center[i:i + chunk], candidates[i:i + chunk], valid[i:i + chunk])
                      .select("returns", "advantages", "collision", "valid") for i in range(0, len(center), chunk)])


# --- during fine-tuning --------------------------------------------------------------------------------------

def stage_a_scalars(virtual: Mapping[str, torch.Tensor], real_collision: torch.Tensor, future: torch.Tensor,
                    future_valid: torch.Tensor, dt: float) -> dict[str, float]:
    """The fidelity curve of fine-tuning: Stage A's collision recall and precision of the executed candidates and
    the CBV's ADE on one iteration's collected rows (no intervals), from the forward simulation that already ran:
    ``virtual``'s ``center_states [R, T, F]`` and ``collision [R, T]``, the rows' real collisions ``[R, T]`` and the
    centres' real futures ``future [R, T, F]``, ``future_valid [R, T]``. NaN where a measure has no unit."""
    counts = {k: float(v.sum()) for k, v in collision_parts(virtual["collision"], real_collision, dt).items()}
    has = future_valid.all(-1)
    ade = centre_error(virtual["center_states"], future)[has].mean(-1) if len(has) else has.new_zeros(0).float()
    ratio = lambda a, b: a / b if b else math.nan  # noqa: E731
    return {"fidelity/recall": ratio(counts["hit"], counts["real"]),
            "fidelity/precision": ratio(counts["hit"], counts["virtual"]),
            "fidelity/cbv_ade": float(ade.mean()) if len(ade) else math.nan,
            "fidelity/real_collisions": counts["real"], "fidelity/rows": float(len(has))}
