"""Closed-loop fine-tuning through TorchRL (paper Algorithm 1).

Per iteration:

1. the old policy <- the policy (only the scoring head differs from the pre-trained planner);
2. a ``torchrl.collectors.Collector`` drives ``BatchedTrafficEnv`` (``budget.finetune.torch_worlds`` worlds, on either
   world: ``forsim.envs.worlds``) for ``budget.finetune.steps_per_iteration``
   real decision steps, the CBVs executing the candidate chosen by the algorithm's acting rule
   (``cfg.algo.act``: greedy or sampled);
3. the collected batch is turned into one row per (step, occupied CBV slot) with what the algorithm
   needs: group advantages from the forward simulation (``forsim.rollout.hook``, rift / grpo), GAE
   (ppo / rtr), returns (reinforce / rs), the teacher's candidate or reward (sft / rtr / rs), the
   pre-trained policy's logits (grpo);
4. the rows go into a ``ReplayBuffer`` (``LazyTensorStorage``, ``SamplerWithoutReplacement``) and
   ``cfg.algo.epochs`` epochs of ``cfg.algo.batch_size`` mini-batches train the algorithm's ``LossModule`` (the scoring
   head, plus the value net for ppo / rtr) with AdamW and a gradient-norm clip, the learning rate stepped per epoch by
   ``cfg.schedule`` (:mod:`forsim.schedule`: RIFT's warm-up cosine, each iteration's peak 0.9 x the last's, on a fresh
   optimiser; ``schedule=constant``); for prediction-based
   rollouts (``others=single|stepwise``) with rift / grpo the predictor is fine-tuned on the same
   batch with its composite loss, the targets being the real futures of the other agents.

Scalars go to TorchRL's ``CSVLogger`` (``<run>/finetune/scalars/*.csv``, one row per iteration). After
every iteration a checkpoint (policy, predictor, value net, optimisers, RNG states, iteration) is
written atomically to ``<run>/finetune.pt``; running the same command on the same run folder resumes
after the last complete iteration (the checkpoint holds the collector's running episodes too, so a
resumed run ends with the same weights as an uninterrupted one), and a complete run is not recomputed.

Collection (``cfg.collection``): ``continuous`` (the default), the batched world's episodes run on across the
iterations, as RIFT collects across its rounds, so fine-tuning sees whole episodes and not only their first
``steps_per_iteration / torch_worlds`` decision steps; ``fresh``, each iteration starts new episodes from seeds of its
own. highway-env's world (``world=highway_env``) always starts afresh: it cannot be checkpointed cheaply, and its
one-world window (``steps_per_iteration`` steps) spans most of an episode already.
A NaN or infinite loss stops the run naming the term; the last good checkpoint stays.
"""

from __future__ import annotations

import copy
import csv
import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from hydra.utils import instantiate
from omegaconf import DictConfig
from tensordict import TensorDict
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.data.replay_buffers.samplers import SamplerWithoutReplacement
from torchrl.record.loggers.csv import CSVLogger
from tqdm.auto import tqdm

from forsim.algos import Need, make_loss, make_teacher, teacher_candidate, teacher_reward
from forsim.budget import stage_problems
from forsim.checkpoint import Checkpointed
from forsim.checks import check
from forsim.demos import SEED_OFFSETS, SEED_STRIDE, episode_seeds
from forsim.device import run_device
from forsim.envs.batched import GROUP, make_batched_env
from forsim.envs.checks import collection_problems
from forsim.fidelity import stage_a_scalars
from forsim.fidelity.real import real_collisions, real_futures
from forsim.models.planner import Planner
from forsim.models.predictor import Predictor, predictor_loss
from forsim.policy import TrafficPolicy, scene_of
from forsim.pretrain import Pretrained
from forsim.pretrain import batch as pretrain_batch
from forsim.probe import ProbeSet
from forsim.recipes import algo_problems
from forsim.rollout.hook import ForwardSimulationHook
from forsim.schedule_checks import schedule_problems

log = logging.getLogger(__name__)

CHECKPOINT = "finetune.pt"
CHECKPOINT_VERSION = 2  # 2: the collector's running episodes ("episodes")
# The rows' keys that only the fidelity curve and the collection's scalars read, kept out of the replay buffer.
FIDELITY_KEYS = ("real_collision", "real_known", "virtual_center_states", "virtual_collision",
                 "virtual_conflict")
# Episode seeds of collection start after the driving logs' ones (same "train" range), one block of
# this many per iteration so that every iteration starts from a seed of its own.
SEEDS_PER_ITERATION = 1000


class NonFiniteLossError(FloatingPointError):
    """A loss term became NaN or infinite; the run stops, keeping the last good checkpoint."""


@dataclass
class FineTuned:
    planner: Planner
    predictor: Predictor
    value_net: nn.Module | None = None
    metrics: dict = field(default_factory=dict)


def collection_seed(cfg: DictConfig, iteration: int) -> int:
    """First highway-env seed of an iteration's collection: in the run seed's training range, after the
    driving logs' episodes."""
    first = episode_seeds("train", int(cfg.seed), int(cfg.budget.demos.episodes) + 1)[-1]
    seed = first + iteration * SEEDS_PER_ITERATION
    assert seed < int(cfg.seed) * SEED_STRIDE + SEED_OFFSETS["probe"], "collection seeds ran into the probe range"
    return seed


class RunningEpisodes:
    """A batched env's running episodes as a checkpoint part (``state_dict`` / ``load_state_dict``:
    :meth:`forsim.envs.batched.BatchedTrafficEnv.episodes_state`); None before the first collection."""

    def __init__(self, env) -> None:
        self.env = env

    def state_dict(self) -> dict:
        return self.env.episodes_state()

    def load_state_dict(self, state: dict) -> None:
        self.env.load_episodes_state(state)


def total_loss(terms: TensorDict) -> torch.Tensor:
    """The sum of a loss's ``loss_*`` terms, to back-propagate; raises :class:`NonFiniteLossError` naming the
    first term (or diagnostic) that is NaN or infinite."""
    total = 0.0
    for key, value in terms.items():
        if not torch.isfinite(value).all():
            raise NonFiniteLossError(f"{key} is {value.item()}")
        if key.startswith("loss_"):
            total = total + value
    return total


def truncate_scalars(run_dir: Path, iteration: int) -> None:
    """Drop the CSV rows of ``<run_dir>/finetune/scalars`` logged after ``iteration`` (an iteration that did not
    complete; all of them for a run that starts afresh), keeping the logger's ``\n`` line endings."""
    folder = Path(run_dir) / "finetune" / "scalars"
    for path in folder.rglob("*.csv") if folder.exists() else []:
        with path.open(newline="") as f:
            rows = [r for r in csv.reader(f) if r and int(float(r[0])) <= iteration]
        with path.open("w", newline="") as f:
            csv.writer(f, lineterminator="\n").writerows(rows)


def collection_scalars(rows: TensorDict, steps: TensorDict) -> dict[str, float]:
    """The states the iteration's rows saw: their mean time into the episode [s] (``collection/episode_time_s``),
    and, where the forward simulation ran, the share of rows with a virtual conflict (some candidate collides,
    ``collection/conflict_share``)."""
    time = steps["scene"].time[rows["step"]].float()
    out = {"collection/episode_time_s": float(time.mean()) if len(rows) else float("nan")}
    if "virtual_conflict" in rows.keys():
        out["collection/conflict_share"] = float(rows["virtual_conflict"].float().mean()) if len(rows) else float("nan")
    return out


def closed_loop_scalars(batch: TensorDict, reward_name: str) -> dict[str, float]:
    """What the collected window says of the policy in closed loop: the mean CBV reward per decision
    step (under the collection's reward model, ``reward_name``), CBV collisions and off-road steps, and
    the episodes that ended."""
    mask = batch[GROUP, "mask"]
    reward = batch["next", GROUP, "reward"][mask]
    return {f"closed_loop/reward_{reward_name}": float(reward.mean()) if mask.any() else 0.0,
            "closed_loop/collisions": int(batch["next", GROUP, "collision"].sum()),
            "closed_loop/offroad": int(batch["next", GROUP, "offroad"].sum()),
            "closed_loop/episodes": int(batch["next", "done"].sum())}


# --- the trainer ---------------------------------------------------------------------------------


class FineTuner(Checkpointed):
    """Algorithm 1 for ``cfg`` from the pre-trained planner and predictor, in ``run_dir``."""

    checkpoint_name, checkpoint_version = CHECKPOINT, CHECKPOINT_VERSION

    def __init__(self, cfg: DictConfig, pre: Pretrained, run_dir: Path, progress: bool = True) -> None:
        check(stage_problems("finetune", cfg.budget.finetune) + algo_problems(cfg.algo) + schedule_problems(cfg)
              + collection_problems(cfg))
        self.cfg, self.run_dir, self.progress = cfg, Path(run_dir), progress
        a, m = cfg.algo, cfg.model
        self.dt, self.device = float(cfg.env.dt), run_device(cfg)
        self.planner = copy.deepcopy(pre.planner).to(self.device)
        for p in self.planner.parameters():
            p.requires_grad_(False)
        self.planner.score_head.requires_grad_(True)
        self.old_planner = copy.deepcopy(self.planner).requires_grad_(False).eval()
        self.ref_planner = pre.planner.to(self.device)  # frozen pre-trained (GRPO's KL reference, the probe's IL)
        self.predictor = copy.deepcopy(pre.predictor).requires_grad_(False).eval().to(self.device)
        self.loss = make_loss(a, self.planner).to(self.device)  # and its value net
        self.needs = self.loss.needs
        self.teacher = make_teacher(a, int(m.horizon), self.dt)
        if Need.TEACHER in self.needs and self.teacher is None:
            raise ValueError(f"algo={a.name}: its loss needs a teacher; add '- /teacher@teacher: idm_mobil' to "
                             "the algo's defaults list")
        uses_rollout = Need.GROUP_ADVANTAGE in self.needs
        self.hook = ForwardSimulationHook.from_cfg(cfg, self.old_planner, self.predictor) if uses_rollout else None
        self.train_predictor = uses_rollout and self.hook.simulator.others.uses_predictor
        self.params = list(self.loss.parameters())
        self.make_optimizer = instantiate(a.optimizer)  # a partial: the parameters are given here
        self.opt = self.make_optimizer(self.params)
        self.make_schedule = instantiate(cfg.schedule.build)  # a partial: (optimiser, iteration, epochs)
        self.pred_opt = None
        if self.train_predictor:
            self.predictor.requires_grad_(True)
            self.pred_opt = self.make_optimizer(self.predictor.parameters())
        # The real step's reward: the algo's own (cfg.algo.step_reward, a reward config) or the run's.
        reward = a.get("step_reward") or cfg.reward
        # budget.finetune.torch_worlds worlds at once, on either world
        self.env = make_batched_env(cfg, int(cfg.budget.finetune.torch_worlds), reward=reward)
        self.policy = TrafficPolicy(self.old_planner, m, mode=a.get("act", "greedy"))
        # collection=continuous on the batched world: its episodes go on from one iteration to the next
        self.continuous = cfg.get("collection", "continuous") == "continuous" and hasattr(self.env, "carry_on")
        self.logger: CSVLogger | None = None

    # --- checkpoints (forsim.checkpoint) ---

    def checkpointed(self) -> dict:
        return {"planner": self.planner, "predictor": self.predictor,
                "value_net": getattr(self.loss, "value_net", None), "opt": self.opt, "pred_opt": self.pred_opt,
                "episodes": RunningEpisodes(self.env) if self.continuous else None}

    def checkpoint_extras(self) -> dict:
        return {"iterations": int(self.cfg.budget.finetune.iterations)}

    # --- one iteration ---

    def collect(self, iteration: int) -> TensorDict:
        self.old_planner.load_state_dict(self.planner.state_dict())
        if self.continuous and iteration > 0:  # the episodes of the last iteration (or of the checkpoint) go on
            self.env.carry_on()
            available = int(self.cfg.budget.finetune.iterations) * SEEDS_PER_ITERATION
            if self.env.next_seed > collection_seed(self.cfg, 0) + available:
                raise RuntimeError(f"collection=continuous started more than {available} episodes, beyond the run's "
                                   "collection seeds: use collection=fresh")
        else:
            self.env.set_seed(collection_seed(self.cfg, iteration))
        steps = int(self.cfg.budget.finetune.steps_per_iteration)
        collector = Collector(self.env, self.policy, frames_per_batch=steps, total_frames=steps,
                              auto_register_policy_transforms=False)
        try:
            batch = next(iter(collector))
        finally:
            collector.shutdown()
        return batch.to(self.device)  # highway-env's steps are the host's: the window goes to the device once

    def rows(self, batch: TensorDict) -> tuple[TensorDict, TensorDict]:
        """One row per (step, occupied slot) with the keys of ``forsim.algos``' data contract, and the
        collected steps as driving logs (scene, real futures) for the predictor. A batch of ``E`` worlds
        (``world=torch``: ``[E, T]``) is each world's time-ordered window in turn, its rows' ``step`` indexing the
        concatenated steps ``[E T]``."""
        if batch.batch_dims == 2:
            T = batch.batch_size[1]
            parts = [self.window_rows(batch[e]) for e in range(batch.batch_size[0])]
            for e, (rows, _) in enumerate(parts):
                rows["step"] = rows["step"] + e * T
            rows, steps = torch.cat([r for r, _ in parts]), torch.cat([s for _, s in parts])
        else:
            rows, steps = self.window_rows(batch)
        if Need.GROUP_ADVANTAGE in self.needs:  # one forward simulation over every row of every world
            rows = self.hook.rows(rows, steps["scene"][rows["step"]])
        return rows, steps

    def window_rows(self, batch: TensorDict) -> tuple[TensorDict, TensorDict]:
        """:meth:`rows` of one world's window ``[T]``, but the group advantages (:meth:`rows` adds them)."""
        T = batch.batch_size[0]
        a, nxt = batch[GROUP], batch["next", GROUP]
        n = a.batch_size[1]
        episode_done = batch["next", "done"].reshape(T, 1).expand(T, n)
        device = a["mask"].device
        last = torch.zeros(T, n, dtype=torch.bool, device=device)
        last[-1] = True
        next_embedding = torch.cat([a["embedding"][1:], self.policy.plan(batch["next"][-1])["embedding"][None]])
        done = batch["next", "done"].reshape(T)
        episode = torch.cat([done.new_zeros(1, dtype=torch.long), done[:-1].long().cumsum(0)])
        horizon = int(self.cfg.model.horizon)
        # what the real world did within each row's horizon: the fidelity curve's real side (forsim.fidelity)
        real_collision, real_known = real_collisions(a["vehicle_id"], nxt["collision"].reshape(T, n), episode,
                                                     self.env.frames, horizon)
        td = TensorDict(
            real_collision=real_collision, real_known=real_known,
            query=a["query"], valid=a["cand_valid"], action=a["action_index"], old_logits=a["logits"],
            action_log_prob=a["action_log_prob"], embedding=a["embedding"], mask=a["mask"],
            candidates=a["candidates"], ref_index=a["ref_index"], agent_index=a["agent_index"],
            step=torch.arange(T, device=device)[:, None].expand(T, n).clone(),
            next=TensorDict(
                reward=nxt["reward"], embedding=next_embedding,
                done=(nxt["done"].squeeze(-1) | episode_done | last)[..., None],
                terminated=(nxt["terminated"].squeeze(-1) | batch["next", "terminated"].reshape(T, 1))[..., None],
                batch_size=[T, n]),
            batch_size=[T, n],
        )
        scene = scene_of(batch)
        if Need.TEACHER in self.needs:
            dec = self.teacher.decide(scene[:, None].expand(T, n), a["agent_index"].clamp_min(0))
            td["teacher_index"] = teacher_candidate(dec.lane, dec.speed, td["candidates"],
                                                    td["ref_index"], td["valid"]).masked_fill(~td["mask"], -1)
            td["teacher_reward"] = teacher_reward(dec.speed, td["candidates"], td["action"]) * td["mask"]
        if Need.REF_LOGITS in self.needs:
            with torch.no_grad():
                td["ref_logits"] = self.ref_planner.score_head(td["query"], td["valid"])
        td = td.transpose(0, 1).contiguous()  # [n, T]: time last, as GAE and returns expect
        if Need.ADVANTAGE in self.needs:
            with torch.no_grad():
                self.loss.value_estimator(td)
        if Need.RETURNS in self.needs:
            self.loss.compute_returns(td)
        rows = td[td["mask"]]
        future, future_valid = real_futures(scene, episode, self.env.frames, horizon)
        steps = TensorDict(scene=scene, future=future, future_valid=future_valid, batch_size=[T])
        return rows, steps

    def start_round(self, iteration: int) -> torch.optim.lr_scheduler.LRScheduler:
        """The learning-rate schedule of round ``iteration`` (``cfg.schedule``, :mod:`forsim.schedule`), on a fresh
        optimiser where the protocol starts each round with one (RIFT's)."""
        if self.cfg.schedule.fresh_optimizer:
            self.opt = self.make_optimizer(self.params)
        return self.make_schedule(self.opt, iteration=iteration, epochs=int(self.cfg.algo.epochs))

    def update(self, rows: TensorDict, steps: TensorDict, iteration: int = 0) -> dict[str, float]:
        """Round ``iteration``'s ``algo.epochs`` passes over ``rows`` in mini-batches of ``algo.batch_size``, the
        learning rate stepped after each pass (:meth:`start_round`); the mean of each loss term and diagnostic, the
        mean learning rate (``lr``) and the optimiser steps."""
        bs = int(self.cfg.algo.batch_size)
        rb = ReplayBuffer(storage=LazyTensorStorage(len(rows), device=rows["query"].device),
                          sampler=SamplerWithoutReplacement(), batch_size=bs)
        rb.extend(rows.exclude("candidates", *FIDELITY_KEYS))
        schedule = self.start_round(iteration)
        sums: dict[str, float] = {}
        count = 0
        for _ in range(int(self.cfg.algo.epochs)):
            lr = self.opt.param_groups[0]["lr"]
            for _ in range(math.ceil(len(rows) / bs)):
                mb = rb.sample()
                terms = self.loss(mb)
                total = total_loss(terms)
                self.opt.zero_grad(set_to_none=True)
                total.backward()
                grad_norm = torch.nn.utils.clip_grad_norm_(self.params, float(self.cfg.algo.max_grad_norm))
                self.opt.step()
                record = {k: v.item() for k, v in terms.items() if v.numel() == 1}
                record.update(loss_total=float(total.detach()), grad_norm=float(grad_norm), lr=lr)
                if self.train_predictor:
                    record.update(self.predictor_step(steps, mb))
                for k, v in record.items():
                    sums[k] = sums.get(k, 0.0) + v
                count += 1
            schedule.step()
        return {**{k: v / max(count, 1) for k, v in sums.items()}, "optimizer_steps": count}

    def fidelity(self, rows: TensorDict, steps: TensorDict) -> dict[str, float]:
        """The fidelity curve's scalars (:func:`forsim.fidelity.stage_a_scalars`) of the rows whose horizon the
        window saw: their executed candidates' virtual rollouts (written by the hook) against the real futures.
        A window shorter than the horizon sees few (only those that collided): NaN where a measure has none."""
        known = rows[rows["real_known"]]
        index = (known["step"], known["agent_index"])
        return stage_a_scalars({"center_states": known["virtual_center_states"],
                                "collision": known["virtual_collision"]}, known["real_collision"],
                               steps["future"][index], steps["future_valid"][index], self.dt)

    def predictor_step(self, steps: TensorDict, mb: TensorDict) -> dict[str, float]:
        """One composite-loss step of the predictor on the mini-batch's (step, CBV) pairs."""
        pairs = torch.stack([mb["step"], mb["agent_index"]], dim=-1)
        b = pretrain_batch(steps, pairs, self.cfg.model)
        self.predictor.train()
        out = predictor_loss(self.predictor(b["features"])["trajectories"], b["neighbor_target"],
                             b["neighbor_valid"], self.dt)
        if not torch.isfinite(out["loss"]):
            raise NonFiniteLossError(f"loss_predictor is {out['loss'].item()}")
        self.pred_opt.zero_grad(set_to_none=True)
        out["loss"].backward()
        torch.nn.utils.clip_grad_norm_(self.predictor.parameters(), float(self.cfg.algo.max_grad_norm))
        self.pred_opt.step()
        self.predictor.eval()
        return {f"predictor/{k}": v.item() for k, v in out.items()}

    def run(self) -> FineTuned:
        f = self.cfg.budget.finetune
        iterations = int(f.iterations)
        ckpt = self.load()
        start = 0 if ckpt is None else int(ckpt["iteration"])
        metrics = {} if ckpt is None else ckpt["metrics"]
        value_net = getattr(self.loss, "value_net", None)
        if start >= iterations:
            log.info("run folder %s is already complete (%d iterations): not fine-tuning again", self.run_dir,
                     iterations)
            return FineTuned(self.planner, self.predictor, value_net, metrics)
        if start:
            log.info("resuming after iteration %d of %d from %s", start, iterations, self.checkpoint_path)
        truncate_scalars(self.run_dir, start)  # rows of an attempt that did not reach a checkpoint
        probe = ProbeSet.from_cfg(self.cfg, self.ref_planner)  # built only when there are iterations to measure
        self.logger = CSVLogger(exp_name="finetune", log_dir=str(self.run_dir))
        bar = tqdm(range(start, iterations), desc=f"fine-tuning ({self.cfg.algo.name})", unit="iter",
                   initial=start, total=iterations, disable=not self.progress)
        for it in bar:
            t0 = time.perf_counter()
            batch = self.collect(it)
            t_collect = time.perf_counter() - t0
            rows, steps = self.rows(batch)
            t_rows = time.perf_counter() - t0 - t_collect
            try:
                scalars = self.update(rows, steps, it)
            except NonFiniteLossError as err:
                raise NonFiniteLossError(f"{err} at iteration {it + 1}: stopping; the last good checkpoint "
                                         f"(iteration {start if it == start else it}) is kept in "
                                         f"{self.checkpoint_path}") from None
            scalars.update(probe.measure(self.planner))
            scalars.update(closed_loop_scalars(batch, self.env.reward_model.name))
            scalars.update(collection_scalars(rows, steps))
            scalars.update({"rows": len(rows), "time/steps_per_s": batch.numel() / t_collect,
                            "time/collect_s": t_collect, "time/advantage_s": t_rows,
                            "time/update_s": time.perf_counter() - t0 - t_collect - t_rows})
            if Need.GROUP_ADVANTAGE in self.needs:  # the forward simulation's returns of every candidate
                valid = rows["valid"]
                r = rows["returns"]
                scalars["return_mean"] = float(r[valid].mean())
                spread = torch.where(valid, r, torch.nan)
                scalars["return_group_std"] = float(np.nanmean(np.nanstd(spread.cpu().numpy(), axis=-1)))
                scalars.update(self.fidelity(rows, steps))
            for key, value in scalars.items():
                self.logger.log_scalar(key, value, step=it + 1)
            metrics = scalars
            self.save(it + 1, metrics)
            bar.set_postfix(loss=f"{scalars.get('loss_total', 0):.3f}", rows=len(rows))
        return FineTuned(self.planner, self.predictor, value_net, metrics)


def finetune_stage(cfg: Any, pre: Pretrained, run_dir: Path) -> FineTuned:
    """Stage 3: fine-tune the pre-trained policy with ``cfg.algo`` (an algo without a loss, ``il``: no
    update, the pre-trained policy as is)."""
    if cfg.algo.get("loss") is None:
        log.info("algo=%s has no loss: no fine-tuning, the pre-trained policy is evaluated as is", cfg.algo.name)
        return FineTuned(pre.planner, pre.predictor)
    return FineTuner(cfg, pre, run_dir).run()

