"""The driving logs: our "real-world dataset" for imitation pre-training.

Episodes of highway-env traffic in which every vehicle, the AV included, is an IDM/MOBIL driver
(``forsim.envs.world.World`` with no overrides). At every decision step (``env.decision_period``) the
exported ``Scene`` is recorded; after the episode each recorded agent gets its logged future, the
``AgentFeature`` rows of frames ``t + dt ... t + T dt`` (``T = cfg.model.horizon``).

Whose drivers and roads is the ``demos`` config group (``cfg.demos``): ``demos=human`` (the default)
draws, per episode, a road unlike the closed-loop world's and a population of ``HumanDriver``s with their
own IDM/MOBIL parameters, reaction times and lane wander (``conf/demos/human.yaml``), so that the
pre-trained policy meets a domain gap in closed loop, as a planner trained on nuPlan logs does in CARLA;
``demos=matched`` logs the closed-loop world's own drivers on its own road.

Decision steps are recorded at ``t = 0, period, ...`` while ``t < budget.demos.duration``; the world
then runs on for the last step's ``T`` frames so every future is complete, unless the AV crashes or
leaves the road first: the episode stops there (that frame is logged, later frames are not), and
the futures that reach past it are masked.

``logs`` is a ``TensorDict`` with batch ``[S]`` (all recorded steps of all episodes):

- ``scene``         ``Scene`` with batch ``[S]``
- ``future``        ``[S, N, T, F]`` float32, rows aligned with ``scene.agents``' agents
- ``future_valid``  ``[S, N, T]`` bool
- ``episode``       ``[S]`` int64: episode index (0 .. episodes-1)
- ``step``          ``[S]`` int64: decision step within the episode (time = step * decision_period)
- ``seed``          ``[S]`` int64: the episode's highway-env seed (``episode_seeds``)
"""

from __future__ import annotations

import dataclasses
import logging
import multiprocessing
import os
from collections.abc import Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict
from tqdm.auto import tqdm

from forsim.budget import SEED_OFFSETS, SEED_STRIDE, SEEDS_PER_KIND, stage_problems
from forsim.cache import CorruptCacheError, cached, config_hash, entry_path
from forsim.checks import check
from forsim.envs.mix import scene_shape
from forsim.plain import to_plain
from forsim.scene import MAX_BRANCHES, N_AGENT_FEATURES, ROUTE_LANES, Scene

log = logging.getLogger(__name__)

# Bump when the logs' content or layout changes: old cache files then fail to load. 2: Scene.lane_branches;
# 3: no U-turn successors at the intersection's outer nodes; 4: Scene.agent_route, the road draws per scenario;
# 5: lanes equally far from the AV (to 1e-9 m) keep their map order in the Scene (LANE_RANK_DECIMALS); 6: the
# batched world's float32 saturated steering keeps its sign (the roundabout's logs on world=torch change).
DEMOS_VERSION = 6


def episode_seeds(kind: str, seed: int, n: int) -> list[int]:
    """highway-env reset seeds of ``n`` episodes for run seed ``seed``.

    ``kind="train"`` (driving logs, collection): ``seed * 1_000_000 + i``; ``kind="probe"`` (the probe
    set of :mod:`forsim.probe`): ``seed * 1_000_000 + 400_000 + i``; ``kind="eval"`` (evaluation):
    ``seed * 1_000_000 + 500_000 + i``. The ranges never overlap, for any pair of run seeds, so no
    evaluation or probe scenario is ever seen in training.
    """
    if kind not in SEED_OFFSETS:
        raise ValueError(f"kind={kind!r}: one of {', '.join(SEED_OFFSETS)}")
    if not 0 <= n <= SEEDS_PER_KIND[kind]:
        raise ValueError(f"n={n}: at most {SEEDS_PER_KIND[kind]} {kind} episodes")
    if seed < 0:
        raise ValueError(f"seed={seed} must be >= 0")
    base = seed * SEED_STRIDE + SEED_OFFSETS[kind]
    return [base + i for i in range(n)]


def _futures(scenes: list[Scene], step_frames: np.ndarray, states, horizon: int):
    """``future [S, N, T, F]``, ``future_valid [S, N, T]`` from every frame's ``(ids, rows)``."""
    n_frames = len(states)
    n_ids = max(int(ids.max()) for ids, _ in states) + 1
    traj = np.zeros((n_frames, n_ids, N_AGENT_FEATURES), np.float32)
    traj_valid = np.zeros((n_frames, n_ids), bool)
    for f, (ids, rows) in enumerate(states):
        traj[f, ids] = rows
        traj_valid[f, ids] = True
    agent_id = torch.stack([s.agent_id for s in scenes]).numpy()  # [S, N]
    frame = step_frames[:, None] + 1 + np.arange(horizon)  # [S, T]
    in_log = frame < n_frames
    frame = np.minimum(frame, n_frames - 1)[:, None, :]
    ids = np.maximum(agent_id, 0)[:, :, None]
    future = traj[frame, ids]  # [S, N, T, F]
    valid = traj_valid[frame, ids] & in_log[:, None, :] & (agent_id >= 0)[:, :, None]
    future *= valid[..., None]
    return future, valid


def log_frames(env_cfg: Mapping, duration: float, horizon: int) -> int:
    """The frames an episode's logs may step: to its last decision frame before ``duration`` [s], then ``horizon``
    more (the last Scene's future), plus the first."""
    fpd = round(float(env_cfg["decision_period"]) / float(env_cfg["dt"]))
    return ((round(duration / float(env_cfg["dt"])) - 1) // fpd + 1) * fpd + horizon + 1


def _episode_logs(worlds, episode: int, seed: int, duration: float, horizon: int) -> dict | None:
    """One episode's logs as plain NumPy arrays (``scene`` a dict of the Scene's fields), or None if it recorded no
    decision step, played on ``worlds`` (one highway-env world, ``forsim.envs.worlds.HighwayEnvWorlds``) as the
    batched world's are (:func:`_batched_episodes`). NumPy, not tensors: a worker process hands it back by pickling."""
    worlds.reset([int(seed)])
    return _batched_episodes(worlds, [int(seed)], [episode], duration, horizon)[0]


_WORKER: dict = {}  # a log-building worker process's own world and settings (_init_worker)


def _highway_env_world(env_cfg: Any, duration: float, horizon: int, domain: Any):
    from forsim.envs.worlds import HighwayEnvWorlds

    return HighwayEnvWorlds(env_cfg, batch=1, duration=duration, domain=domain,
                            max_frames=log_frames(env_cfg, duration, horizon))


def _init_worker(env_cfg: Any, duration: float, horizon: int, domain: Any) -> None:
    torch.set_num_threads(1)
    _WORKER.update(world=_highway_env_world(env_cfg, duration, horizon, domain), duration=duration, horizon=horizon)


def _worker_episode(episode: int, seed: int) -> dict | None:
    return _episode_logs(_WORKER["world"], episode, seed, _WORKER["duration"], _WORKER["horizon"])


def build_demos(
    env_cfg: Any, seeds: Sequence[int], duration: float, horizon: int, progress: bool = True, domain: Any = None,
    workers: int = 1,
) -> TensorDict:
    """Driving logs of one episode per seed (see the module docstring); ``[S]`` TensorDict. ``domain``:
    ``cfg.demos`` (None: the world's own drivers and road). ``workers`` > 1 plays the episodes in that many
    processes (each with its own world; an episode depends on its seed alone, so the logs are the same)."""
    env_cfg, domain = to_plain(env_cfg), None if domain is None else to_plain(domain)
    bar = tqdm(total=len(seeds), desc="driving logs", unit="episode", disable=not progress)
    workers = max(1, min(int(workers), len(seeds)))
    if workers == 1:
        world = _highway_env_world(env_cfg, duration, horizon, domain)
        episodes = []
        for episode, seed in enumerate(seeds):
            episodes.append(_episode_logs(world, episode, int(seed), duration, horizon))
            bar.update()
    else:
        with spawn_pool(workers, initializer=_init_worker, initargs=(env_cfg, duration, horizon, domain)) as pool:
            futures = [pool.submit(_worker_episode, episode, int(seed)) for episode, seed in enumerate(seeds)]
            for future in as_completed(futures):
                future.result()
                bar.update()
            episodes = [f.result() for f in futures]
    bar.close()
    return join_episodes(episodes)


def join_episodes(episodes: list[dict | None]) -> TensorDict:
    """The ``[S]`` TensorDict of the logs of every episode (:func:`_episode_logs`'s dicts; None: nothing recorded)."""
    parts = [e for e in episodes if e is not None]
    if not parts:
        raise RuntimeError("no decision step was recorded: every episode ended at its first frame")
    joined = {k: np.concatenate([p[k] for p in parts]) for k in parts[0] if k != "scene"}
    scene = {k: torch.from_numpy(np.concatenate([p["scene"][k] for p in parts])) for k in parts[0]["scene"]}
    S = len(joined["episode"])
    return TensorDict(scene=Scene(**scene, batch_size=[S]), **{k: torch.from_numpy(v) for k, v in joined.items()},
                      batch_size=[S])


def batched_episode_logs(env_cfg: Any, seeds: Sequence[int], duration: float, horizon: int, batch: int,
                         device: str = "cpu", dtype: str = "float32", progress: bool = True,
                         domain: Any = None) -> list[dict | None]:
    """:func:`_episode_logs` of every seed, played ``batch`` at a time on the batched world (``world=torch``,
    the world's own drivers: ``demos=matched``). Each world records as ``_episode`` does: a Scene at every
    decision frame before ``duration`` until its AV crashes or leaves the road, every frame's vehicle states
    until then (or ``horizon`` frames past the last decision frame); the worlds that are over keep stepping
    unrecorded until the batch's last one is. ``domain``: ``cfg.demos`` (None: the world's own drivers)."""
    from forsim.envs.torch_world import DTYPES, TorchWorld

    frames = log_frames(to_plain(env_cfg), duration, horizon)

    out: list[dict | None] = []
    bar = tqdm(total=len(seeds), desc="driving logs (torch)", unit="episode", disable=not progress)
    for start in range(0, len(seeds), batch):
        chunk = [int(s) for s in seeds[start:start + batch]]
        world = TorchWorld(env_cfg, batch=len(chunk), device=device, dtype=DTYPES[dtype], duration=duration,
                           domain=None if domain is None else to_plain(domain), max_frames=frames)
        world.reset(chunk)
        out += _batched_episodes(world, chunk, list(range(start, start + len(chunk))), duration, horizon)
        bar.update(len(chunk))
    bar.close()
    return out


def _batched_episodes(world, seeds: list[int], episodes: list[int], duration: float, horizon: int) -> list[dict | None]:
    """The logs of one batch of worlds just reset on ``seeds`` (:func:`batched_episode_logs`)."""
    E, fpd = len(seeds), world.frames_per_decision
    record_end = round(duration / world.dt)
    end = ((record_end - 1) // fpd) * fpd + horizon  # the last frame an episode that never fails records
    failed_at = np.full(E, end, np.int64)  # the frame each world stops at (its AV failed, or the end)
    scenes, scene_frames, states, alive = [], [], [], []
    for frame in range(end + 1):
        t = world.traffic
        failed = (t.crashed[:, 0] | ~world.av_on_road()).cpu().numpy() & (failed_at == end) & (frame < end)
        failed_at[failed] = frame
        states.append(world.rows().cpu().numpy())
        alive.append(t.alive.cpu().numpy())
        if frame % fpd == 0 and frame < record_end and (frame < failed_at).any():
            scenes.append(world.scene().cpu())
            scene_frames.append(frame)
        if frame == end or (failed_at <= frame).all():
            break
        world.step_frame()
    traj, traj_valid = np.stack(states), np.stack(alive)  # [frames, E, N, F], [frames, E, N]
    out = []
    for e in range(E):
        keep = [k for k, f in enumerate(scene_frames) if f < failed_at[e]]
        if not keep:
            out.append(None)
            continue
        n_frames = failed_at[e] + 1
        scene_list = [scenes[k][e] for k in keep]
        step_frames = np.array([scene_frames[k] for k in keep], dtype=np.int64)
        future, valid = _futures(scene_list, step_frames,
                                 [(np.flatnonzero(traj_valid[f, e]), traj[f, e, traj_valid[f, e]])
                                  for f in range(n_frames)], horizon)
        stacked, S = torch.stack(scene_list), len(scene_list)
        out.append({
            "scene": {name: getattr(stacked, name).numpy() for name in _scene_fields()},
            "future": future, "future_valid": valid,
            "episode": np.full(S, episodes[e], np.int64), "step": step_frames // fpd,
            "seed": np.full(S, seeds[e], np.int64),
        })
    return out


# --- cache ------------------------------------------------------------------------------------------


def env_key(cfg_env: Any) -> dict:
    """``cfg.env`` as the caches' keys hold it: its keys but ``_target_`` (the class that plays the real domain,
    whose name a result does not depend on)."""
    return {k: v for k, v in to_plain(cfg_env).items() if k != "_target_"}


def demos_key(cfg: Any) -> dict:
    """Exactly the config the logs depend on (plus the logs' format version)."""
    return {
        "version": DEMOS_VERSION,
        "env": env_key(cfg.env),
        "domain": to_plain(cfg.demos),
        "demos": to_plain(cfg.budget.demos),
        "horizon": int(cfg.model.horizon),
        "seed": int(cfg.seed),
        **world_key(cfg),
    }


def world_key(cfg: Any) -> dict:
    """The cache-key entry of the real domain: ``{"world": ...}`` on ``world=torch`` (its precision), nothing on
    highway-env (so the keys of caches made before the batched world are unchanged)."""
    return {"world": {"name": "torch", "dtype": str(cfg.world.dtype)}} if batched_logs(cfg) else {}


def batched_logs(cfg: Any) -> bool:
    """The driving logs are built on the batched world: ``world=torch`` (which validates that it models the
    scenario), with either domain (``demos=human``'s drawn roads and drivers, or the world's own)."""
    from omegaconf import OmegaConf

    return OmegaConf.select(cfg, "world.name") == "torch"


def world_logs(cfg: Any, seeds: Sequence[int], duration: float, domain: Any = None,
               progress: bool = True) -> TensorDict:
    """The logs of ``seeds`` (``duration`` [s] each, ``cfg.model.horizon``) played by the run's real domain:
    ``cfg.world.batch`` at a time on ``world=torch``, else highway-env in ``process_workers`` processes.
    ``domain``: ``cfg.demos`` (None: the world's own drivers)."""
    horizon = int(cfg.model.horizon)
    if batched_logs(cfg):
        return join_episodes(batched_episode_logs(
            cfg.env, seeds, duration, horizon, int(cfg.world.batch), device=str(cfg.get("device", "cpu")),
            dtype=str(cfg.world.dtype), progress=progress, domain=domain))
    return build_demos(cfg.env, seeds, duration, horizon, progress=progress, domain=domain,
                       workers=process_workers(cfg, len(seeds)))


def demos_entry(cfg: Any) -> str:
    """The logs' cache entry, relative to each layer of ``cfg.cache_dir``: ``demos/<hash of demos_key>.pt``."""
    return f"demos/{config_hash(demos_key(cfg))}.pt"


def demos_path(cfg: Any) -> Path:
    """The logs' file: in the first layer of ``cfg.cache_dir`` that has it, else in the first layer."""
    return entry_path(cfg.cache_dir, demos_entry(cfg))


def save_demos(logs: TensorDict, path: Path, key: dict) -> None:
    """Plain tensors only, so ``load_demos`` can use ``torch.load(weights_only=True)``."""
    scene = logs["scene"]
    payload = {
        "version": DEMOS_VERSION,
        "key": config_hash(key),
        "scene": {name: getattr(scene, name) for name in _scene_fields()},
        **{name: logs[name] for name in ("future", "future_valid", "episode", "step", "seed")},
    }
    torch.save(payload, path)


def _scene_fields() -> list[str]:
    return [f.name for f in dataclasses.fields(Scene)]


def load_demos(path: Path, key: dict) -> TensorDict:
    """Load and validate a cache file; raise if it is from another config, version or is damaged."""
    payload = torch.load(path, weights_only=True, map_location="cpu")  # the logs are the host's
    if payload.get("version") != DEMOS_VERSION or payload.get("key") != config_hash(key):
        raise CorruptCacheError(f"{path} holds logs of another version or config")
    fields = payload["scene"]
    if set(fields) != set(_scene_fields()):
        raise CorruptCacheError(f"{path}: scene fields {sorted(fields)} differ from Scene's")
    S = int(payload["episode"].shape[0])
    N, H, L, P = scene_shape(key["env"])
    T, F = key["horizon"], N_AGENT_FEATURES
    expected = {
        "agents": (S, N, H, F), "agent_valid": (S, N, H), "role": (S, N), "cbv_slot": (S, N),
        "agent_id": (S, N), "lanes": (S, L, P, 2), "lane_point_valid": (S, L, P), "time": (S,),
        "lane_branches": (S, L, MAX_BRANCHES), "agent_route": (S, N, ROUTE_LANES),
        **{name: (S, L) for name in ("lane_valid", "lane_width", "lane_speed_limit", "lane_left",
                                     "lane_right", "lane_successor", "lane_s0", "lane_length")},
    }
    shapes = {name: tuple(t.shape) for name, t in fields.items()}
    shapes.update(future=tuple(payload["future"].shape), future_valid=tuple(payload["future_valid"].shape),
                  step=tuple(payload["step"].shape), seed=tuple(payload["seed"].shape))
    expected.update(future=(S, N, T, F), future_valid=(S, N, T), step=(S,), seed=(S,))
    wrong = {k: (shapes[k], v) for k, v in expected.items() if shapes[k] != v}
    if S == 0 or wrong:
        raise CorruptCacheError(f"{path}: unexpected shapes (found, expected) {wrong or 'S = 0'}")
    return TensorDict(
        scene=Scene(**fields, batch_size=[S]),
        future=payload["future"],
        future_valid=payload["future_valid"],
        episode=payload["episode"],
        step=payload["step"],
        seed=payload["seed"],
        batch_size=[S],
    )


EPISODES_PER_WORKER = 8  # a worker process starts in seconds (torch, highway-env): worth it from this many episodes


def spawn_pool(workers: int, **kwargs) -> ProcessPoolExecutor:
    """A pool of ``workers`` processes for episodes (``kwargs``: ``ProcessPoolExecutor``'s). Spawned, not
    forked: a forked child of a process whose torch thread pool has run can deadlock."""
    return ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"), **kwargs)


def process_workers(cfg: Any, episodes: int) -> int:
    """The processes that play ``episodes`` episodes of the driving logs or the evaluation: ``cfg.workers``
    (null: one per core), but no more than one per ``EPISODES_PER_WORKER`` episodes."""
    workers = cfg.get("workers")
    workers = int(workers) if workers is not None else (os.cpu_count() or 1)
    return max(1, min(workers, episodes // EPISODES_PER_WORKER))


def load_or_build_demos(cfg: Any, progress: bool = True) -> TensorDict:
    """The driving logs for ``cfg`` (``env``, ``demos``, ``budget.demos``, ``model.horizon``, ``seed``), from
    ``<cache_dir>/demos/<hash>.pt`` if a good file is there (in any layer of ``cache_dir``), else built (training
    seeds of ``episode_seeds("train", cfg.seed, episodes)``) and cached (in its first writable layer)."""
    check(stage_problems("demos", cfg.budget.demos))
    key = demos_key(cfg)
    demos = key["demos"]

    def build(_target: Path) -> TensorDict:
        seeds = episode_seeds("train", key["seed"], int(demos["episodes"]))
        log.info("building driving logs (demos=%s): %d episodes of %.0f s", key["domain"]["name"], len(seeds),
                 demos["duration"])
        return world_logs(cfg, seeds, float(demos["duration"]), key["domain"], progress)

    return cached(
        demos_entry(cfg),
        build=build,
        save=lambda logs, path: save_demos(logs, path, key),
        load=lambda path: load_demos(path, key),
        what="driving logs",
        cache_dir=cfg.cache_dir,
    )


def demos_stage(cfg: Any) -> TensorDict:
    """Stage 1 of a run: the driving logs (built once per config and seed, then cached)."""
    logs = load_or_build_demos(cfg)
    log.info("driving logs: %d decision steps from %d episodes", logs.batch_size[0], int(logs["episode"].max()) + 1)
    return logs
