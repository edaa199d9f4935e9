"""``python -m forsim.bench forward``: the batched forward simulation (``forsim.rollout.forward``) on real
highway-env states.

Printed: for every paradigm pair, ms of forward simulation per real state against one real highway-env
decision step, with the featurize / planner / predictor seconds; for RIFT's and ForSim's pairs, the
batched simulator against the per-branch loop (time per branch, float64 equality); the peak memory of
one ForSim forward simulation in a fresh process; last, the batched simulator's speed-up over the loop.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time

import torch

from forsim.bench.common import real_states, set_threads
from forsim.config import compose
from forsim.rows import FORSIM_SIM, RIFT_SIM, paradigm_pairs

HELP = "forward simulation ms per real state for every paradigm pair, vs a highway-env step and a per-branch loop"

# label -> (rollout, others): the pairs of Tables II and III (the row registry), RIFT's and ForSim's by
# name and first (the loop comparison and the memory run use them), every other one as rollout+others.
FORWARD_PAIRS = {"rift": RIFT_SIM, "forsim": FORSIM_SIM}
FORWARD_PAIRS |= {f"{c}+{o}": (c, o) for c, o in paradigm_pairs() if (c, o) not in FORWARD_PAIRS.values()}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--B", type=int, default=256, help="real states per batch")
    p.add_argument("--model", default="small", help="model config for the timings (G = n_ref x n_lon)")
    p.add_argument("--env", default="highway", help="env config whose states are simulated (highway, merge, "
                                                    "roundabout, intersection)")
    p.add_argument("--pairs", default="all", help=f"comma-separated labels of {list(FORWARD_PAIRS)}, or all")
    p.add_argument("--replan-periods", default="",
                   help="comma-separated rollout.replan_period values [s] each pair is timed at, side by side "
                        "(e.g. 0.5,0.1; default: the rollout config's own)")
    p.add_argument("--loop-states", type=int, default=4, help="states run by the per-branch loop")
    p.add_argument("--memory-model", default="paper", help="model config of the peak-memory run")
    p.add_argument("--memory-B", type=int, default=256, help="states of the peak-memory run")
    p.add_argument("--no-memory", action="store_true", help="skip the peak-memory run")
    p.add_argument("--threads", type=int, default=1,
                   help="torch threads (default 1: per core, like highway-env's single-threaded step; 0: torch's)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--memory-child", default=None, help=argparse.SUPPRESS)


def _forward_models(cfg, seed: int):
    from forsim.models.planner import Planner
    from forsim.models.predictor import Predictor

    torch.manual_seed(seed)
    return Planner.from_cfg(cfg.model, dt=cfg.env.dt).eval(), Predictor.from_cfg(cfg.model, dt=cfg.env.dt).eval()


def _forward_sim(model: str, label: str, planner, predictor, env: str = "highway", replan_period: str = ""):
    """The forward simulation of pair ``label`` (``replan_period``: a ``rollout.replan_period`` override [s])."""
    from forsim.rollout.forward import ForwardSimulator

    rollout, others = FORWARD_PAIRS[label]
    extra = [f"rollout.replan_period={replan_period}"] if replan_period else []
    cfg = compose([f"model={model}", f"rollout={rollout}", f"others={others}", f"env={env}", *extra])
    return ForwardSimulator.from_cfg(cfg, planner, predictor)


def _max_diff(a, b) -> tuple[float, bool]:
    """Largest |a - b| over the float entries of two rollout TensorDicts; whether every entry is equal
    to 1e-5 (allclose, rtol = atol = 1e-5; integer and bool entries exactly)."""
    worst, ok = 0.0, True
    for key in a.keys():
        x, y = a[key], b[key]
        if x.dtype.is_floating_point:
            worst = max(worst, float((x - y).abs().max()))
            ok &= torch.allclose(x, y, rtol=1e-5, atol=1e-5)
        else:
            ok &= torch.equal(x, y)
    return worst, ok


def _rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def _forward_memory_child(args: argparse.Namespace) -> None:
    """Peak memory of one forsim (aligned + stepwise) forward simulation, in this fresh process:
    ``ru_maxrss`` after the call against the resident size just before it."""
    import json
    import resource

    from forsim.scene import Scene

    saved = torch.load(args.memory_child, weights_only=True)
    scene, center = Scene(**saved["scene"], batch_size=[saved["center"].shape[0]]), saved["center"]
    cfg = compose([f"model={args.memory_model}", f"env={args.env}"])
    planner, predictor = _forward_models(cfg, args.seed)
    sim = _forward_sim(args.memory_model, "forsim", planner, predictor, args.env)
    candidates, _, valid = sim.plan(scene, center)
    before_rss = _rss_bytes()
    before_peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    t0 = time.perf_counter()
    out = sim(scene, center, candidates, valid)
    seconds = time.perf_counter() - t0
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    print(json.dumps(dict(B=int(center.shape[0]), G=int(valid.shape[1]), before_rss=before_rss,
                          before_peak=before_peak, peak=peak, seconds=seconds,
                          returns_finite=bool(out["returns"].isfinite().all()))))


def _flop_floor(planner, scene, center, cfg, planner_rows: dict, B: int) -> None:
    """Print the planner's FLOPs per featurized row on the real states, the share of them that encodes the map (lane
    polylines and reference lines: what a re-plan could at best reuse), and for each timed pair the planner's time
    per state at this machine's fp32 matmul rate (a floor: the matmuls alone, at the rate of large ones)."""
    from forsim.bench.common import count_flops, matmul_rate
    from forsim.features import featurize
    from forsim.models.planner import trim_padding

    f = trim_padding(featurize(scene, center, cfg.model))
    with torch.inference_mode():
        total = count_flops(lambda: planner._forward(f)) / B
        lanes = count_flops(lambda: planner.encoder.lane(f["lanes"], f["lane_point_valid"], f["lane_attr"])) / B
        refs = count_flops(lambda: planner.ref_encoder(f["refs"], f["ref_point_valid"], f["ref_attr"])) / B
    rate = matmul_rate()
    print(f"planner: {total / 1e6:.2f} MFLOP per row, of which the map's encoding {(lanes + refs) / total:.0%} "
          f"(lanes {lanes / 1e6:.2f}, reference lines {refs / 1e6:.2f}); this machine's fp32 matmul rate "
          f"{rate / 1e9:.1f} GFLOP/s")
    for name, (rows, sec) in planner_rows.items():
        if rows:
            floor = rows / B * total / rate * 1e3
            print(f"  {name}: {rows / B:.1f} planner rows per state, at the matmul rate {floor:.1f} ms per state "
                  f"(measured in all {sec / B * 1e3:.1f})")


def run(args: argparse.Namespace) -> None:
    """Forward simulation per collected real state for every paradigm pair, against one real
    highway-env decision step; the batched simulator against the per-branch loop; peak memory."""
    import copy
    import dataclasses
    import json
    import subprocess
    import tempfile

    from forsim.rollout.forward import per_branch_rollout

    set_threads(args.threads)
    if args.memory_child:
        return _forward_memory_child(args)
    labels = list(FORWARD_PAIRS) if args.pairs == "all" else args.pairs.split(",")
    unknown = [x for x in labels if x not in FORWARD_PAIRS]
    if unknown:
        raise SystemExit(f"--pairs: unknown {unknown}; choose from {list(FORWARD_PAIRS)}")
    cfg = compose([f"model={args.model}", f"env={args.env}"])
    scene, center, step_s = real_states(cfg.env, args.B, seed=args.seed)
    planner, predictor = _forward_models(cfg, args.seed)
    candidates, _, valid = _forward_sim(args.model, "rift", planner, predictor, args.env).plan(scene, center)
    G = valid.shape[1]
    print(f"forward simulation: B={args.B} real highway-env states (env={args.env}) x G={G} candidates, "
          f"model={args.model} "
          f"(untrained), T={cfg.model.horizon} frames, threads={torch.get_num_threads()}")
    print(f"one highway-env decision step ({round(cfg.env.decision_period / cfg.env.dt)} World.step_frame + "
          f"Scene export, mean of {args.B}+): {step_s * 1e3:.1f} ms")
    print(f"{'pair':<34} {'ms/state':>9} {'x step':>7} {'total s':>8} {'featurize':>9} {'planner':>8} "
          f"{'predictor':>9} {'planner rows':>12}")
    batched, planner_rows = {}, {}
    periods = [p for p in args.replan_periods.split(",") if p] or [""]

    def name_of(label: str, period: str) -> str:
        return f"{label} @{period}s" if period else label

    for label in labels:
        for period in periods:
            sim = _forward_sim(args.model, label, planner, predictor, args.env, period)
            sim(scene[:2], center[:2], candidates[:2], valid[:2])  # warm-up
            t0 = time.perf_counter()
            out = sim(scene, center, candidates, valid)
            sec = time.perf_counter() - t0
            if period == periods[0]:
                batched[label] = (out, sec)
            s = sim.stats
            planner_rows[name_of(label, period)] = (s["planner_rows"], sec)
            name = name_of(label, period)
            print(f"{name:<34} {sec / args.B * 1e3:>9.1f} {sec / args.B / step_s:>7.2f} {sec:>8.2f} "
                  f"{s['featurize_s']:>9.2f} {s['planner_s']:>8.2f} {s['predictor_s']:>9.2f} "
                  f"{s['planner_rows']:>12}", flush=True)

    _flop_floor(planner, scene, center, cfg, planner_rows, args.B)

    # The per-branch loop on the first states: float32 timings per branch against the batched run at B
    # states; equality checked in float64 (float32 results differ by the networks' batch-size-dependent
    # rounding, amplified by the closed loop).
    n = min(args.loop_states, args.B)
    p64, q64 = copy.deepcopy(planner).double(), copy.deepcopy(predictor).double()
    scene64 = scene[:n].apply(lambda x: x.double() if x.is_floating_point() else x)
    speedups = {}
    for label in [x for x in ("rift", "forsim") if x in batched]:
        # The machine may be shared: loop and batched runs interleaved twice, the best of each kept.
        sim = _forward_sim(args.model, label, planner, predictor, args.env, periods[0])
        out, sec = batched[label]
        loop_s = math.inf
        for rep in range(2):
            t0 = time.perf_counter()
            loop = per_branch_rollout(sim, scene[:n], center[:n], candidates[:n], valid[:n])
            loop_s = min(loop_s, time.perf_counter() - t0)
            if rep == 0:
                t0 = time.perf_counter()
                sim(scene, center, candidates, valid)
                sec = min(sec, time.perf_counter() - t0)
        f32_diff, _ = _max_diff(out[:n], loop)
        sim64 = _forward_sim(args.model, label, p64, q64, args.env, periods[0])
        a = sim64(scene64, center[:n], candidates[:n].double(), valid[:n])
        b = per_branch_rollout(sim64, scene64, center[:n], candidates[:n].double(), valid[:n])
        f64_diff, equal = _max_diff(a, b)
        speedups[label] = (loop_s / (n * G)) / (sec / (args.B * G))
        print(f"{label}: per-branch loop {loop_s / (n * G) * 1e3:.1f} ms/branch ({n} states x {G}), batched "
              f"{sec / (args.B * G) * 1e3:.2f} ms/branch (B={args.B}); float64 batched vs loop max |diff| "
              f"{f64_diff:.1e} (equal to 1e-5: {equal}); float32 max |diff| {f32_diff:.1e}", flush=True)

    if not args.no_memory:
        with tempfile.TemporaryDirectory() as tmp:
            mcfg = compose([f"model={args.memory_model}", f"env={args.env}"])
            mscene, mcenter, _ = (scene, center, None) if args.memory_B <= args.B else real_states(
                mcfg.env, args.memory_B, seed=args.seed)
            path = f"{tmp}/states.pt"
            sub = mscene[:args.memory_B]
            fields = {f.name: getattr(sub, f.name).contiguous() for f in dataclasses.fields(sub)}
            torch.save({"scene": fields, "center": mcenter[:args.memory_B]}, path)
            cmd = [sys.executable, "-m", "forsim.bench", "forward", "--memory-child", path,
                   "--memory-model", args.memory_model, "--seed", str(args.seed), "--threads", str(args.threads),
                   "--env", args.env]
            res = subprocess.run(cmd, capture_output=True, text=True, check=True)
            m = json.loads(res.stdout.strip().splitlines()[-1])
        gib = 1024**3
        print(f"peak memory, forsim pair, B={m['B']} x G={m['G']}, model={args.memory_model} (fresh process, "
              f"ru_maxrss): {m['peak'] / gib:.2f} GiB resident, {(m['peak'] - m['before_rss']) / gib:.2f} GiB "
              f"above the {m['before_rss'] / gib:.2f} GiB before the call (weights, inputs, torch); "
              f"{m['seconds']:.0f} s", flush=True)
    for label, value in speedups.items():
        print(f"speed-up of the batched simulator over the per-branch loop ({label}): {value:.1f}x")
