"""``python -m forsim.bench predictor [--variants ...] [overrides]``: what makes the predictor beat constant velocity?

"Stepwise" prediction is constant velocity wherever the predictor does not beat it (issue: the predictor that earns
the word). This bench trains the predictor alone, once per variant, on the driving logs of the config the overrides
compose (``budget=small`` by default; built and cached if missing, as the main job would), all variants on the same
samples and the same held-out episodes, and prints for each the held-out ADE against constant velocity's of the
same neighbours over the first 1, 2 and 4 s, as a ratio (below 1: the predictor is better) with its 95 % bootstrap
interval over held-out samples, and each variant's paired difference to the first.

Variants (:data:`VARIANTS`):

- ``joint``: the recipe before: trained beside the planner for ``budget.pretrain.epochs``, one AdamW and one gradient
  norm clip over both models' gradients (the planner's takes most of the norm, so the predictor's steps shrink);
- ``own_clip``: alone, its own optimiser and clip (:func:`forsim.pretrain.fit_predictor`), for the planner's epochs
  and patience;
- ``pretrain``: what pre-training does now: ``fit_predictor`` for ``budget.pretrain.predictor_epochs`` (patience
  ``predictor_patience``);
- ``position``: ``pretrain`` with the anchor term on positions only (the paper's anchor term averages the six point
  features: positions, heading, velocity);
- ``wide``: ``pretrain`` with a predictor of the planner's size (``model.d_model``, two layers).
"""

from __future__ import annotations

import argparse
import copy
import math
import time

from forsim.bench.common import set_threads
from forsim.config import compose

HELP = "the predictor's held-out ADE against constant velocity's, per training variant (1, 2, 4 s)"

# name -> what differs from the config's pre-training of the predictor
VARIANTS = {
    "joint": {"joint": True},
    "own_clip": {"planner_epochs": True},
    "pretrain": {},
    "position": {"position_only": True},
    "wide": {"wide": True},
}
HORIZONS = (1.0, 2.0, 4.0)  # [s] the ADE's horizons


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("overrides", nargs="*", help="config overrides (budget=small env=mix seed=0 ...)")
    p.add_argument("--variants", default="all", help=f"comma-separated of {', '.join(VARIANTS)}, or all")
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")


def predictor_sizes(cfg, wide: bool) -> dict:
    m = cfg.model
    if wide:
        return dict(d_model=int(m.d_model), n_heads=int(m.n_heads), encoder_layers=2, ffn_ratio=int(m.ffn_ratio))
    s = m.predictor
    return dict(d_model=int(s.d_model), n_heads=int(s.n_heads), encoder_layers=int(s.encoder_layers),
                ffn_ratio=int(s.ffn_ratio))


def position_loss(pred, target, valid, dt):
    """:func:`forsim.models.predictor.predictor_loss` with the anchor term on the positions only."""
    import torch.nn.functional as F

    from forsim.models.predictor import predictor_loss

    out = predictor_loss(pred, target, valid, dt)
    Tf = target.shape[-2]
    anchor = F.smooth_l1_loss(pred[..., :Tf, :2], target[..., :2], reduction="none")
    mask = valid[..., None].expand_as(anchor)
    loss_anchor = anchor.masked_fill(~mask, 0.0).sum() / mask.sum().clamp_min(1)
    out["loss"] = out["loss"] - out["loss_anchor"] + loss_anchor
    out["loss_anchor"] = loss_anchor
    return out


def train_variant(cfg, train_data, val_data, variant: dict, seed: int):
    """The predictor trained under ``variant`` (:data:`VARIANTS`) at its best held-out epoch, and the epochs run."""
    import torch

    from forsim.models.predictor import Predictor, predictor_loss
    from forsim.pretrain import fit_predictor

    m, p, dt = cfg.model, cfg.budget.pretrain, float(cfg.env.dt)
    torch.manual_seed(seed)
    if variant.get("joint"):
        return train_joint(cfg, train_data, val_data, seed)
    predictor = Predictor(**predictor_sizes(cfg, bool(variant.get("wide"))), horizon=int(m.horizon), dt=dt,
                          history_frames=int(m.history_frames))
    own = variant.get("planner_epochs")
    predictor, ran, _ = fit_predictor(predictor, train_data, val_data, dt, p, seed,
                                      epochs=int(p.epochs) if own else None, patience=int(p.patience) if own else None,
                                      loss_fn=position_loss if variant.get("position_only") else predictor_loss,
                                      progress=False)
    return predictor, ran


def train_joint(cfg, train_data, val_data, seed: int):
    """The recipe before ``fit_predictor``: the predictor beside the planner, one AdamW and one gradient clip over
    both, ``budget.pretrain.epochs`` (early stop on the sum of both held-out losses); the predictor and the epochs."""
    import torch

    from forsim.models.planner import Planner
    from forsim.models.predictor import Predictor
    from forsim.pretrain import losses

    m, p, dt = cfg.model, cfg.budget.pretrain, float(cfg.env.dt)
    planner, predictor = Planner.from_cfg(m, dt=dt), Predictor.from_cfg(m, dt=dt)
    params = list(planner.parameters()) + list(predictor.parameters())
    lr, bs = float(p.get("lr", 1e-3)), int(p.batch_size)
    opt = torch.optim.AdamW(params, lr=lr, weight_decay=float(p.get("weight_decay", 1e-4)))
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr,
                                                total_steps=int(p.epochs) * math.ceil(len(train_data) / bs))
    g = torch.Generator().manual_seed(seed)
    best, best_state, bad, ran = math.inf, None, 0, 0
    for _ in range(int(p.epochs)):
        ran += 1
        planner.train(), predictor.train()
        for chunk in torch.randperm(len(train_data), generator=g).split(bs):
            loss = losses(planner, predictor, train_data[chunk], dt)["loss"]
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(params, float(p.get("max_grad_norm", 1.0)))
            opt.step(), sched.step()
        planner.eval(), predictor.eval()
        with torch.inference_mode():
            val = sum(losses(planner, predictor, b, dt)["loss"].item() * len(b) for b in val_data.split(512))
        if val < best - 1e-4:
            best, bad, best_state = val, 0, copy.deepcopy(predictor.state_dict())
        else:
            bad += 1
            if bad >= int(p.patience):
                break
    predictor.load_state_dict(best_state)
    return predictor.eval(), ran


def heldout_parts(predictor, val_data, dt: float):
    """Per held-out sample: the predictor's and constant velocity's summed ADE over the neighbours whose whole future
    is logged, for each horizon of :data:`HORIZONS` (``pred_<h>s``, ``cv_<h>s``), a DataFrame of ``[samples]``."""
    import pandas as pd
    import torch

    rows = []
    with torch.no_grad():
        for b in val_data.split(512):
            f, nb = b["features"], b["neighbor_target"]
            T = nb.shape[-2]
            steps = torch.arange(1, T + 1, dtype=torch.float32) * dt
            pred = predictor(f)["trajectories"][..., :T, :2]
            now = f["neighbors"][:, :, -1]
            cv = now[..., None, 0:2] + now[..., None, 4:6] * steps[:, None]
            valid = b["neighbor_valid"].all(-1)  # [b, K]
            part = {}
            for h in HORIZONS:
                k = round(h / dt)
                for name, traj in (("pred", pred), ("cv", cv)):
                    err = torch.linalg.vector_norm(traj[..., :k, :] - nb[..., :k, :2], dim=-1).mean(-1)
                    part[f"{name}_{h:g}s"] = torch.where(valid, err, 0.0).sum(-1).numpy()
            rows.append(pd.DataFrame(part))
    return pd.concat(rows, ignore_index=True)


def run(args: argparse.Namespace) -> None:
    import pandas as pd

    from forsim.demos import load_or_build_demos
    from forsim.fidelity.measures import Measure, difference, estimate
    from forsim.pretrain import batches, make_samples, split_by_episode

    set_threads(args.threads)
    cfg = compose(["budget=small", *args.overrides])
    names = list(VARIANTS) if args.variants == "all" else args.variants.split(",")
    unknown = [n for n in names if n not in VARIANTS]
    if unknown:
        raise SystemExit(f"unknown variant(s) {', '.join(unknown)}: one of {', '.join(VARIANTS)}")
    start = time.perf_counter()
    logs = load_or_build_demos(cfg)
    m, p, dt = cfg.model, cfg.budget.pretrain, float(cfg.env.dt)
    samples = make_samples(logs, m.horizon, p.get("radius"))
    train_pairs, val_pairs = split_by_episode(samples, logs["episode"], float(p.val_fraction), int(cfg.seed))
    train_data, val_data = batches(logs, train_pairs, m), batches(logs, val_pairs, m)
    print(f"predictor: env={cfg.env.name} budget={cfg.budget.name} seed={cfg.seed}, {len(train_pairs)} training and "
          f"{len(val_pairs)} held-out samples (logs ready in {time.perf_counter() - start:.0f} s)")
    parts, epochs, times = {}, {}, {}
    for name in names:
        t0 = time.perf_counter()
        predictor, epochs[name] = train_variant(cfg, train_data, val_data, VARIANTS[name], int(cfg.seed))
        parts[name] = heldout_parts(predictor, val_data, dt)
        times[name] = time.perf_counter() - t0
        print(f"  {name}: {epochs[name]} epochs in {times[name]:.0f} s", flush=True)
    measures = {h: Measure(f"ratio_{h:g}s", f"pred_{h:g}s", f"cv_{h:g}s", "", "") for h in HORIZONS}
    table = []
    for name in names:
        row = {"variant": name, "epochs": epochs[name]}
        for h, meas in measures.items():
            e = estimate(parts[name], meas)
            row[f"ADE/CV {h:g} s"] = f"{e.value:.3f} [{e.low:.3f}, {e.high:.3f}]"
        cv = parts[name][f"cv_{HORIZONS[-1]:g}s"].sum() / max(1, len(parts[name]))
        row["CV ADE 4 s [m, summed over a sample's neighbours]"] = f"{cv:.2f}"
        table.append(row)
    print("\nheld-out ADE / constant velocity's ADE (95 % bootstrap interval over held-out samples; < 1: better):")
    print(pd.DataFrame(table).set_index("variant").to_string())
    first = names[0]
    print(f"\npaired differences of the 4 s ratio to {first} (* the interval excludes 0):")
    for name in names[1:]:
        d = difference(parts[name], parts[first], measures[HORIZONS[-1]])
        star = " *" if d.low > 0 or d.high < 0 else ""
        print(f"  {name} - {first} = {d.value:+.4f} [{d.low:+.4f}, {d.high:+.4f}]{star}")
    print(f"\n{time.perf_counter() - start:.0f} s in all")
