"""``python -m forsim.bench world``: the batched torch world (``world=torch``) against highway-env, side by side.

1. The world alone (the AV and the background traffic, IDM + MOBIL, no CBVs): decision steps per second of one
   highway-env ``World`` (``step_frame`` x the frames of a decision step: no observation) and of a ``TorchWorld``
   of ``E`` worlds for each ``--sizes`` E (``E / time per decision step``). highway-env and each E are timed in
   alternating blocks so that machine noise hits them alike. The peak resident memory after the largest E.
2. Closed loop: the ``model`` planner (``small`` by default; untrained weights cost what trained ones do) drives
   the CBVs through the PID, greedy, with the Scene export and the reward: ``BatchedTrafficEnv`` on one highway-env
   world (``world=highway_env``, the reference) against ``BatchedTrafficEnv`` on ``--closed-loop`` torch worlds, in
   episodes per second (an episode is ``duration / decision_period`` decision steps).

Printed last: the ratio torch / highway-env of decision steps per second at each E, and of closed-loop episodes
per second; before it, the closed loop's time per world split between the policy and the env, and the ratio the
policy's time alone would allow.
"""

from __future__ import annotations

import argparse
import resource
import time

from forsim.bench.common import set_threads
from forsim.config import compose
from forsim.envs.coverage import COVERED

HELP = "batched torch world against highway-env: decision steps/s at several E, closed-loop episodes/s"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--sizes", default="1,64,512,4096", help="comma-separated numbers of worlds E")
    p.add_argument("--steps", type=int, default=4, help="timed decision steps per block of each copy")
    p.add_argument("--blocks", type=int, default=3, help="alternating blocks (the best block counts)")
    p.add_argument("--closed-loop", type=int, default=64, help="worlds of the closed-loop batched env (0: skip)")
    p.add_argument("--closed-loop-steps", type=int, default=10, help="timed decision steps of the closed loop")
    p.add_argument("--model", default="small", help="model config choice of the closed-loop planner")
    p.add_argument("--device", default="cpu")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--env", default="highway", choices=[c for c in COVERED if c != "mix"],
                   help="the scenario (one the batched world covers)")
    p.add_argument("--seed", type=int, default=0)


def _peak_rss_gib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # Linux: KiB


def run(args: argparse.Namespace) -> None:
    import torch

    from forsim.envs.torch_world import TorchWorld
    from forsim.envs.world import World

    set_threads(args.threads)
    cfg = compose([f"model={args.model}", f"env={args.env}"])
    sizes = [int(s) for s in args.sizes.split(",")]
    frames = round(float(cfg.env.decision_period) / float(cfg.env.dt))
    world = World(cfg.env, seed=args.seed)
    worlds = {}
    rss_before = _peak_rss_gib()
    for E in sizes:
        worlds[E] = TorchWorld(cfg.env, batch=E, device=args.device)
        worlds[E].reset(list(range(args.seed, args.seed + E)))
    sync = torch.cuda.synchronize if str(args.device).startswith("cuda") else (lambda: None)

    def hw_block():
        nonlocal world
        t0 = time.perf_counter()
        for _ in range(args.steps):
            if world.done:
                world.reset(world_seed())
            for _ in range(frames):
                world.step_frame()
        return (time.perf_counter() - t0) / args.steps

    episode = [args.seed]

    def world_seed():
        episode[0] += 1
        return episode[0]

    def torch_block(E):
        tw = worlds[E]
        tw.step_frame()  # warm-up
        sync()
        t0 = time.perf_counter()
        for _ in range(args.steps):
            for _ in range(frames):
                tw.step_frame()
        sync()
        return (time.perf_counter() - t0) / args.steps

    best = {"highway-env": float("inf"), **{E: float("inf") for E in sizes}}
    for _ in range(args.blocks):
        best["highway-env"] = min(best["highway-env"], hw_block())
        for E in sizes:
            best[E] = min(best[E], torch_block(E))
    peak = (torch.cuda.max_memory_allocated() / 2**30) if str(args.device).startswith("cuda") else _peak_rss_gib()
    hw_rate = 1.0 / best["highway-env"]
    print(f"world alone: highway-env {args.env}, {len(world.vehicles)} vehicles, {frames} frames per decision step; "
          f"device {args.device}, {args.threads} thread(s)")
    print(f"  {'world':<14} {'ms / decision step':>19} {'decision steps/s':>17}")
    print(f"  {'highway-env':<14} {1000 * best['highway-env']:>19.2f} {hw_rate:>17.1f}")
    for E in sizes:
        print(f"  {'torch E=' + str(E):<14} {1000 * best[E]:>19.2f} {E / best[E]:>17.1f}")
    kind = "peak GPU memory allocated" if str(args.device).startswith("cuda") else "peak resident memory of the process"
    print(f"  {kind} after E={max(sizes)}: {peak:.2f} GiB (before the torch worlds: {rss_before:.2f} GiB)")

    closed = _closed_loop(cfg, args) if args.closed_loop else None
    print("ratio torch / highway-env, decision steps per second of the world alone:")
    print("  " + ", ".join(f"E={E}: {E / best[E] / hw_rate:.1f}x" for E in sizes))
    if closed is not None:
        print(f"ratio torch (E={args.closed_loop}) / highway-env, closed-loop episodes per second: "
              f"{closed[1] / closed[0]:.1f}x")


def _closed_loop(cfg, args) -> tuple[float, float]:
    """Closed-loop episodes/s of the env on one highway-env world and on the torch worlds (printed); returns both."""
    import torch
    from torchrl.envs.utils import step_mdp

    from forsim.device import HostSyncs
    from forsim.envs.batched import make_batched_env
    from forsim.models.planner import Planner
    from forsim.policy import TrafficPolicy

    torch.manual_seed(args.seed)
    policy = TrafficPolicy(Planner.from_cfg(cfg.model).to(args.device).eval(), cfg.model, mode="greedy")
    steps_per_episode = float(cfg.env.duration) / float(cfg.env.decision_period)
    single = make_batched_env(cfg, batch=1, world="highway_env", seed=args.seed)
    overrides = [f"model={args.model}", f"env={args.env}", "world=torch", f"device={args.device}"]
    batched = make_batched_env(compose(overrides), batch=args.closed_loop, seed=args.seed)
    rates, split = [], []
    for env, worlds in ((single, 1), (batched, args.closed_loop)):
        td = env.reset()
        td = step_mdp(env.step(policy(td)))  # warm-up
        acting = stepping = 0.0
        for _ in range(args.closed_loop_steps):
            t0 = time.perf_counter()
            td = policy(td)
            t1 = time.perf_counter()
            td = env.maybe_reset(step_mdp(env.step(td)))
            acting, stepping = acting + t1 - t0, stepping + time.perf_counter() - t1
        per_step = (acting + stepping) / args.closed_loop_steps
        rates.append(worlds / per_step / steps_per_episode)
        per_world = 1000 / args.closed_loop_steps / worlds  # [ms] per world and decision step, of seconds in all
        split.append((acting * per_world, stepping * per_world))
    print(f"closed loop ({args.model} planner driving {int(cfg.env.n_cbv)} CBVs per world, greedy, Scene and reward): "
          f"highway-env {rates[0]:.3f} episodes/s, torch E={args.closed_loop} {rates[1]:.3f} episodes/s")
    print(f"  per world and decision step, policy / env (world, Scene, selection, reward, resets): highway-env "
          f"{split[0][0]:.2f} / {split[0][1]:.2f} ms, torch {split[1][0]:.2f} / {split[1][1]:.2f} ms; the policy alone "
          f"would allow {sum(split[0]) / split[1][0]:.0f}x")
    with HostSyncs() as syncs:  # after the timing: counting costs Python time per torch call
        for _ in range(args.closed_loop_steps):
            td = batched.maybe_reset(step_mdp(batched.step(policy(td))))
    per = args.closed_loop_steps
    sites = sorted(syncs.counts.items(), key=lambda kv: -kv[1])[:6]
    print(f"  host reads per decision step of the batched closed loop (each a wait on a GPU): {syncs.total / per:.1f}; "
          "most: " + ", ".join(f"{site} {n / per:.1f}" for site, n in sites))
    return rates[0], rates[1]
