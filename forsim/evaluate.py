"""Closed-loop evaluation: the traffic policy drives the CBVs on evaluation seeds, greedy.

``run_episodes`` plays one episode per evaluation seed (``forsim.demos.episode_seeds``
``"eval"``: disjoint from every training seed, and the same for every row of a seed, so rows drive the
same scenarios) with the AV rule-based and each CBV executing its highest-score candidate, and returns
a per-tick log (10 Hz, one row per agent in the Scene per frame) so that metrics can be recomputed
without re-running. One loop serves both worlds (``BatchedTrafficEnv`` on ``forsim.envs.worlds``: ``world=torch``
plays ``world.batch`` episodes side by side, ``world=highway_env`` one at a time per process). ``evaluate_stage``
saves it as ``eval_log.parquet`` in the run folder (:mod:`forsim.evallog`: its dtypes kept; ``read_eval_log`` reads
it, or an older run's ``eval_log.csv.gz``), the metrics of each episode alone and their per-episode parts
(``forsim.metrics.episode_metrics``) as ``episode_metrics.csv`` and, last, the paper's metrics (``forsim.metrics``:
collisions per km, off-road rate, route progress, ..., the mean reward R) in ``metrics.csv``: one row, one column per
metric plus the run's experiment, algo, rollout, others, demos, env, budget and seed.

Per-tick log columns: ``episode, seed, scenario, tick, time, agent_id, role (av | cbv | background),
cbv_slot, x, y, yaw, speed, acc, steer, length, width, on_road, crashed, reward``. ``scenario`` names the
episode's scenario (``env=mix`` draws one per episode seed, ``forsim.envs.mix``; otherwise always the env's).
Under ``env=mix`` the run folder also gets ``scenario_metrics.csv``: the metrics of each scenario's
episodes alone, one row per scenario (``scenario`` and the identity columns beside them). ``on_road`` is the
world's own ``Vehicle.on_road`` (each vehicle on its current lane of the whole road; the torch world's equals
highway-env's, tested row for row);
``crashed`` is highway-env's flag at the end of the decision step the tick belongs to (a vehicle, once
crashed, stays crashed). ``reward``: the run's reward model
(``cfg.reward``, the reward the forward simulation optimises; the env's per-slot
``("next", "agents", "reward")``, summed over the step's frames) for each CBV slot that drove a vehicle
during a decision step, on that vehicle's row at the step's last tick; NaN on every other row. The row's
role is the one after the step (as for every tick of the step): ``cbv``, or ``background`` where the
step freed the slot (a collision, leaving the road or the AV's neighbourhood), so the reward of such
a step is not lost. A vehicle that left the Scene (beyond ``scene.max_agents``) cannot carry its
reward: it is dropped with a warning.
"""

from __future__ import annotations

import copy
import logging
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch
from tensordict import TensorDictBase
from torchrl.envs.utils import step_mdp
from tqdm.auto import tqdm

from forsim.budget import stage_problems
from forsim.cache import atomic_write
from forsim.checks import check
from forsim.demos import episode_seeds, process_workers, spawn_pool
from forsim.device import run_device
from forsim.envs.batched import GROUP, make_batched_env
from forsim.envs.mix import is_mix
from forsim.evallog import EVAL_LOG, write_eval_log
from forsim.metrics import compute_metrics, episode_metrics
from forsim.models.planner import Planner
from forsim.policy import TrafficPolicy, scene_of
from forsim.rows import run_identity
from forsim.scene import ROLE_AV, ROLE_CBV, ROLE_PAD, AgentFeature

log = logging.getLogger(__name__)

ROLE_NAMES = {ROLE_AV: "av", ROLE_CBV: "cbv"}
COLUMNS = ["x", "y", "yaw", "speed", "length", "width", "acc", "steer"]


def _new_frames(obs: TensorDictBase, worlds: torch.Tensor, frames: int, episode: np.ndarray,
                        seed: np.ndarray, scenario: np.ndarray, tick0: np.ndarray, dt: float,
                        crashed: torch.Tensor, on_road: torch.Tensor) -> pd.DataFrame:
    """Rows of the ``frames`` newest history frames of the Scenes (all valid agents) of the worlds ``worlds [W]`` of an
    observation (Scene batch ``[E]``);
    ``episode, seed, scenario, tick0 [E]`` per world, ``crashed [E, V]`` each world's vehicles' crash flags (by id),
    ``on_road [E, frames, V]`` theirs at each new frame (``BatchedTrafficEnv.frame_on_road``: the world's own
    ``Vehicle.on_road``; the Scene's lanes would approximate it at a cost of 40% of the evaluation)."""
    scene = scene_of(obs)[worlds]
    hist = scene.agents[:, :, -frames:, :]  # [W, N, f, F]
    valid = scene.agent_valid[:, :, -frames:] & (scene.role != ROLE_PAD)[..., None]
    w_idx, n_idx, f_idx = valid.nonzero(as_tuple=True)
    rows = hist[w_idx, n_idx, f_idx].numpy()
    world = worlds[w_idx].numpy()
    ids = scene.agent_id[w_idx, n_idx]
    out = pd.DataFrame(rows[:, [int(getattr(AgentFeature, c.upper())) for c in COLUMNS]], columns=COLUMNS)
    tick = tick0[world] + f_idx.numpy()
    out.insert(0, "episode", episode[world])
    out.insert(1, "seed", seed[world])
    out.insert(2, "scenario", scenario[world])
    out.insert(3, "tick", tick)
    out.insert(4, "time", np.round(tick * dt, 6))
    out.insert(5, "agent_id", ids.numpy())
    roles = scene.role[w_idx, n_idx].numpy()
    out.insert(6, "role", [ROLE_NAMES.get(int(r), "background") for r in roles])
    out.insert(7, "cbv_slot", scene.cbv_slot[w_idx, n_idx].numpy())
    out["on_road"] = on_road[worlds[w_idx], f_idx, ids].numpy()
    out["crashed"] = crashed[worlds[w_idx], ids].numpy()
    out["_world"] = world
    out["_step"] = tick0[world]  # rows by step, then agent, then tick
    return out


def _step_rewards(rows: pd.DataFrame, td: TensorDictBase, last_tick: np.ndarray,
                          worlds: torch.Tensor) -> np.ndarray:
    """The ``reward`` column of one decision step's ``rows`` of the logged worlds ``worlds [W]`` (``rows._world``; see
    the module docstring): ``td`` is the step's root TensorDict (the observation the policy acted on and ``"next"``),
    ``last_tick [E]`` per world (a world whose episodes are all played steps on unlogged: its rewards are not looked
    for)."""
    drove = torch.zeros_like(td[GROUP, "mask"])
    drove[worlds] = td[GROUP, "mask"][worlds]
    e, k = drove.nonzero(as_tuple=True)
    rewards = pd.Series(td["next", GROUP, "reward"][e, k, 0].numpy().astype(np.float64),
                        index=pd.MultiIndex.from_arrays([e.numpy(), td[GROUP, "vehicle_id"][e, k].numpy()]))
    at_end = (rows.tick.to_numpy() == last_tick[rows._world.to_numpy()])
    keys = pd.MultiIndex.from_arrays([rows._world.to_numpy()[at_end], rows.agent_id.to_numpy()[at_end]])
    out = np.full(len(rows), np.nan)
    out[at_end] = rewards.reindex(keys).to_numpy()
    lost = rewards.index.difference(keys)
    if len(lost):
        log.warning("the reward of (world, vehicle) %s is not logged: no longer in the Scene", list(lost))
    return out


@torch.no_grad()
def run_episodes(env, policy: TrafficPolicy, seeds: list[int], progress: bool = True) -> pd.DataFrame:
    """The episodes of ``seeds`` on a ``BatchedTrafficEnv`` (either world, ``forsim.envs.worlds``); returns the per-tick
    log (see the module docstring; rows in episode, then tick order). Its ``E`` worlds play the episodes side by
    side, each world taking the next seed when its episode ends."""
    E, frames, dt = env.E, env.frames, env.dt
    queue = list(enumerate(seeds))
    episode, seed = np.full(E, -1), np.full(E, -1)
    tick = np.zeros(E, dtype=np.int64)
    active = np.zeros(E, dtype=bool)
    env.set_seed(int(seeds[0]) if seeds else 0)
    td = env.reset()

    def start(worlds: list[int]):
        starting = [queue.pop(0) for _ in worlds[: len(queue)]]
        for w, (i, s) in zip(worlds, starting, strict=False):
            episode[w], seed[w], tick[w], active[w] = i, s, 0, True
        for w in worlds[len(starting):]:
            active[w] = False
        return env.start([w for w, _ in zip(worlds, starting, strict=False)], [s for _, s in starting])

    td = start(list(range(E)))
    parts = []
    bar = tqdm(total=len(seeds), desc="evaluation", unit="episode", disable=not progress)
    while active.any():
        td = policy(td)
        td = env.step(td)
        step = td.cpu()  # the log is built on the host (a no-op on device=cpu): one copy per decision step
        obs = step["next"]
        worlds = torch.as_tensor(np.flatnonzero(active), device="cpu")  # rows of the host's copy
        scenario = np.array(env.world.scenario_names(), dtype=object)  # each world's episode's (env=mix)
        rows = _new_frames(obs, worlds, frames, episode, seed, scenario, tick + 1, dt,
                                   env.world.traffic.crashed.cpu(), env.frame_on_road.cpu())
        rows["reward"] = _step_rewards(rows, step, tick + frames, worlds)
        parts.append(rows.drop(columns="_world"))
        tick += frames
        done = obs["done"].reshape(-1).numpy() & active
        bar.update(int(done.sum()))
        td = step_mdp(td)
        if done.any():
            td = start(np.flatnonzero(done).tolist())
    bar.close()
    if not parts:
        return pd.DataFrame()
    out = pd.concat(parts, ignore_index=True).sort_values(["episode", "_step"], kind="stable")
    return out.drop(columns="_step").reset_index(drop=True)


def _play(cfg_plain: dict, planner, seeds: list[int], episodes: list[int], progress: bool) -> pd.DataFrame:
    """The episodes ``seeds`` (indices ``episodes``) with their own env and greedy policy (one process's
    share of :func:`play_evaluation`). ``planner``: a ``Planner`` (its greedy ``TrafficPolicy`` drives), or
    a greedy CBV policy module of its own (``algo=frea``'s ``forsim.frea.policy.FREAPolicy``)."""
    from omegaconf import OmegaConf

    cfg = OmegaConf.create(cfg_plain)
    planner = planner.to(run_device(cfg))  # a worker's copy comes from the host
    policy = TrafficPolicy(planner, cfg.model, mode="greedy") if isinstance(planner, Planner) else planner
    batch = min(int(OmegaConf.select(cfg, "world.batch", default=1)), len(seeds))  # highway-env: one at a time
    env = make_batched_env(cfg, batch, reward=cfg.reward, duration=float(cfg.budget.eval.duration))
    out = run_episodes(env, policy, seeds, progress)
    out["episode"] = np.asarray(episodes)[out["episode"].to_numpy()]
    return out


def _play_in_worker(cfg_plain: dict, planner, seeds: list[int], episodes: list[int]) -> pd.DataFrame:
    torch.set_num_threads(1)
    return _play(cfg_plain, planner, seeds, episodes, progress=False)


def play_evaluation(cfg: Any, planner, seeds: list[int], workers: int = 1) -> pd.DataFrame:
    """The greedy evaluation episodes of ``seeds`` (see the module docstring), in ``workers`` processes
    (each episode depends on its seed alone: the same log, in episode order, for any number)."""
    from omegaconf import OmegaConf

    plain = OmegaConf.to_container(cfg, resolve=True)
    workers = 1 if OmegaConf.select(cfg, "world.name") == "torch" else max(1, min(int(workers), len(seeds)))
    if workers == 1:
        return _play(plain, planner, seeds, list(range(len(seeds))), progress=True)
    shares = [list(range(len(seeds)))[k::workers] for k in range(workers)]  # interleaved: mixed lengths
    log.info("evaluation: %d episodes in %d processes", len(seeds), workers)
    host = copy.deepcopy(planner).cpu()  # each process places its copy (no device memory shared across processes)
    with spawn_pool(workers) as pool:
        parts = list(pool.map(_play_in_worker, [plain] * workers, [host] * workers,
                              [[seeds[i] for i in share] for share in shares], shares))
    return pd.concat(parts).sort_values("episode", kind="stable").reset_index(drop=True)


def eval_episodes(cfg: Any) -> int:
    """The evaluation's episodes: ``budget.eval.episodes`` on either world (a budget's default is per world,
    ``${forsim.by_world:...}``: ``world=torch`` plays its episodes side by side, so it plays more). The first ones
    of the seed's evaluation seeds, so a longer evaluation contains the shorter one's episodes."""
    check(stage_problems("eval", cfg.budget.eval))
    return int(cfg.budget.eval.episodes)


def evaluate_stage(cfg: Any, planner, run_dir: Path) -> dict:
    """Stage 4: evaluate ``planner`` (the fine-tuned one, or for ``algo=il`` the pre-trained one) on the
    evaluation seeds of ``cfg.seed``; writes ``eval_log.parquet``, ``episode_metrics.csv`` and, last,
    ``metrics.csv``. The env's reward is ``cfg.reward`` whatever the algo trains on (R measures it)."""
    seeds = episode_seeds("eval", int(cfg.seed), eval_episodes(cfg))
    log_df = play_evaluation(cfg, planner.eval(), seeds, workers=process_workers(cfg, len(seeds)))
    write_eval_log(run_dir / EVAL_LOG, log_df)
    write_episode_metrics(run_dir, log_df, cfg)
    if is_mix(cfg.env):
        write_scenario_metrics(run_dir, log_df, cfg)
    # Written last: its presence marks the run folder as complete (a rerun of a sweep skips it).
    metrics = write_metrics(run_dir, log_df, cfg)
    log.info("evaluation over %d episodes: %s", len(seeds), ", ".join(f"{k} {v:.3g}" for k, v in metrics.items()))
    return {"episodes": len(seeds), **metrics}


def write_metrics(run_dir: Path, log_df: pd.DataFrame, cfg: Any) -> dict[str, float]:
    """Compute the metrics of ``log_df`` (``forsim.metrics.compute_metrics`` with ``cfg.metrics``) and
    write ``<run_dir>/metrics.csv`` atomically: one row, the metric columns (registry order) then the
    identity columns (``forsim.rows.IDENTITY``, from ``cfg``). Returns the metrics."""
    metrics = compute_metrics(log_df, cfg.metrics)
    row = {**metrics, **run_identity(cfg)}
    atomic_write(Path(run_dir) / "metrics.csv", lambda p: pd.DataFrame([row]).to_csv(p, index=False))
    return metrics


def write_episode_metrics(run_dir: Path, log_df: pd.DataFrame, cfg: Any) -> pd.DataFrame:
    """Write ``<run_dir>/episode_metrics.csv`` atomically: ``forsim.metrics.episode_metrics`` of
    ``log_df`` with ``cfg.metrics`` (one row per evaluation episode). Returns the frame."""
    frame = episode_metrics(log_df, cfg.metrics)
    atomic_write(Path(run_dir) / "episode_metrics.csv", lambda p: frame.to_csv(p, index=False))
    return frame


def write_scenario_metrics(run_dir: Path, log_df: pd.DataFrame, cfg: Any) -> pd.DataFrame:
    """Write ``<run_dir>/scenario_metrics.csv`` atomically: per scenario of ``log_df`` (in order of first
    appearance), ``scenario``, the metrics of its episodes alone (``compute_metrics`` with ``cfg.metrics``)
    and the identity columns (``env`` stays the mix's). Returns the frame."""
    rows = [{"scenario": name, **compute_metrics(part, cfg.metrics), **run_identity(cfg)}
            for name, part in log_df.groupby("scenario", sort=False)]
    frame = pd.DataFrame(rows)
    atomic_write(Path(run_dir) / "scenario_metrics.csv", lambda p: frame.to_csv(p, index=False))
    return frame
