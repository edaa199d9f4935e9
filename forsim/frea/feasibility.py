"""FREA's feasibility model: the AV's Hamilton-Jacobi reachability value, learned offline.

``Q_h(s, a)`` (twin MLPs, with a Polyak-averaged target copy) and ``V_h(s)`` are fitted to the AV's
logged transitions (``frea/feasibility/HJ_Reachability.py``, ``config/HJR.yaml``):

- constraint ``h = M`` (18) where the AV's box comes within ``delta`` (0.1 m) of one of its 3 nearest
  vehicles after the transition, else ``safe`` (-1) (:func:`forsim.frea.observation.av_violates`);
- Q target ``y = (1 - gamma) h + gamma max(h, V_h(s'))``, ``y = h`` at the end of an episode
  (:func:`reachability_target`), an MSE on each of the twin Q's;
- ``V_h`` fitted to ``max(Q1, Q2)`` of the target network by the expectile loss
  (:func:`expectile_loss`: weight 0.9 on negative residuals, 0.1 on positive);
- the AV's largest feasible region is ``{s : V_h(s) <= 0}``.

Where the port differs from FREA's CARLA: ``s`` is :func:`forsim.frea.observation.av_observation` of the
Scene (18 numbers) and ``a`` the AV's (acceleration [m/s^2], steering [rad]) command in the first frame of
the decision step (CARLA's AV has 3 controls: throttle, steer, brake); a transition is one decision step
(``env.decision_period``, 0.5 s by default), not CARLA's 0.1 s tick. As in FREA's code ``h`` is the
constraint recorded with the transition, i.e. of the state it leads to. With ``feasibility.init_safe`` the
networks' outputs start at the safe ``h`` instead of near 0 (:class:`FeasibilityModel`): the laptop
budgets train thousands of updates, not FREA's 2M.

Inputs ``[b, 18]`` states, ``[b, 2]`` actions; outputs ``[b, 1]``.
"""

from __future__ import annotations

import copy
import logging
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict
from torch import nn

from forsim.cache import cached, config_hash, entry_path
from forsim.checks import check
from forsim.demos import SEED_OFFSETS, SEED_STRIDE, env_key, episode_seeds, world_key
from forsim.device import run_device
from forsim.frea.checks import feasibility_problems
from forsim.frea.nets import mlp
from forsim.frea.observation import AV_ROW, av_observation, av_violates, constraint, nearest_distance
from forsim.policy import scene_of
from forsim.scene import AgentFeature, Scene

log = logging.getLogger(__name__)

__all__ = ["FeasibilityModel", "reachability_target", "expectile_loss", "feasibility_stage", "feasibility_key"]


def reachability_target(h: torch.Tensor, next_value: torch.Tensor, done: torch.Tensor, gamma: float) -> torch.Tensor:
    """The discounted reachability Bellman target of ``Q_h``: ``(1 - gamma) h + gamma max(h, V_h(s'))``,
    and ``h`` where ``done`` (all ``[b, 1]``)."""
    target = (1.0 - gamma) * h + gamma * torch.maximum(h, next_value)
    return torch.where(done, h, target)


def expectile_loss(diff: torch.Tensor, expectile: float) -> torch.Tensor:
    """``w diff^2`` with ``w = expectile`` where ``diff < 0`` else ``1 - expectile`` (same shape as ``diff``).

    ``diff = Q_h - V_h``: with expectile 0.9, ``V_h`` above ``Q_h`` costs 9 times more than below, so
    ``V_h`` leans to the low (feasible) side of the ``Q_h`` of the logged actions."""
    weight = torch.where(diff < 0, torch.full_like(diff, expectile), torch.full_like(diff, 1.0 - expectile))
    return weight * diff**2


class FeasibilityModel(nn.Module):
    """Twin ``Q_h``, its target copy, and ``V_h`` (MLPs of ``hidden`` widths, ReLU).

    ``value(s [b, S]) -> [b, 1]``; ``q(s, a [b, A]) -> ([b, 1], [b, 1])``; ``target_q_max`` the
    target copy's larger Q. ``init_value``: the output layers' initial bias (None: torch's default init).
    The safe ``h`` (-1) is the fixed point of a state that never reaches a violation; from torch's init
    (outputs near 0, just around the LFR's boundary) the target's ``gamma max(h, V_h(s'))`` takes it there
    at a rate of ``1 - gamma`` per sweep, which FREA's 2M offline updates afford and a laptop budget does not."""

    def __init__(self, state_dim: int, action_dim: int, hidden: Sequence[int] = (64, 64),
                 init_value: float | None = None):
        super().__init__()
        self.state_dim, self.action_dim, self.hidden = int(state_dim), int(action_dim), tuple(hidden)
        self.q1 = mlp(state_dim + action_dim, hidden, 1)
        self.q2 = mlp(state_dim + action_dim, hidden, 1)
        self.v = mlp(state_dim, hidden, 1)
        if init_value is not None:
            for net in (self.q1, self.q2, self.v):
                nn.init.constant_(net[-1].bias, float(init_value))
        self.q1_target = copy.deepcopy(self.q1).requires_grad_(False)
        self.q2_target = copy.deepcopy(self.q2).requires_grad_(False)

    def value(self, state: torch.Tensor) -> torch.Tensor:
        return self.v(state)

    def q(self, state: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = torch.cat([state, action], dim=-1)
        return self.q1(x), self.q2(x)

    def target_q_max(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        x = torch.cat([state, action], dim=-1)
        return torch.maximum(self.q1_target(x), self.q2_target(x))

    @torch.no_grad()
    def soft_update(self, tau: float) -> None:
        """Polyak step of the target Q's: ``target <- (1 - tau) target + tau q``."""
        for net, target in ((self.q1, self.q1_target), (self.q2, self.q2_target)):
            for p, tp in zip(net.parameters(), target.parameters(), strict=True):
                tp.lerp_(p, tau)

    def value_loss(self, state: torch.Tensor, action: torch.Tensor, expectile: float) -> torch.Tensor:
        """The expectile loss of ``V_h`` against the target ``max(Q1, Q2)`` (scalar)."""
        with torch.no_grad():
            q_max = self.target_q_max(state, action)
        return expectile_loss(q_max - self.value(state), expectile).mean()

    def q_loss(self, state: torch.Tensor, action: torch.Tensor, next_state: torch.Tensor, h: torch.Tensor,
               done: torch.Tensor, gamma: float) -> torch.Tensor:
        """MSE of both Q's to :func:`reachability_target` (scalar)."""
        with torch.no_grad():
            target = reachability_target(h, self.value(next_state), done, gamma)
        q1, q2 = self.q(state, action)
        return nn.functional.mse_loss(q1, target) + nn.functional.mse_loss(q2, target)


# --- offline data, training and the cache --------------------------------------------------------

# The logged episodes' highway-env seeds: in the training range of run seed ``feasibility.data_seed``, after
# where its driving logs and collection iterations can reach, before its probe range (forsim.demos).
DATA_SEED_OFFSET = 300_000
CACHE_VERSION = 1


class FeasibilityCacheMismatch(RuntimeError):
    """A feasibility cache entry was made for another config."""


def feasibility_key(cfg: Any) -> dict:
    """Exactly the config the feasibility model depends on: the world, who drives the CBVs and how, the
    model and training constants and the budget. Not the run seed: every seed of a sweep shares it."""
    from omegaconf import OmegaConf

    plain = OmegaConf.to_container(cfg, resolve=True)
    budget = frea_budget(cfg)
    key = {"version": CACHE_VERSION, "env": env_key(plain["env"]), "feasibility": plain["algo"]["feasibility"],
           "control_limits": plain["algo"]["control_limits"], "budget": budget["feasibility"]}
    world = world_key(cfg)
    if world:  # the batched world's logs depend on how many worlds share the steps
        world["world"]["worlds"] = budget["worlds"]
    return {**key, **world}


def frea_budget(cfg: Any) -> dict:
    """``budget.frea`` as this run's world uses it (plain): on ``world=torch`` the keys of ``budget.frea.torch``
    replace the others (its worlds side by side afford FREA's own buffer sizes), and ``worlds`` is how many
    worlds collect at once (1 on highway-env)."""
    from omegaconf import OmegaConf

    budget = OmegaConf.to_container(cfg.budget.frea, resolve=True)
    on_torch = budget.pop("torch", None) or {}
    budget["worlds"] = 1
    if OmegaConf.select(cfg, "world.name") == "torch":
        budget["feasibility"] = {**budget["feasibility"], **on_torch.get("feasibility", {})}
        budget.update({k: v for k, v in on_torch.items() if k != "feasibility"})
    return budget


def feasibility_entry(cfg: Any) -> str:
    """The model's cache entry, relative to each layer of ``cfg.cache_dir``."""
    return f"feasibility/{config_hash(feasibility_key(cfg))}.pt"


def feasibility_path(cfg: Any) -> Path:
    """The model's file: in the first layer of ``cfg.cache_dir`` that has it, else in the first layer."""
    return entry_path(cfg.cache_dir, feasibility_entry(cfg))


def data_seed(cfg: Any) -> int:
    """First highway-env seed of the logged episodes (``DATA_SEED_OFFSET``)."""
    first = episode_seeds("train", int(cfg.algo.feasibility.data_seed), 1)[0] + DATA_SEED_OFFSET
    assert first < int(cfg.algo.feasibility.data_seed) * SEED_STRIDE + SEED_OFFSETS["probe"]
    return first


def av_action(next_scene: Scene, frames: int) -> torch.Tensor:
    """``[T, 2]`` the AV's (acceleration, steering) command in the first frame of each step, read from the
    history of the Scene after it (``frames`` new frames per step)."""
    first = next_scene.agents[:, AV_ROW, -frames, :]
    return first[:, [AgentFeature.ACC, AgentFeature.STEER]]


def collect_transitions(cfg: Any, progress: bool = False) -> TensorDict:
    """The AV's logged transitions ``[b]``: ``state``, ``action``, ``next_state``, ``h`` (of ``s'``), ``done``
    (``[b, 1]`` where scalar), from ``budget.frea.feasibility.steps`` decision steps (:func:`frea_budget`) of the
    closed-loop world,
    the AV rule-based and the CBVs driving random controls (so near-collision states are covered); only
    steps with a vehicle within ``feasibility.radius`` of the AV are kept."""
    from forsim.envs.batched import make_batched_env
    from forsim.frea.policy import FREAPolicy, collect, make_actor

    f = cfg.algo.feasibility
    budget = frea_budget(cfg)
    env = make_batched_env(cfg, int(budget["worlds"]))
    env.set_seed(data_seed(cfg))
    limits = (float(cfg.algo.control_limits.acceleration), float(cfg.algo.control_limits.steering))
    policy = FREAPolicy(make_actor(cfg.algo.policy.hidden), limits, float(cfg.algo.goal_distance),
                        mode="random").to(run_device(cfg))
    worlds = env.batch_size.numel()  # the steps shared by the worlds (rounded up); transitions are independent
    batch = collect(env, policy, worlds * math.ceil(int(budget["feasibility"]["steps"]) / worlds))
    batch = batch.reshape(-1)
    scene, next_scene = scene_of(batch), Scene.from_tensordict(batch["next", "scene"])
    k = int(f.state_neighbours)
    violated = av_violates(next_scene, float(f.delta), int(f.neighbours))
    data = TensorDict(
        state=av_observation(scene, k), action=av_action(next_scene, env.frames),
        next_state=av_observation(next_scene, k), h=constraint(violated, float(f.unsafe), float(f.safe))[:, None],
        done=batch["next", "done"].reshape(-1, 1),
        batch_size=[batch.batch_size[0]])
    return data[nearest_distance(scene) <= float(f.radius)]


def train_feasibility(cfg: Any, data: TensorDict, progress: bool = False) -> tuple[FeasibilityModel, dict]:
    """Fit ``Q_h`` and ``V_h`` to ``data`` (module docstring) for ``budget.frea.feasibility.updates`` steps of
    ``feasibility.batch_size`` transitions drawn with replacement; the learning rate decays linearly to 0.
    Returns the model and the last step's losses."""
    from hydra.utils import instantiate
    from tqdm.auto import tqdm

    f = cfg.algo.feasibility
    check(feasibility_problems(f))
    if len(data) == 0:
        raise ValueError("feasibility: no logged AV transition has a vehicle within "
                         f"algo.feasibility.radius={f.radius} m; raise budget.frea.feasibility.steps")
    device = run_device(cfg)
    data = data.to(device)
    model = FeasibilityModel(data["state"].shape[-1], data["action"].shape[-1], tuple(f.hidden),
                             float(f.safe) if f.init_safe else None).to(device)
    make_opt = instantiate(f.optimizer)
    q_opt = make_opt([*model.q1.parameters(), *model.q2.parameters()])
    v_opt = make_opt(model.v.parameters())
    updates = int(frea_budget(cfg)["feasibility"]["updates"])
    scheds = [torch.optim.lr_scheduler.LambdaLR(o, lambda k: max(0.0, 1.0 - k / updates)) for o in (q_opt, v_opt)]
    gen = torch.Generator().manual_seed(int(f.data_seed))
    losses = {}
    for _ in tqdm(range(updates), desc="feasibility", unit="step", disable=not progress):
        mb = data[torch.randint(len(data), (int(f.batch_size),), generator=gen, device=gen.device).to(device)]
        v_loss = model.value_loss(mb["state"], mb["action"], float(f.expectile))
        v_opt.zero_grad(set_to_none=True)
        v_loss.backward()
        torch.nn.utils.clip_grad_norm_(model.v.parameters(), float(f.max_grad_norm))
        v_opt.step()
        q_loss = model.q_loss(mb["state"], mb["action"], mb["next_state"], mb["h"], mb["done"], float(f.gamma))
        q_opt.zero_grad(set_to_none=True)
        q_loss.backward()
        torch.nn.utils.clip_grad_norm_([*model.q1.parameters(), *model.q2.parameters()], float(f.max_grad_norm))
        q_opt.step()
        model.soft_update(float(f.tau))
        for s in scheds:
            s.step()
        losses = {"v_loss": v_loss.item(), "q_loss": q_loss.item()}
    return model.eval(), losses


def _describe(model: FeasibilityModel, data: TensorDict) -> dict:
    """What the fitted model says of its data: the share of states outside the LFR and of unsafe ``h``."""
    with torch.no_grad():
        value = model.value(data["state"])[..., 0]
    return {"transitions": len(data), "unsafe_h": float((data["h"] > 0).float().mean()),
            "outside_lfr": float((value > 0).float().mean())}


def feasibility_stage(cfg: Any, progress: bool = True) -> FeasibilityModel:
    """Stage 1 of ``algo=frea``: the feasibility model of ``cfg`` (cached at
    ``<cache_dir>/feasibility/<hash>.pt``, keyed by :func:`feasibility_key`; an entry whose recorded key
    is another config's is moved aside and rebuilt, with a warning naming the keys that differ)."""
    key = feasibility_key(cfg)

    def build(_target: Path) -> dict:
        data = collect_transitions(cfg, progress)
        model, losses = train_feasibility(cfg, data, progress)
        info = {**_describe(model, data), **losses}
        log.info("feasibility: %s", ", ".join(f"{k} {v:.4g}" for k, v in info.items()))
        return {"key": key, "state_dim": model.state_dim, "action_dim": model.action_dim, "hidden": model.hidden,
                "weights": model.state_dict(), "info": info}

    def load(p: Path) -> dict:
        entry = torch.load(p, weights_only=False, map_location="cpu")  # made on any device
        if entry.get("key") != key:
            made = entry.get("key", {})
            differ = sorted(k for k in set(key) | set(made) if made.get(k) != key.get(k))
            raise FeasibilityCacheMismatch(f"made for another config (differs in: {', '.join(differ)})")
        return entry

    entry = cached(feasibility_entry(cfg), build, save=lambda e, p: torch.save(e, p), load=load,
                   what="feasibility model", cache_dir=cfg.cache_dir)
    model = FeasibilityModel(entry["state_dim"], entry["action_dim"], entry["hidden"])
    model.load_state_dict(entry["weights"])
    return model.to(run_device(cfg)).eval()
