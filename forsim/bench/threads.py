"""``python -m forsim.bench threads``: forsim's thread policy (:mod:`forsim.threads`) on shared cores.

A fixed CPU workload (``--workload``) runs in a fresh child process per configuration (the wait policy
must be in a process's environment before it imports torch), is warmed up, then timed for ``--seconds``:

- ``--policies`` (how the child waits and how many threads it runs):
  ``default``: libgomp's defaults and torch's thread count, i.e. forsim before the policy
  (``FORSIM_THREAD_POLICY=off``); ``forsim``: the policy as a run gets it (importing forsim applies
  it, then ``set_threads(None)``); ``passive``: ``OMP_WAIT_POLICY=PASSIVE``, torch's threads;
  ``spin=N``: ``GOMP_SPINCOUNT=N``, torch's threads; ``threads=N``: N threads, libgomp's defaults
  (default: all of these, with ``threads=1`` and ``spin=1000``).
- ``--competitors`` (what runs beside it, started and warmed up first): ``alone``; ``busy``: a
  pure-Python busy loop (one CPU-bound thread); ``same``: a second copy of the workload under the same
  policy (two runs side by side).

The workloads: ``matmul``: forward + backward + AdamW of a 2-hidden-layer MLP (width 256, ``--batch``
rows, default 64) and a softmax; ``pretrain-like``: forsim's pre-training step (``Planner`` of
``model=small``: ``planner_losses``, backward, gradient clip, AdamW) on ``--batch`` (default 256, the
``budget=small`` batch) featurized synthetic highway scenes; ``finetune-like``: one highway-env decision
step (``World``: the frames, the Scene export), its featurization and the planner acting on it, then a
planner training step on 16 rows (``budget=small``'s fine-tuning mini-batch): Python work between
short torch ops.

The children get the environment of this process less ``OMP_WAIT_POLICY``, ``GOMP_SPINCOUNT``,
``OMP_NUM_THREADS``, ``MKL_NUM_THREADS`` and ``FORSIM_THREAD_POLICY``: the policies define those.
Printed: one row per (policy, competitor): ms per step; the child's CPU seconds per wall second (above
the cores it got work for: spinning); the cores the competitor got; the busy cores of the whole machine
in the timed window (``/proc/stat``; what the child and the competitor did not use is other work on
the machine, ``other cores``, which makes that row noise); the slowdown against the same policy alone
and against ``default`` alone (the target of the issue: beside one other CPU-bound process, at most 2.5 x
slower than alone). A row measured while other work used more than 0.25 cores is measured again (``--retries``),
and the least disturbed is kept. ``--out FILE.csv`` writes the rows.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import select
import signal
import subprocess
import sys
import time
from pathlib import Path

HELP = "thread policy on shared cores: a workload alone and beside one CPU-bound process, with and without it"

# name -> (environment variables of the child, threads: "torch" keeps torch's default, "policy" is
# forsim.threads.set_threads(None), an int is torch.set_num_threads(int))
POLICIES = {
    "default": ({"FORSIM_THREAD_POLICY": "off"}, "torch"),
    "forsim": ({}, "policy"),
    "passive": ({"FORSIM_THREAD_POLICY": "off", "OMP_WAIT_POLICY": "PASSIVE"}, "torch"),
}
# and the parametric ones: spin=N (GOMP_SPINCOUNT=N, torch's threads), threads=N (libgomp's defaults)
DEFAULT_POLICIES = "default,forsim,passive,threads=1,spin=1000"
COMPETITORS = ("alone", "busy", "same")
WORKLOADS = {"matmul": 64, "pretrain-like": 256, "finetune-like": 16}  # name -> default batch
STRIPPED = ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "FORSIM_THREAD_POLICY")
COLUMNS = ("workload", "policy", "competitor", "threads", "env", "steps", "wall_s", "ms_per_step", "cpu_per_wall",
           "competitor_cores", "machine_cores", "other_cores", "vs_alone", "vs_default_alone")
READY = "READY"
QUIET_CORES = 0.25  # other work on at most this many cores: a row measured undisturbed


def policy_settings(name: str) -> tuple[dict[str, str], str | int]:
    """(environment variables, threads) of a policy name: one of :data:`POLICIES`, ``spin=N`` or ``threads=N``."""
    if name in POLICIES:
        return POLICIES[name]
    key, _, value = name.partition("=")
    if key in ("spin", "threads") and value.isdigit() and (key == "spin" or int(value) >= 1):
        off = {"FORSIM_THREAD_POLICY": "off"}
        return ({**off, "GOMP_SPINCOUNT": value}, "torch") if key == "spin" else (off, int(value))
    raise KeyError(name)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seconds", type=float, default=3.0, help="timed seconds per configuration, after a warm-up "
                   "(each child also spends ~1-3 s importing)")
    p.add_argument("--workload", default="pretrain-like", choices=tuple(WORKLOADS))
    p.add_argument("--batch", type=int, default=None, help="rows per step (default: 64 matmul, 256 pretrain-like, "
                   "16 finetune-like)")
    p.add_argument("--policies", default=DEFAULT_POLICIES,
                   help=f"comma-separated, of {', '.join(POLICIES)}, spin=N, threads=N")
    p.add_argument("--competitors", default=",".join(COMPETITORS), help=f"comma-separated, of {', '.join(COMPETITORS)}")
    p.add_argument("--retries", type=int, default=2, help=f"measure a configuration again (at most this many "
                   f"times, keeping the least disturbed) while other work used more than {QUIET_CORES} cores")
    p.add_argument("--out", default=None, help="CSV file of the rows")
    p.add_argument("--seed", type=int, default=0)


# --- the child processes ---------------------------------------------------------------------------


def _matmul(batch: int, seed: int):
    import torch

    torch.manual_seed(seed)
    width = 256
    model = torch.nn.Sequential(torch.nn.Linear(64, width), torch.nn.ReLU(), torch.nn.Linear(width, width),
                                torch.nn.ReLU(), torch.nn.Linear(width, 32))
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    x, y = torch.randn(batch, 64), torch.randn(batch, 32)

    def step():
        loss = ((model(x) - y) ** 2).mean() + torch.softmax(model[0](x), -1).square().mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    return step


def _planner_batch(cfg, batch: int, seed: int):
    """A pre-training batch of ``batch`` synthetic scenes: features and a constant-velocity target."""
    import torch
    from tensordict import TensorDict

    from forsim.bench.common import synthetic_scenes
    from forsim.features import featurize

    scene, center = synthetic_scenes(batch, cfg.env, torch.Generator().manual_seed(seed), dt=cfg.env.dt)
    t = torch.arange(1, cfg.model.horizon + 1) * float(cfg.env.dt)
    target = torch.zeros(batch, cfg.model.horizon, 6)
    target[..., 0], target[..., 2], target[..., 4] = 25.0 * t, 1.0, 25.0  # x, cos(yaw), vx in the agent frame
    return TensorDict(features=featurize(scene, center, cfg.model), target=target, batch_size=[batch])


def _pretrain(batch: int, seed: int, world: bool = False):
    import torch

    from forsim.config import compose
    from forsim.features import featurize
    from forsim.models.planner import Planner
    from forsim.pretrain import planner_losses

    cfg = compose(["model=small"])
    torch.manual_seed(seed)
    planner = Planner.from_cfg(cfg.model, dt=float(cfg.env.dt))
    params = list(planner.parameters())
    opt = torch.optim.AdamW(params, lr=1e-3)
    b = _planner_batch(cfg, batch, seed)

    def train_step():
        terms = planner_losses(planner, b)
        opt.zero_grad(set_to_none=True)
        terms["loss"].backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        opt.step()

    if not world:
        return train_step
    from forsim.envs.world import World

    env = World(cfg.env, seed=seed)
    env.reset(seed)
    episode = [seed]
    center = torch.ones(1, dtype=torch.long)  # the vehicle after the AV, like real_states

    def step():
        if env.done:
            episode[0] += 1
            env.reset(episode[0])
        for _ in range(env.frames_per_decision):
            env.step_frame()
        with torch.no_grad():
            planner(featurize(env.scene(), center, cfg.model))
        train_step()

    return step


def _busy():
    def step():
        n = 0
        for i in range(20_000):
            n += i
        return n

    return step


def _machine_jiffies() -> tuple[int, int]:
    """(busy, total) jiffies of the whole machine so far (``/proc/stat``; (0, 0) where there is none)."""
    try:
        with open("/proc/stat") as f:
            values = [int(v) for v in f.readline().split()[1:9]]  # user nice system idle iowait irq softirq steal
    except (OSError, ValueError):
        return 0, 0
    return sum(values) - values[3] - values[4], sum(values)


def _child(spec_json: str) -> None:
    """A child's body: the workload of ``spec`` (JSON), warmed up; a competitor prints READY and runs
    until SIGTERM, then prints the cores it used; a measured child prints one JSON row."""
    spec = json.loads(spec_json)
    if spec["workload"] == "busy":
        step, threads = _busy(), 0
    else:
        import torch

        if spec["threads"] == "policy":
            from forsim.threads import set_threads

            set_threads(None)
        elif spec["threads"] != "torch":
            torch.set_num_threads(int(spec["threads"]))
        threads = torch.get_num_threads()
        build = {"matmul": _matmul, "pretrain-like": _pretrain,
                 "finetune-like": lambda b, s: _pretrain(b, s, world=True)}[spec["workload"]]
        step = build(spec["batch"], spec["seed"])
    t0, warm = time.perf_counter(), min(0.5, spec["seconds"])
    for _ in range(100):  # warm-up: allocator, thread pool, caches (one step at least)
        step()
        if time.perf_counter() - t0 > warm:
            break
    if spec["role"] == "compete":
        stop = []
        signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
        print(READY, flush=True)
        w0, c0 = time.perf_counter(), time.process_time()
        while not stop:
            step()
        print(json.dumps({"cores": (time.process_time() - c0) / (time.perf_counter() - w0)}), flush=True)
        return
    steps, w0, c0, (b0, j0) = 0, time.perf_counter(), time.process_time(), _machine_jiffies()
    while steps < 1 or time.perf_counter() - w0 < spec["seconds"]:
        step()
        steps += 1
    wall, cpu, (b1, j1) = time.perf_counter() - w0, time.process_time() - c0, _machine_jiffies()
    machine = (b1 - b0) / (j1 - j0) * (os.cpu_count() or 1) if j1 > j0 else float("nan")
    env = ",".join(f"{k}={os.environ[k]}" for k in ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT") if k in os.environ)
    print(json.dumps({"threads": threads, "env": env or "-", "steps": steps, "wall_s": wall,
                      "ms_per_step": wall / steps * 1e3, "cpu_per_wall": cpu / wall,
                      "machine_cores": machine}), flush=True)


# --- the parent --------------------------------------------------------------------------------------


def _env(policy: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in STRIPPED}
    env.update(policy_settings(policy)[0])
    return env


def _command(spec: dict) -> list[str]:
    return [sys.executable, "-c", "import sys; from forsim.bench.threads import _child; _child(sys.argv[1])",
            json.dumps(spec)]


def _start_competitor(spec: dict, env: dict[str, str], timeout: float = 120.0) -> subprocess.Popen:
    proc = subprocess.Popen(_command(spec), env=env, stdout=subprocess.PIPE, text=True)
    if not select.select([proc.stdout], [], [], timeout)[0] or proc.stdout.readline().strip() != READY:
        proc.kill()
        raise RuntimeError(f"the competitor {spec['workload']} did not start within {timeout:.0f} s")
    return proc


def _stop_competitor(proc: subprocess.Popen) -> float:
    """Stops the competitor; returns the cores it used while it competed."""
    proc.send_signal(signal.SIGTERM)
    out, _ = proc.communicate(timeout=60)
    return json.loads(out.strip().splitlines()[-1])["cores"]


def measure(policy: str, competitor: str, workload: str, batch: int, seconds: float, seed: int = 0) -> dict:
    """One row: ``workload`` under ``policy`` timed for ``seconds`` beside ``competitor`` (fresh processes)."""
    env = _env(policy)
    spec = {"workload": workload, "batch": batch, "threads": policy_settings(policy)[1], "seconds": seconds,
            "seed": seed, "role": "measure"}
    rival = None
    if competitor != "alone":
        rival = _start_competitor({**spec, "role": "compete", "seed": seed + 1,
                                   **({"workload": "busy"} if competitor == "busy" else {})}, env)
    try:
        res = subprocess.run(_command(spec), env=env, capture_output=True, text=True, timeout=seconds + 300)
    finally:
        cores = _stop_competitor(rival) if rival is not None else 0.0
    if res.returncode != 0:
        raise RuntimeError(f"the {workload} child under {policy} failed:\n{res.stderr[-3000:]}")
    row = json.loads(res.stdout.strip().splitlines()[-1])
    # spinning counts as busy in both terms: what is left is other work on the machine
    other = max(0.0, row["machine_cores"] - row["cpu_per_wall"] - cores)
    return {"workload": workload, "policy": policy, "competitor": competitor, **row, "competitor_cores": cores,
            "other_cores": other}


def _names(text: str, known, what: str) -> list[str]:
    names = [n.strip() for n in text.split(",") if n.strip()]
    bad = [n for n in names if not known(n)]
    if bad or not names:
        choices = ", ".join(POLICIES) + ", spin=N, threads=N" if what == "policy" else ", ".join(COMPETITORS)
        raise SystemExit(f"unknown {what}(s) {', '.join(bad) or '(none given)'}: choose from {choices}")
    return names


def _is_policy(name: str) -> bool:
    try:
        policy_settings(name)
    except KeyError:
        return False
    return True


def run(args: argparse.Namespace) -> list[dict]:
    policies = _names(args.policies, _is_policy, "policy")
    competitors = _names(args.competitors, COMPETITORS.__contains__, "competitor")
    if "alone" not in competitors:  # the ratios need it
        competitors.insert(0, "alone")
    batch = args.batch or WORKLOADS[args.workload]
    print(f"workload {args.workload} (batch {batch}), {args.seconds:g} s timed per configuration; "
          f"{os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f} before", flush=True)
    rows = []
    for policy in policies:
        for competitor in competitors:
            kept = None
            for _ in range(1 + args.retries):
                row = measure(policy, competitor, args.workload, batch, args.seconds, args.seed)
                print(f"  {policy} beside {competitor}: {row['ms_per_step']:.2f} ms/step, other work on "
                      f"{row['other_cores']:.2f} cores", flush=True)
                if kept is None or row["other_cores"] < kept["other_cores"]:
                    kept = row
                if row["other_cores"] <= QUIET_CORES:
                    break
            rows.append(kept)
    alone = {r["policy"]: r["ms_per_step"] for r in rows if r["competitor"] == "alone"}
    for r in rows:
        r["vs_alone"] = r["ms_per_step"] / alone[r["policy"]]
        r["vs_default_alone"] = r["ms_per_step"] / alone["default"] if "default" in alone else float("nan")
    print(format_table(rows))
    if args.out:
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        with out.open("w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=COLUMNS)
            writer.writeheader()
            writer.writerows({k: r[k] for k in COLUMNS} for r in rows)
        print(f"wrote {out}")
    return rows


def format_table(rows: list[dict]) -> str:
    head = (f"{'policy':<9} {'beside':<6} {'threads':>7} {'env':<24} {'steps':>6} {'wall s':>7} {'ms/step':>8} "
            f"{'cpu/wall':>8} {'rival cores':>11} {'other cores':>11} {'x alone':>7} {'x default alone':>15}")
    lines = [head]
    for r in rows:
        lines.append(f"{r['policy']:<9} {r['competitor']:<6} {r['threads']:>7} {r['env']:<24} {r['steps']:>6} "
                     f"{r['wall_s']:>7.2f} {r['ms_per_step']:>8.2f} {r['cpu_per_wall']:>8.2f} "
                     f"{r['competitor_cores']:>11.2f} {r['other_cores']:>11.2f} {r['vs_alone']:>7.2f} "
                     f"{r['vs_default_alone']:>15.2f}")
    return "\n".join(lines)
