"""FREA's PPO from scratch in closed loop (``scenario_policy/rl/ppo.py``, ``fppo_adv.py``).

Per iteration (``budget.frea.iterations``; on ``world=torch`` the keys of ``budget.frea.torch`` replace
``budget.frea``'s, :func:`forsim.frea.feasibility.frea_budget`):

1. a ``torchrl.collectors.Collector`` drives ``BatchedTrafficEnv`` (``cbv_control="direct"``) for
   ``budget.frea.steps_per_iteration`` decision steps, the CBVs sampling from the Gaussian policy
   (:class:`forsim.frea.policy.FREAPolicy`);
2. one row per (step, occupied CBV slot) (:meth:`FREATrainer.rows`): the observation now and of the same
   vehicle after the step, FREA's reward (:class:`forsim.frea.reward.FREAReward`), the CBV's done
   (released, crashed, goal reached, episode over, end of the window) and the AV's feasibility
   (``V_h(s)``, ``V_h(s')`` and the constraint at both, :mod:`forsim.frea.feasibility`); torchrl's GAE
   gives ``A_r`` and the value target, and :mod:`forsim.frea.switch` the advantage of
   ``algo.feasibility_mode``;
3. ``algo.epochs`` passes of ``algo.batch_size`` mini-batches (``ReplayBuffer``, sampled without
   replacement) of torchrl's ``ClipPPOLoss`` (clip 0.2, entropy 0.01, SmoothL1 critic), one optimiser
   (``algo.optimizer``), gradient norms of actor and critic clipped apart (``algo.max_grad_norm``), the
   learning rate decayed linearly to 0 over the iterations.

Scalars go to TorchRL's ``CSVLogger`` (``<run>/finetune/scalars/*.csv``, one row per iteration, where the training
curves figure and the other rows' tools read them); the weights,
optimiser and RNG states to ``<run>/frea.pt`` after every iteration, so the same command resumes.

Where the port differs from FREA's CARLA: the CBVs are the ones forsim's ``CBVSelector`` chooses for every
row (FREA picks vehicles within 25 m, not behind the AV and heading away); a CBV that reaches the goal ends
its episode in the advantage (terminated) but, unlike in CARLA, keeps its slot until the selector releases it.
"""

from __future__ import annotations

import logging
import math
import time
from pathlib import Path
from typing import Any

import torch
from hydra.utils import instantiate
from omegaconf import DictConfig
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.data.replay_buffers.samplers import SamplerWithoutReplacement
from torchrl.objectives import ValueEstimators
from torchrl.record.loggers.csv import CSVLogger
from tqdm.auto import tqdm

from forsim.checkpoint import Checkpointed
from forsim.checks import check
from forsim.device import run_device
from forsim.envs.batched import GROUP, make_batched_env
from forsim.finetune import collection_seed, total_loss, truncate_scalars
from forsim.frea.checks import frea_problems
from forsim.frea.feasibility import FeasibilityModel, frea_budget
from forsim.frea.observation import AV_ROW, av_observation, av_violates, boxes_within, cbv_observation, goal_point
from forsim.frea.policy import FREAPolicy, collect, make_actor, make_critic
from forsim.frea.reward import FREAReward
from forsim.frea.switch import feasibility_advantage, normalize, shaped_reward, switched_advantage
from forsim.policy import scene_of
from forsim.recipes import algo_problems as recipe_algo_problems
from forsim.scene import Scene

log = logging.getLogger(__name__)

CHECKPOINT = "frea.pt"
CHECKPOINT_VERSION = 1
GOAL_DISTANCE = 5  # the goal row's distance entry in the 24-number observation (row 3, entry 5)


def next_rows(scene: Scene, vehicle_id: torch.Tensor) -> torch.Tensor:
    """``[T, n]`` the agent row of each slot's vehicle ``vehicle_id [T, n]`` in the Scenes ``[T]`` (-1: gone)."""
    match = (scene.agent_id[:, None, :] == vehicle_id[..., None]) & scene.current_valid[:, None, :]
    match &= (vehicle_id >= 0)[..., None]
    return torch.where(match.any(-1), match.float().argmax(-1), -1)


def hits_av(scene: Scene, rows: torch.Tensor, collision: torch.Tensor, av_crashed: torch.Tensor,
            contact: float) -> torch.Tensor:
    """``[T, n]`` bool: a slot's collision was with the AV (:mod:`forsim.frea.reward`): it crashed, the AV
    crashed in the same step, and their boxes are within ``contact`` [m] in ``scene [T]`` after it."""
    cur = scene.current
    cbv = torch.take_along_dim(cur, rows.clamp_min(0)[..., None], dim=-2)  # [T, n, F]
    near = boxes_within(cbv, cur[:, AV_ROW, None, :].expand_as(cbv), contact)
    return collision & av_crashed[:, None] & near & (rows >= 0)


class FREATrainer(Checkpointed):
    """PPO for FREA's CBV policy with ``cfg`` and a trained ``feasibility`` model, in ``run_dir``."""

    checkpoint_name, checkpoint_version = CHECKPOINT, CHECKPOINT_VERSION

    def __init__(self, cfg: DictConfig, feasibility: FeasibilityModel, run_dir: Path, progress: bool = True):
        check(frea_problems(cfg) + recipe_algo_problems(cfg.algo))
        self.cfg, self.run_dir, self.progress = cfg, Path(run_dir), progress
        a = cfg.algo
        self.mode = str(a.feasibility_mode)
        self.device = run_device(cfg)
        self.feasibility = feasibility.eval().requires_grad_(False).to(self.device)
        self.actor = make_actor(a.policy.hidden, float(a.policy.log_std_init)).to(self.device)
        self.critic = make_critic(a.policy.hidden).to(self.device)
        self.loss = instantiate(a.loss)(actor_network=self.actor, critic_network=self.critic).to(self.device)
        self.loss.make_value_estimator(ValueEstimators.GAE, gamma=float(a.gae.gamma), lmbda=float(a.gae.lmbda))
        self.opt = instantiate(a.optimizer)(self.loss.parameters())
        self.budget = frea_budget(cfg)
        iterations = int(self.budget["iterations"])
        self.sched = torch.optim.lr_scheduler.LambdaLR(self.opt, lambda k: max(0.0, 1.0 - k / iterations))
        self.reward = FREAReward(**a.reward)
        limits = (float(a.control_limits.acceleration), float(a.control_limits.steering))
        self.policy = FREAPolicy(self.actor, limits, float(a.goal_distance), mode="sample").to(self.device)
        self.env = make_batched_env(cfg, int(self.budget["worlds"]))  # world=torch: budget.frea.torch.worlds
        self.logger: CSVLogger | None = None

    def greedy_policy(self) -> FREAPolicy:
        """The policy as evaluated: ``u = tanh(mean)``."""
        return FREAPolicy(self.actor, self.policy.limits.tolist(), self.policy.goal_distance,
                          mode="greedy").to(self.device).eval()

    # --- checkpoints (forsim.checkpoint) ---

    def checkpointed(self) -> dict:
        return {"actor": self.actor, "critic": self.critic, "opt": self.opt, "sched": self.sched}

    # --- one iteration ---

    def collect(self, iteration: int) -> TensorDict:
        self.env.set_seed(collection_seed(self.cfg, iteration))
        # highway-env's steps are the host's: the window goes to the device once
        return collect(self.env, self.policy, int(self.budget["steps_per_iteration"])).to(self.device)

    def feasibility_values(self, scene: Scene, next_scene: Scene) -> dict[str, torch.Tensor]:
        """``V_h`` and the constraint at ``s`` and ``s'`` for each step ``[T]``."""
        f = self.cfg.algo.feasibility
        k, delta = int(f.neighbours), float(f.delta)
        with torch.no_grad():
            value = self.feasibility.value(av_observation(scene, int(f.state_neighbours)))[..., 0]
            next_value = self.feasibility.value(av_observation(next_scene, int(f.state_neighbours)))[..., 0]
        return {"value_h": value, "next_value_h": next_value, "violated": av_violates(scene, delta, k),
                "next_violated": av_violates(next_scene, delta, k)}

    def rows(self, batch: TensorDict) -> tuple[TensorDict, dict[str, float]]:
        """The rows of the occupied slots with their advantage (module docstring), and what they say of the
        closed loop (mean reward, return per CBV episode, goals, collisions, share outside the LFR). A batch of
        ``E`` worlds (``world=torch``: ``[E, T]``) is each world's time-ordered window in turn."""
        windows = [batch[e] for e in range(batch.batch_size[0])] if batch.batch_dims == 2 else [batch]
        parts = [self.window_rows(w) for w in windows]
        out = torch.cat([rows for rows, _ in parts])
        if len(out):  # A_r and A_h normalised over every world's rows, then FREA's switch
            valid = torch.ones(len(out), 1, dtype=torch.bool, device=out["advantage"].device)
            reward_adv = normalize(out["advantage"], valid)
            if self.mode == "adv":
                feas_adv = normalize(out.pop("feasibility_advantage"), valid)
                reward_adv = switched_advantage(reward_adv, feas_adv, out["value_h"], out["next_value_h"])
            out["advantage"] = reward_adv
        c = {k: torch.cat([flags[k] for _, flags in parts]) for k in parts[0][1]}
        mask = c["mask"]
        ends = int((c["done"] & mask).sum())
        stats = {"frea/reward_mean": float(c["reward"][mask].mean()) if mask.any() else 0.0,
                 "frea/return_per_cbv_episode": float(c["reward"][mask].sum()) / max(ends, 1),
                 "frea/goals_reached": int(c["reached"].sum()),
                 "frea/cbv_collisions": int((c["collision"] & mask).sum()),
                 "frea/cbv_hit_av": int((c["hit_av"] & mask).sum()), "frea/av_crashes": int(c["av_crashed"].sum()),
                 "frea/unsafe_ratio": float((out["next_value_h"] > 0).float().mean()) if len(out) else 0.0,
                 "frea/violations": int(c["next_violated"].sum())}
        return out, stats

    def window_rows(self, batch: TensorDict) -> tuple[TensorDict, dict[str, torch.Tensor]]:
        """:meth:`rows` of one world's window ``[T]``: its rows, and the flags its statistics count (``reward, mask,
        done, reached, collision, hit_av [T, n]``, ``av_crashed, next_violated [T]``)."""
        T = batch.batch_size[0]
        agents, nxt = batch[GROUP], batch["next", GROUP]
        n = agents.batch_size[1]
        scene, next_scene = scene_of(batch), Scene.from_tensordict(batch["next", "scene"])
        mask = agents["mask"]
        rows = next_rows(next_scene, agents["vehicle_id"])
        present = rows >= 0
        goal_xy, goal_yaw = goal_point(next_scene, float(self.cfg.algo.goal_distance))
        next_obs = cbv_observation(next_scene, rows, goal_xy, goal_yaw)
        obs = agents["observation"]
        collision = nxt["collision"][..., 0]
        av_crashed = batch["next", "terminated"].reshape(T)
        hit_av = hits_av(next_scene, rows, collision, av_crashed, self.reward.av_contact)
        d, d_next = obs[..., 3 * 6 + GOAL_DISTANCE], next_obs[..., 3 * 6 + GOAL_DISTANCE]
        reward = self.reward(d, d_next, present, collision, hit_av) * mask
        reached = self.reward.reached(d_next, present) & mask
        last = torch.zeros(T, n, dtype=torch.bool, device=mask.device)
        last[-1] = True
        episode_done = batch["next", "done"].reshape(T, 1)
        done = nxt["done"][..., 0] | episode_done | last | reached | ~present | ~mask
        terminated = nxt["terminated"][..., 0] | av_crashed[:, None] | reached
        feas = {k: v[:, None].expand(T, n) for k, v in self.feasibility_values(scene, next_scene).items()}
        if self.mode == "rs":
            reward = shaped_reward(reward, feas["next_value_h"], float(self.cfg.algo.shaping_scale)) * mask
        td = TensorDict(
            observation=obs, action=agents["raw_action"], action_log_prob=agents["action_log_prob"], mask=mask,
            next=TensorDict(observation=next_obs, reward=reward[..., None], done=done[..., None],
                            terminated=terminated[..., None], batch_size=[T, n]),
            batch_size=[T, n], **{k: v[..., None] for k, v in feas.items()},
        ).transpose(0, 1).contiguous()  # [n, T]: time last, as GAE expects
        with torch.no_grad():
            self.loss.value_estimator(td)  # A_r ("advantage") and the value target, along each slot's time
        if self.mode == "adv":
            g = self.cfg.algo.gae
            td["feasibility_advantage"] = feasibility_advantage(
                td["value_h"], td["next_value_h"], td["violated"], td["next_violated"], td["next", "done"],
                float(g.gamma), float(g.lmbda), float(self.cfg.algo.feasibility.unsafe))
        flags = {"reward": reward, "mask": mask, "done": done, "reached": reached, "collision": collision,
                 "hit_av": hit_av, "av_crashed": av_crashed, "next_violated": feas["next_violated"][:, 0]}
        return td[td["mask"]], flags

    def update(self, rows: TensorDict) -> dict[str, float]:
        a = self.cfg.algo
        bs = int(a.batch_size)
        rb = ReplayBuffer(storage=LazyTensorStorage(len(rows), device=rows["observation"].device),
                          sampler=SamplerWithoutReplacement(), batch_size=bs)
        rb.extend(rows)
        sums: dict[str, float] = {}
        count = 0
        for _ in range(int(a.epochs) * math.ceil(len(rows) / bs)):
            terms = self.loss(rb.sample())
            total = total_loss(terms)
            self.opt.zero_grad(set_to_none=True)
            total.backward()
            # Actor and critic are clipped apart, as FREA's two optimisers are.
            grad_actor = torch.nn.utils.clip_grad_norm_(self.actor.parameters(), float(a.max_grad_norm))
            grad_critic = torch.nn.utils.clip_grad_norm_(self.critic.parameters(), float(a.max_grad_norm))
            self.opt.step()
            record = {k: v.item() for k, v in terms.items() if v.numel() == 1}
            record.update(loss_total=float(total.detach()), grad_norm_actor=float(grad_actor),
                          grad_norm_critic=float(grad_critic))
            for k, v in record.items():
                sums[k] = sums.get(k, 0.0) + v
            count += 1
        return {**{k: v / max(count, 1) for k, v in sums.items()}, "optimizer_steps": count}

    def run(self) -> FREAPolicy:
        """Train for ``budget.frea.iterations`` (resuming after the last checkpoint); the greedy policy."""
        iterations = int(self.budget["iterations"])
        ckpt = self.load()
        start = 0 if ckpt is None else int(ckpt["iteration"])
        if start >= iterations:
            log.info("run folder %s is already complete (%d FREA iterations): not training again", self.run_dir,
                     iterations)
            return self.greedy_policy()
        truncate_scalars(self.run_dir, start)  # rows of an attempt that did not reach a checkpoint
        self.logger = CSVLogger(exp_name="finetune", log_dir=str(self.run_dir))
        bar = tqdm(range(start, iterations), desc="FREA PPO", unit="iter", initial=start, total=iterations,
                   disable=not self.progress)
        for it in bar:
            t0 = time.perf_counter()
            batch = self.collect(it)
            t_collect = time.perf_counter() - t0
            rows, scalars = self.rows(batch)
            if len(rows):
                scalars.update(self.update(rows))
            scalars.update({"rows": len(rows), "lr": self.opt.param_groups[0]["lr"], "time/collect_s": t_collect,
                            "time/update_s": time.perf_counter() - t0 - t_collect})
            self.sched.step()
            for key, value in scalars.items():
                self.logger.log_scalar(key, value, step=it + 1)
            self.save(it + 1, scalars)
            bar.set_postfix(reward=f"{scalars['frea/reward_mean']:.3f}", rows=len(rows))
        return self.greedy_policy()


def frea_stage(cfg: Any, feasibility: FeasibilityModel, run_dir: Path) -> FREAPolicy:
    """Train FREA's CBV policy from scratch (module docstring); returns the greedy policy to evaluate."""
    return FREATrainer(cfg, feasibility, run_dir).run()
