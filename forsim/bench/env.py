"""``python -m forsim.bench env``: the TorchRL env on one highway-env world against raw highway-env, side by side.

Three copies of the same scenario (config, episode seed, vehicles) are stepped interleaved, block by
block, so that machine noise hits all of them alike:

- ``env``: ``BatchedTrafficEnv.step`` on one highway-env world (``world=highway_env``, ``E = 1``) with every CBV
  given its constant-velocity plan (the PID tracks it, highway-env integrates), the Scene export and the reward
  included;
- ``raw``: highway-env's own ``env.step`` (its frames, the pandas ``Kinematics`` observation, reward);
- ``frames``: only highway-env's frames (``road.act`` + ``road.step``), no observation at all, the floor.

Printed: ms per decision step of each, the Scene export's share of an env step, and last the ratio of
time per step env / raw (target <= 1.15).
"""

from __future__ import annotations

import argparse
import time

from forsim.bench.common import set_threads
from forsim.config import compose

HELP = "TorchRL traffic env decision steps/s against raw highway-env"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", default="highway", help="env config choice (highway, merge)")
    p.add_argument("--steps", type=int, default=200, help="decision steps per copy")
    p.add_argument("--block", type=int, default=10, help="steps per copy before switching")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1)


def run(args: argparse.Namespace) -> None:
    from torchrl.envs.utils import step_mdp

    from forsim.envs.batched import constant_velocity_action, make_batched_env
    from forsim.envs.mix import make_world

    set_threads(args.threads)
    cfg = compose([f"env={args.scenario}"])
    horizon = int(cfg.model.horizon)
    env = make_batched_env(cfg, batch=1, world="highway_env")
    raw, frames = make_world(cfg.env), make_world(cfg.env)
    scene_time = [0.0]  # [s] in the Scene export
    export = env.world.scene

    def timed_scene(*a, **k):
        t0 = time.perf_counter()
        out = export(*a, **k)
        scene_time[0] += time.perf_counter() - t0
        return out

    env.world.scene = timed_scene
    times = {"env": 0.0, "raw": 0.0, "frames": 0.0}
    counts = dict.fromkeys(times, 0)
    episode = 0

    def reset():
        nonlocal episode
        seed = args.seed + episode
        episode += 1
        td = env.start([0], [seed])
        raw.reset(seed)
        frames.reset(seed)
        return td

    td = reset()
    scene_time[0] = 0.0
    while min(counts.values()) < args.steps:
        for name in ("env", "raw", "frames"):
            for _ in range(args.block):
                t0 = time.perf_counter()
                if name == "env":
                    td.set(("agents", "action"), constant_velocity_action(td, horizon, env.dt))
                    td = step_mdp(env.step(td))
                elif name == "raw":
                    raw.raw_env_step()
                else:
                    for _ in range(frames.frames_per_decision):
                        frames.step_frame()
                times[name] += time.perf_counter() - t0
                counts[name] += 1
        if bool(td["done"].any()) or raw.done or frames.done:
            td = reset()
    ms = {k: 1000 * times[k] / counts[k] for k in times}
    print(f"scenario {args.scenario}: {len(raw.vehicles)} vehicles, {counts['env']} decision steps per copy "
          f"({env.frames} frames of {env.dt} s each), {args.threads} thread(s)")
    for name, label in (("raw", "raw highway-env env.step"), ("env", "TorchRL env.step (E=1)"),
                        ("frames", "highway-env frames only")):
        print(f"  {label:<28} {ms[name]:8.2f} ms/step  {1000 / ms[name]:8.1f} steps/s")
    print(f"  Scene export share of an env step: {100 * scene_time[0] / times['env']:.1f} %")
    print(f"  env / frames only: {ms['env'] / ms['frames']:.3f}")
    print(f"env / raw: {ms['env'] / ms['raw']:.3f}")
