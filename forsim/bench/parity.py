"""``python -m forsim.bench parity``: traffic statistics of the batched world against highway-env's, over many episodes.

Both worlds play the same episode seeds (the AV and the background, IDM + MOBIL, no CBVs): highway-env's
``World`` one episode after another, the ``TorchWorld`` all at once in ``--dtype`` (float32 by default: the
precision ``world=torch`` runs in, so rounding may make the two drift apart over an episode). Per world:

- the speed distribution of every vehicle at every frame: the Wasserstein distance between the two worlds',
  beside the 95th percentile of the distance between two bootstrap resamples (by episode) of highway-env's own;
- lane changes per km (a vehicle's current lane changing to another of the same road, per km driven) and
  collisions per km (vehicles newly crashed, per km): the mean over episodes with its 95% bootstrap interval
  (``scipy.stats.bootstrap``, episodes resampled), and whether the torch world's mean lies in highway-env's
  interval;
- at the junctions, vehicles through the junction per minute (those that reach one of its exit roads: the
  roundabout's ``*x -> *xs``, the intersection's ``il* -> o*``), likewise. The intersection's vehicles come and go
  (its arrivals and departures): every statistic counts each vehicle while it is on the road.
"""

from __future__ import annotations

import argparse

import numpy as np

from forsim.bench.common import set_threads
from forsim.config import compose

HELP = "traffic statistics (speeds, lane changes/km, collisions/km, junction throughput) of the torch world against " \
    "highway-env"
SCENARIOS = ("highway", "merge", "roundabout", "intersection")


def is_exit(key: tuple) -> bool:
    """Whether a highway-env lane index ``(from, to, id)`` is on a junction's exit road (the roundabout's
    ``*x -> *xs`` sine lanes, the intersection's ``il* -> o*`` roads)."""
    f, t = str(key[0]), str(key[1])
    return t.endswith("xs") or (f.startswith("il") and t.startswith("o"))


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--episodes", type=int, default=200)
    p.add_argument("--duration", type=float, default=40.0, help="[s] per episode")
    p.add_argument("--dtype", default="float32", choices=("float32", "float64"))
    p.add_argument("--seed", type=int, default=100000, help="first episode seed")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--env", default="highway", choices=SCENARIOS, help="the scenario")


def _highway_env_episode(world, seed: int, frames: int) -> tuple[np.ndarray, float, int, int, int]:
    """Speeds (every vehicle at every frame), km driven, lane changes, collisions and vehicles through the junction
    of one highway-env episode."""
    world.reset(seed)
    speeds, km, changes, crashes = [], 0.0, 0, 0
    lanes = {world._id(v): tuple(v.lane_index) for v in world.vehicles}
    crashed = {world._id(v) for v in world.vehicles if v.crashed}
    through = {world._id(v) for v in world.vehicles if is_exit(v.lane_index)}
    for _ in range(frames):
        before = {world._id(v): v.position.copy() for v in world.vehicles}
        world.step_frame()
        for v in world.vehicles:
            n, lane = world._id(v), tuple(v.lane_index)
            if n in before:  # an arrival drove nothing yet
                km += float(np.linalg.norm(v.position - before[n])) / 1000.0
                changes += lane != lanes[n] and lane[:2] == lanes[n][:2]
            lanes[n] = lane
            if is_exit(lane):
                through.add(n)
            if v.crashed and n not in crashed:
                crashes += 1
                crashed.add(n)
        speeds += [v.speed for v in sorted(world.vehicles, key=world._id)]  # by id, as the torch world's slots
    return np.asarray(speeds), km, changes, crashes, len(through)


def _torch_episodes(tw, seeds: list[int], frames: int) -> list[tuple[np.ndarray, float, int, int, int]]:
    """:func:`_highway_env_episode`'s statistics of every world of ``tw`` at once, from ``seeds``."""
    import torch

    from forsim.envs.torch_world import scenario_road
    from forsim.sim.road import network_keys, take_lanes

    tw.reset(seeds)
    t = tw.traffic
    exits = torch.zeros(tw.lane_slots, dtype=torch.bool)
    keys = network_keys(scenario_road(tw.kinds[0].name, tw._configs[0])[0])
    exits[:len(keys)] = torch.tensor([is_exit(k) for k in keys])
    km = torch.zeros(len(seeds), dtype=torch.float64)
    changes = torch.zeros(len(seeds), dtype=torch.int64)
    speeds, on = [], []
    lane, crashed, alive = t.lane.clone(), t.crashed & t.alive, t.alive.clone()
    new_crashes = torch.zeros(len(seeds), dtype=torch.int64)
    through = exits[t.lane] & t.alive
    for _ in range(frames):
        xy = tw.traffic.xy.double()
        tw.step_frame()
        t = tw.traffic
        both = alive & t.alive  # on the road before and after the frame (arrivals drove nothing yet)
        km += ((t.xy.double() - xy).norm(dim=-1) * both).sum(1) / 1000.0
        same_road = take_lanes(tw.road.edge, t.lane) == take_lanes(tw.road.edge, lane)
        changes += ((t.lane != lane) & same_road & both).sum(1)
        new_crashes += (t.crashed & t.alive & ~crashed).sum(1)
        crashed |= t.crashed & t.alive
        through |= exits[t.lane] & t.alive
        lane, alive = t.lane.clone(), t.alive.clone()
        speeds.append(t.speed.double())
        on.append(t.alive.clone())
    speed, on = torch.stack(speeds, 1), torch.stack(on, 1)  # [E, frames, N]
    return [(speed[e][on[e]].numpy(), float(km[e]), int(changes[e]), int(new_crashes[e]), int(through[e].sum()))
            for e in range(len(seeds))]


def run(args: argparse.Namespace) -> None:
    import torch
    from scipy import stats
    from tqdm.auto import tqdm

    from forsim.envs.torch_world import DTYPES, TorchWorld
    from forsim.envs.world import World

    set_threads(args.threads)
    cfg = compose([f"env={args.env}"])
    frames = round(args.duration / float(cfg.env.dt))
    seeds = list(range(args.seed, args.seed + args.episodes))
    world = World(cfg.env, duration=args.duration)
    hw = [_highway_env_episode(world, s, frames) for s in tqdm(seeds, desc="highway-env", unit="episode")]
    tw = TorchWorld(cfg.env, batch=len(seeds), dtype=DTYPES[args.dtype], duration=args.duration)
    with torch.no_grad():
        tr = _torch_episodes(tw, seeds, frames)

    rng = np.random.default_rng(0)
    hw_speed = np.concatenate([e[0] for e in hw])
    tr_speed = np.concatenate([e[0] for e in tr])
    distance = stats.wasserstein_distance(hw_speed, tr_speed)

    def resample():
        pick = rng.integers(0, len(hw), len(hw))
        return np.concatenate([hw[i][0] for i in pick])

    own = [stats.wasserstein_distance(resample(), resample()) for _ in range(200)]
    print(f"env={args.env}: {args.episodes} episodes of {args.duration:g} s per world, torch world in {args.dtype}")
    print(f"speed [m/s]: mean highway-env {hw_speed.mean():.3f}, torch {tr_speed.mean():.3f}; Wasserstein distance "
          f"{distance:.4f} m/s, highway-env against itself (bootstrap 95th percentile) "
          f"{np.quantile(own, 0.95):.4f} m/s")
    minutes = args.duration / 60.0
    rates = [("lane changes per km", lambda e: e[2] / max(e[1], 1e-9)),
             ("collisions per km", lambda e: e[3] / max(e[1], 1e-9))]
    if args.env in ("roundabout", "intersection"):
        rates.append(("vehicles through the junction per minute", lambda e: e[4] / minutes))
    for name, rate in rates:
        hw_rate = np.array([rate(e) for e in hw])
        tr_rate = np.array([rate(e) for e in tr])
        if hw_rate.std() == 0:  # every episode alike (no collision at all): the interval is that value
            low = high = hw_rate.mean()
        else:
            ci = stats.bootstrap((hw_rate,), np.mean, confidence_level=0.95, random_state=0).confidence_interval
            low, high = ci.low, ci.high
        inside = low <= tr_rate.mean() <= high
        print(f"{name}: highway-env {hw_rate.mean():.4f} [{low:.4f}, {high:.4f}], torch {tr_rate.mean():.4f} "
              f"[{'inside' if inside else 'OUTSIDE'} highway-env's interval]")
    same = sum(len(a[0]) == len(b[0]) and np.allclose(a[0], b[0], atol=1e-3) for a, b in zip(hw, tr, strict=True))
    print(f"episodes whose every speed agrees within 1e-3 m/s: {same} of {len(seeds)}")
