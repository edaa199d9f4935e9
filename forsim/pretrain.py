"""Imitation pre-training of the planner and the predictor on the driving logs (paper Sec. III-A).

Samples are every vehicle at every logged decision step whose whole future (``model.horizon``
frames) is in the log. Before training, the longitudinal modes' anchor accelerations are fitted to the
training futures (:func:`fit_lon_accel`). For a sample, the planner's *target mode* is the reference
line the vehicle actually drives on (least mean lateral offset of its logged future to each reference
line) and, on that line, the longitudinal mode whose anchor is closest to the logged future; that
candidate alone is regressed (winner-takes-all). The planner's loss is

    L1(winner positions) + SmoothL1(winner headings, velocities) + CE(scores, target mode)

Then the predictor is trained on its own (own optimiser, gradient clip and ``budget.pretrain.predictor_epochs``) by
the paper's composite loss (:func:`forsim.models.predictor.predictor_loss`), its targets the logged futures of the
centre vehicle's K neighbours. Episodes are split into training and held-out episodes; each model's training stops
early when its held-out loss stops improving, and keeps its best weights.

The result is cached like the logs (``<cache_dir>/pretrain/<hash>.pt``, keyed by the config that
makes it, atomic, file-locked, in layers: ``forsim.cache``): every fine-tuning run of a sweep with the same
seed reuses it.
"""

from __future__ import annotations

import copy
import logging
import math
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import hydra
import torch
import torch.nn.functional as F
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDict
from torchrl.record.loggers.csv import CSVLogger
from tqdm.auto import tqdm

from forsim.budget import stage_problems
from forsim.cache import CorruptCacheError, cached, config_hash, entry_path
from forsim.checks import check
from forsim.config import CONFIG_NAME, CONFIG_PATH, register, validate
from forsim.demos import demos_key, load_or_build_demos
from forsim.device import module_device, run_device
from forsim.features import featurize, to_agent
from forsim.models.planner import Planner, along_track
from forsim.models.predictor import Predictor, predictor_loss
from forsim.scene import ROLE_PAD, Scene, project_to_polyline
from forsim.sim import agent_state, state_to_points

log = logging.getLogger(__name__)

# 10: the predictor trained after the planner, with its own optimiser, clip and epochs; 9: the predictor's own sizes,
# stacked-history agent encoder; 8: residuals on anchors fitted for minADE (0.4 m/s^2 apart), assigned by anchor
PRETRAIN_VERSION = 10
# The model keys a checkpoint must agree on to be loaded into a model built from cfg.model.
MODEL_KEYS = ("d_model", "n_heads", "encoder_layers", "decoder_layers", "n_ref", "n_lon", "horizon",
              "n_neighbors", "n_lanes", "lane_points", "lane_spacing", "ref_points", "ref_spacing", "lateral_tau",
              "predictor", "history_frames", "ffn_ratio")


class CheckpointMismatchError(ValueError):
    """A pre-trained checkpoint was made for another model config."""


@dataclass
class Pretrained:
    """The frozen result of pre-training (both models in eval mode) and its held-out metrics."""

    planner: Planner
    predictor: Predictor
    metrics: dict

    def to(self, device) -> Pretrained:
        """Both models on ``device`` (in place; returns self)."""
        self.planner.to(device), self.predictor.to(device)
        return self


# --- samples and targets --------------------------------------------------------------------------


def make_samples(logs: TensorDict, horizon: int, radius: float | None = None) -> torch.Tensor:
    """``[M, 2]`` (step, agent) index pairs of every vehicle with its whole future in the log, and,
    with ``radius``, within that distance of the AV (where CBVs are chosen: the traffic policy
    never drives a vehicle far from the AV, so those samples buy little for their cost)."""
    scene: Scene = logs["scene"]
    ok = scene.agent_valid[..., -1] & (scene.role != ROLE_PAD) & logs["future_valid"][..., :horizon].all(-1)
    if radius is not None:
        xy = scene.agents[..., -1, :2]
        ok &= torch.linalg.vector_norm(xy - xy[:, :1], dim=-1) <= radius
    return ok.nonzero()


def split_by_episode(samples: torch.Tensor, episode: torch.Tensor, val_fraction: float,
                     seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Held-out *episodes* (not samples: consecutive steps are near-duplicates), of those with samples (an
    episode may have none: its AV crashed at once, or no vehicle came near it)."""
    episodes = episode[samples[:, 0]].unique()
    g = torch.Generator().manual_seed(seed)
    perm = episodes[torch.randperm(len(episodes), generator=g, device=g.device)]
    n_val = max(1, round(val_fraction * len(episodes))) if len(episodes) > 1 else 0
    val_eps = perm[:n_val]
    is_val = torch.isin(episode[samples[:, 0]], val_eps)
    if n_val == 0:  # a single episode: hold out its last steps instead
        steps = samples[:, 0]
        is_val = steps >= torch.quantile(steps.float(), 1 - val_fraction)
    return samples[~is_val], samples[is_val]


def centre_future(logs: TensorDict, pairs: torch.Tensor, horizon: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The logged future ``[b, T, 6]`` of each pair's vehicle in its own current frame, and its current
    speed ``[b]`` (the same targets as :func:`batch`, without featurizing the scenes)."""
    s, a = pairs[:, 0], pairs[:, 1]
    now = logs["scene"].agents[s, a, -1]  # [b, F]
    points = state_to_points(agent_state(logs["future"][s, a, :horizon]))  # [b, T, 6] world frame
    return to_agent(points, now[:, :2], now[:, 2]), now[:, 3]


def batch(logs: TensorDict, pairs: torch.Tensor, cfg_model) -> TensorDict:
    """Features and targets of ``pairs [b, 2]``: the centre's future ``[b, T, 6]`` and its
    neighbours' futures ``[b, K, T, 6]`` (with ``[b, K, T]`` masks), in the centre's frame."""
    T = cfg_model.horizon
    s, a = pairs[:, 0], pairs[:, 1]
    scene: Scene = logs["scene"][s]
    feats = featurize(scene, a, cfg_model)
    origin = feats["origin"]
    future = logs["future"][s][..., :T, :]  # [b, N, T, F]
    points = state_to_points(agent_state(future))  # [b, N, T, 6] world frame
    target = to_agent(points[torch.arange(len(a), device=a.device), a], origin[:, :2], origin[:, 2])
    nidx = feats["neighbor_index"].clamp_min(0)
    nb = points.gather(1, nidx[:, :, None, None].expand(-1, -1, T, 6))
    nb = to_agent(nb, origin[:, None, :2], origin[:, None, 2])
    nb_valid = logs["future_valid"][s][..., :T].gather(1, nidx[:, :, None].expand(-1, -1, T))
    nb_valid &= feats["neighbor_mask"][..., None]
    return TensorDict(features=feats, target=target, neighbor_target=nb, neighbor_valid=nb_valid,
                      batch_size=[len(a)])


def batches(logs: TensorDict, pairs: torch.Tensor, cfg_model, chunk: int = 2048) -> TensorDict:
    """:func:`batch` of all ``pairs``, ``chunk`` at a time (featurizing bounds its own memory): computed
    once, then indexed every epoch, since the features of a pair never change."""
    parts = [batch(logs, c, cfg_model) for c in pairs.split(chunk)]
    return torch.cat(parts) if parts else batch(logs, pairs, cfg_model)


def fit_lon_accel(target: torch.Tensor, speed: torch.Tensor, n_lon: int, dt: float, lo: float = -4.0,
                  hi: float = 2.0, step: float = 0.05, min_separation: float = 0.4, iters: int = 20) -> torch.Tensor:
    """The longitudinal modes' anchor accelerations [m/s^2], ``[n_lon]`` ascending, chosen on a grid
    (``lo .. hi`` every ``step``) to minimise the anchors' own longitudinal minADE over the samples:
    mean over samples of ``min_k mean_t |x(t) - s_k(t)|``, ``s_k`` the distance along the line at
    acceleration k (:func:`~forsim.models.planner.along_track`), with the modes at least
    ``min_separation`` apart. That is k-medoids under the measure the planner is judged by. The
    separation keeps each mode a distinct behaviour: without it two modes land within 0.1 m/s^2 of
    cruising, their scores' target is a coin toss, and a closed-loop policy that keeps picking the
    slower twin drifts several m/s below the traffic. Coordinate descent from the quantiles of the
    samples' least-squares constant accelerations. target ``[b, T, 6]`` agent frame, speed ``[b]``."""
    T = target.shape[1]
    t = torch.arange(1, T + 1, dtype=target.dtype, device=target.device) * dt
    basis = 0.5 * t**2
    fitted = ((target[..., 0] - speed[:, None] * t) * basis).sum(-1) / (basis**2).sum()
    grid = torch.linspace(lo, hi, round((hi - lo) / step) + 1, dtype=target.dtype, device=target.device)
    modes = torch.arange(n_lon, device=target.device)
    cost = torch.cat([(along_track(v, grid, T, dt) - x[:, None, :, 0]).abs().mean(-1)  # [b, grid]
                      for v, x in zip(speed.split(4096), target.split(4096), strict=True)])
    start = torch.quantile(fitted, (modes.to(target.dtype) + 0.5) / n_lon).clamp(lo, hi)
    pick = (start[:, None] - grid).abs().argmin(-1)
    for _ in range(iters):
        before = pick.clone()
        for k in range(n_lon):
            others = pick[modes != k]
            # Each sample's best other mode (+inf when there is none), against every grid choice for mode k.
            best_other = torch.cat([cost[:, others], torch.full_like(cost[:, :1], torch.inf)], 1).amin(-1, True)
            far = ((grid[:, None] - grid[others]).abs() >= min_separation - 1e-6).all(-1)
            pick[k] = torch.where(far, torch.minimum(best_other, cost).mean(0), torch.inf).argmin()
        if torch.equal(pick, before):
            break
    return grid[pick].sort().values


def target_mode(target: torch.Tensor, refs: torch.Tensor, ref_point_valid: torch.Tensor,
                ref_mask: torch.Tensor, trajectories: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The reference line the vehicle drives on and the closest longitudinal mode on it.

    target ``[b, T, 6]``; refs ``[b, R, P, >=2]`` with ``ref_point_valid [b, R, P]``, ``ref_mask [b, R]``;
    trajectories ``[b, R, Nl, T, 6]`` the modes to compare (pre-training passes the anchors), all in the
    agent frame. Returns (ref ``[b]``, lon ``[b]``).
    """
    T = target.shape[1]
    late = target[:, T // 2 :, None, :2].transpose(1, 2)  # [b, 1, T/2, 2]: where the vehicle ends up
    _, d, _ = project_to_polyline(late, refs[:, :, None, :, :2], ref_point_valid[:, :, None, :])
    offset = torch.where(ref_mask, d.abs().mean(-1), torch.inf)  # [b, R]
    ref = offset.argmin(-1)
    on_ref = trajectories[torch.arange(len(ref), device=ref.device), ref]  # [b, Nl, T, 6]
    ade = torch.linalg.vector_norm(on_ref[..., :2] - target[:, None, :, :2], dim=-1).mean(-1)
    return ref, ade.argmin(-1)


def planner_losses(planner: Planner, b: TensorDict) -> TensorDict:
    """The planner's pre-training loss terms (scalars) of one batch; ``loss`` is their sum."""
    f = b["features"]
    out = planner(f)
    traj, logits = out["trajectories"], out["logits"]
    n, R, Nl = logits.shape
    with torch.no_grad():
        # Modes assigned by their anchors, not by the moving candidates: a sample's label stays put,
        # so the scores' cross-entropy has a fixed target and each mode's residual its own samples.
        ref, lon = target_mode(b["target"], f["refs"], f["ref_point_valid"], f["ref_mask"], planner.anchors(f))
    rows = torch.arange(n, device=logits.device)
    winner = traj[rows, ref, lon]  # [b, T, 6]
    # L1 on the positions: the futures are mostly within decimetres of the anchors, where SmoothL1's
    # quadratic part gives the residuals almost no gradient next to the score's cross-entropy.
    loss_traj = (F.l1_loss(winner[..., :2], b["target"][..., :2])
                 + F.smooth_l1_loss(winner[..., 2:], b["target"][..., 2:]))
    loss_score = F.cross_entropy(logits.reshape(n, R * Nl), ref * Nl + lon)
    return TensorDict(loss=loss_traj + loss_score, loss_traj=loss_traj, loss_score=loss_score)


def predictor_losses(predictor: Predictor, b: TensorDict, dt: float, loss_fn=predictor_loss) -> TensorDict:
    """The predictor's pre-training loss terms of one batch (``loss_fn``: :func:`forsim.models.predictor.predictor_loss`
    or one of its signature)."""
    return loss_fn(predictor(b["features"])["trajectories"], b["neighbor_target"], b["neighbor_valid"], dt)


def losses(planner: Planner, predictor: Predictor | None, b: TensorDict, dt: float) -> TensorDict:
    """Both models' loss terms of one batch, ``loss`` their sum (the planner's alone if ``predictor`` is None)."""
    out = planner_losses(planner, b)
    if predictor is None:
        return out
    p = predictor_losses(predictor, b, dt)
    out.update(loss=out["loss"] + p["loss"], loss_pred=p["loss"], loss_pred_anchor=p["loss_anchor"],
               loss_pred_kin=p["loss_kin"], loss_pred_smooth=p["loss_smooth"])
    return out


# --- held-out quality ------------------------------------------------------------------------------


@torch.inference_mode()
def evaluate_heldout(planner: Planner, predictor: Predictor, logs: TensorDict, pairs: torch.Tensor, cfg_model,
                     dt: float, batch_size: int = 512) -> dict:
    """minADE over candidates, top-score candidate ADE, predictor ADE, each with the ADE of
    constant-velocity extrapolation of the same agents (metres, averaged over samples / agents)."""
    planner.eval(), predictor.eval()
    device = module_device(planner)
    sums = dict(min_ade=0.0, top_ade=0.0, cv_ade=0.0, pred_ade=0.0, pred_cv_ade=0.0)
    n_plan, n_pred = 0, 0
    steps = torch.arange(1, cfg_model.horizon + 1, dtype=torch.float32, device=device) * dt
    for chunk in pairs.split(batch_size):
        b = batch(logs, chunk, cfg_model).to(device)
        f, target = b["features"], b["target"]
        out = planner(f)
        traj = out["trajectories"].flatten(1, 2)  # [b, G, T, 6]
        ade = torch.linalg.vector_norm(traj[..., :2] - target[:, None, :, :2], dim=-1).mean(-1)
        ade = torch.where(out["valid"].flatten(1), ade, torch.inf)
        top = out["logits"].flatten(1).argmax(-1)
        cur = f["agent"][:, -1]  # centre frame: position 0, velocity (vx, vy)
        cv = cur[:, None, 0:2] + cur[:, None, 4:6] * steps[None, :, None]
        sums["min_ade"] += ade.amin(-1).sum().item()
        sums["top_ade"] += ade.gather(1, top[:, None]).sum().item()
        sums["cv_ade"] += torch.linalg.vector_norm(cv - target[..., :2], dim=-1).mean(-1).sum().item()
        n_plan += len(chunk)
        pred = predictor(f)["trajectories"]
        valid = b["neighbor_valid"].all(-1)  # neighbours with their whole future logged
        nb, now = b["neighbor_target"], f["neighbors"][:, :, -1]
        cv_nb = now[..., None, 0:2] + now[..., None, 4:6] * steps[:, None]
        err = torch.linalg.vector_norm(pred[..., :2] - nb[..., :2], dim=-1).mean(-1)
        err_cv = torch.linalg.vector_norm(cv_nb - nb[..., :2], dim=-1).mean(-1)
        sums["pred_ade"] += err[valid].sum().item()
        sums["pred_cv_ade"] += err_cv[valid].sum().item()
        n_pred += int(valid.sum())
    metrics = {k: v / max(n_plan if not k.startswith("pred") else n_pred, 1) for k, v in sums.items()}
    metrics.update(samples=n_plan, neighbors=n_pred)
    return metrics


# --- training --------------------------------------------------------------------------------------


def train(cfg: DictConfig, logs: TensorDict, log_dir: Path | None = None, progress: bool = True) -> Pretrained:
    """Pre-train a planner and a predictor on ``logs`` (host tensors) on ``cfg.device``; deterministic for
    ``cfg.seed`` on one kind of device (the initial weights and the sample order are drawn on the host). The planner
    first (``budget.pretrain.epochs``), then the predictor with its own optimiser, gradient clip and epochs
    (``budget.pretrain.predictor_epochs``, :func:`fit_predictor`): beside the planner, under one clip of both
    gradients, it stayed within a few % of constant velocity (``python -m forsim.bench predictor``)."""
    check(stage_problems("pretrain", cfg.budget.pretrain))
    torch.manual_seed(cfg.seed)
    m, p, dt, device = cfg.model, cfg.budget.pretrain, float(cfg.env.dt), run_device(cfg)
    planner, predictor = Planner.from_cfg(m, dt=dt).to(device), Predictor.from_cfg(m, dt=dt).to(device)
    params = list(planner.parameters())
    opt = torch.optim.AdamW(params, lr=float(p.get("lr", 1e-3)), weight_decay=float(p.get("weight_decay", 1e-4)))
    samples = make_samples(logs, m.horizon, p.get("radius"))
    train_pairs, val_pairs = split_by_episode(samples, logs["episode"], float(p.val_fraction), int(cfg.seed))
    if len(train_pairs) == 0 or len(val_pairs) == 0:
        raise RuntimeError(f"pre-training needs training and held-out samples; got {len(train_pairs)} and "
                           f"{len(val_pairs)} from {len(samples)}: raise budget.demos.episodes or duration")
    log.info("pre-training on %d samples (%d held out), %d epochs max", len(train_pairs), len(val_pairs), p.epochs)
    with torch.no_grad():
        planner.lon_accel.copy_(fit_lon_accel(*centre_future(logs, train_pairs, m.horizon), m.n_lon, dt))
    log.info("longitudinal anchors [m/s^2]: %s", ", ".join(f"{a:.2f}" for a in planner.lon_accel.tolist()))
    logger = CSVLogger(exp_name="pretrain", log_dir=str(log_dir)) if log_dir is not None else None
    g = torch.Generator().manual_seed(int(cfg.seed))
    steps_per_epoch = math.ceil(len(train_pairs) / p.batch_size)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=float(p.get("lr", 1e-3)),
                                                total_steps=int(p.epochs) * steps_per_epoch)
    best, best_state, bad, step = math.inf, None, 0, 0
    # Featurized once on the host (the logs' side), then moved to the device whole.
    train_data, val_data = batches(logs, train_pairs, m).to(device), batches(logs, val_pairs, m).to(device)
    bar = tqdm(range(int(p.epochs)), desc="pre-training", unit="epoch", disable=not progress)
    for epoch in bar:
        planner.train()
        order = torch.randperm(len(train_pairs), generator=g, device=g.device).to(device)
        for chunk in order.split(int(p.batch_size)):
            terms = planner_losses(planner, train_data[chunk])
            opt.zero_grad(set_to_none=True)
            terms["loss"].backward()
            torch.nn.utils.clip_grad_norm_(params, float(p.get("max_grad_norm", 1.0)))
            opt.step(), sched.step()
            step += 1
            if logger is not None and step % 10 == 0:
                for k, v in terms.items():
                    logger.log_scalar(f"train/{k}", v.item(), step=step)
        val = validation_loss(planner, None, logs, val_pairs, m, dt, data=val_data)
        if logger is not None:
            logger.log_scalar("val/loss", val, step=step)
            logger.log_scalar("epoch", epoch, step=step)
        bar.set_postfix(val_loss=f"{val:.3f}", best=f"{min(best, val):.3f}")
        if val < best - 1e-4:
            best, bad = val, 0
            best_state = copy.deepcopy(planner.state_dict())
        else:
            bad += 1
            if bad >= int(p.patience):
                log.info("early stop after epoch %d: held-out loss %.4f did not improve for %d epochs",
                         epoch, best, bad)
                break
    if best_state is None:
        raise RuntimeError(f"pre-training diverged: the held-out loss was never finite ({val}) in {epoch + 1} "
                           "epoch(s); lower budget.pretrain.lr or check the driving logs of this env")
    planner.load_state_dict(best_state)
    predictor, pred_epochs, pred_val = fit_predictor(predictor, train_data, val_data, dt, p, int(cfg.seed),
                                                     logger=logger, progress=progress)
    metrics = evaluate_heldout(planner, predictor, logs, val_pairs, m, dt)
    metrics.update(val_loss=best, epochs=epoch + 1, predictor_val_loss=pred_val, predictor_epochs=pred_epochs,
                   train_samples=len(train_pairs))
    return Pretrained(planner.eval(), predictor.eval(), metrics)


def fit_predictor(predictor: Predictor, train_data: TensorDict, val_data: TensorDict, dt: float, p,
                  seed: int, epochs: int | None = None, patience: int | None = None, loss_fn=predictor_loss,
                  logger: CSVLogger | None = None, progress: bool = True) -> tuple[Predictor, int, float]:
    """Train ``predictor`` on the :func:`batches` ``train_data`` with its own AdamW (``p``: ``cfg.budget.pretrain``'s
    ``lr``, ``weight_decay``, ``batch_size``, ``max_grad_norm``), one-cycle schedule and gradient clip, for ``epochs``
    (default ``p.predictor_epochs``), stopping early when the held-out ``loss_fn`` (``val_data``) did not improve for
    ``patience`` epochs (default ``p.predictor_patience``); returns it at its best epoch, the untrained one included
    (eval mode), the epochs run and the best held-out loss."""
    epochs = int(p.predictor_epochs if epochs is None else epochs)
    patience = int(p.predictor_patience if patience is None else patience)
    params = list(predictor.parameters())
    lr, bs = float(p.get("lr", 1e-3)), int(p.batch_size)
    opt = torch.optim.AdamW(params, lr=lr, weight_decay=float(p.get("weight_decay", 1e-4)))
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=epochs * math.ceil(len(train_data) / bs))
    g = torch.Generator().manual_seed(seed)
    device = module_device(predictor)
    bad, ran = 0, 0

    def held_out() -> float:
        predictor.eval()
        with torch.inference_mode():
            return sum(predictor_losses(predictor, b, dt, loss_fn)["loss"].item() * len(b)
                       for b in val_data.split(512)) / max(len(val_data), 1)

    best, best_state = held_out(), copy.deepcopy(predictor.state_dict())  # untrained: constant velocity's residual 0
    bar = tqdm(range(epochs), desc="pre-training the predictor", unit="epoch", disable=not progress)
    for _ in bar:
        ran += 1
        predictor.train()
        for chunk in torch.randperm(len(train_data), generator=g, device=g.device).to(device).split(bs):
            terms = predictor_losses(predictor, train_data[chunk], dt, loss_fn)
            opt.zero_grad(set_to_none=True)
            terms["loss"].backward()
            torch.nn.utils.clip_grad_norm_(params, float(p.get("max_grad_norm", 1.0)))
            opt.step(), sched.step()
        val = held_out()
        if logger is not None:
            logger.log_scalar("val/predictor_loss", val, step=ran)
        bar.set_postfix(val_loss=f"{val:.3f}", best=f"{min(best, val):.3f}")
        if val < best - 1e-4:
            best, bad, best_state = val, 0, copy.deepcopy(predictor.state_dict())
        else:
            bad += 1
            if bad >= patience:
                break
    if not math.isfinite(best):
        raise RuntimeError(f"pre-training the predictor diverged: its held-out loss was never finite ({best}); lower "
                           "budget.pretrain.lr or check the driving logs of this env")
    predictor.load_state_dict(best_state)
    return predictor.eval(), ran, best


@torch.inference_mode()
def validation_loss(planner, predictor, logs, pairs, cfg_model, dt, batch_size: int = 512,
                    data: TensorDict | None = None) -> float:
    """The mean loss over ``pairs`` (``data``: their :func:`batches`, if already computed); the planner's alone if
    ``predictor`` is None."""
    planner.eval()
    if predictor is not None:
        predictor.eval()
    device = module_device(planner)
    data = batches(logs, pairs, cfg_model).to(device) if data is None else data
    total = 0.0
    for rows in torch.arange(len(pairs), device=device).split(batch_size):
        total += losses(planner, predictor, data[rows], dt)["loss"].item() * len(rows)
    return total / len(pairs)


# --- checkpoints and cache -------------------------------------------------------------------------


def model_config(cfg_model) -> dict:
    plain = OmegaConf.to_container(cfg_model, resolve=True) if isinstance(cfg_model, DictConfig) else dict(cfg_model)
    return {k: plain[k] for k in MODEL_KEYS}


def pretrain_key(cfg: DictConfig) -> dict:
    """Exactly the config pre-training depends on: the logs' key, the model and the pre-training budget."""
    return {"version": PRETRAIN_VERSION, "demos": demos_key(cfg), "model": model_config(cfg.model),
            "pretrain": OmegaConf.to_container(cfg.budget.pretrain, resolve=True)}


def pretrain_entry(cfg: DictConfig) -> str:
    """The cache entry, relative to each layer of ``cfg.cache_dir``: ``pretrain/<hash of pretrain_key>.pt``."""
    return f"pretrain/{config_hash(pretrain_key(cfg))}.pt"


def pretrain_path(cfg: DictConfig) -> Path:
    """The weights' file: in the first layer of ``cfg.cache_dir`` that has it, else in the first layer."""
    return entry_path(cfg.cache_dir, pretrain_entry(cfg))


def save_checkpoint(result: Pretrained, path: Path, cfg_model) -> None:
    torch.save({"version": PRETRAIN_VERSION, "model": model_config(cfg_model),
                "planner": result.planner.state_dict(), "predictor": result.predictor.state_dict(),
                "metrics": result.metrics}, path)


def load_checkpoint(path: str | Path, cfg_model, dt: float = 0.1) -> Pretrained:
    """Load pre-trained weights into models built from ``cfg_model``.

    Raises ``CheckpointMismatchError`` naming every model key whose value differs, and
    ``CorruptCacheError`` for a file that is not a forsim pre-training checkpoint.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"pre-trained checkpoint {path} does not exist: check the path, or leave "
                                "pretrain_checkpoint=null to pre-train (or reuse the cache)")
    try:
        ckpt = torch.load(path, weights_only=True, map_location="cpu")  # made on any device
    except Exception as err:  # noqa: BLE001 - truncated, not a torch file, ...
        raise CorruptCacheError(f"{path} is not a readable checkpoint ({err})") from err
    if not isinstance(ckpt, dict) or ckpt.get("version") != PRETRAIN_VERSION or "model" not in ckpt:
        raise CorruptCacheError(f"{path} is not a forsim pre-training checkpoint (version {PRETRAIN_VERSION})")
    want = model_config(cfg_model)
    diff = {k: (ckpt["model"].get(k), want[k]) for k in MODEL_KEYS if ckpt["model"].get(k) != want[k]}
    if diff:
        lines = ", ".join(f"model.{k}: checkpoint {a!r} vs config {b!r}" for k, (a, b) in diff.items())
        raise CheckpointMismatchError(f"{path} was trained for another model config ({lines}); pick the matching "
                                      "model=... choice or overrides, or pre-train anew")
    planner, predictor = Planner.from_cfg(cfg_model, dt=dt), Predictor.from_cfg(cfg_model, dt=dt)
    try:
        planner.load_state_dict(ckpt["planner"]), predictor.load_state_dict(ckpt["predictor"])
    except RuntimeError as err:
        raise CorruptCacheError(f"{path}: weights do not fit the model ({err})") from err
    return Pretrained(planner.eval(), predictor.eval(), ckpt.get("metrics", {}))


def load_or_pretrain(cfg: DictConfig, logs: TensorDict | None = None, progress: bool = True) -> Pretrained:
    """``cfg.pretrain_checkpoint`` if given, else the cached result for this config, else train it
    (building or loading the driving logs first) and cache it; on ``cfg.device``. The cache entry does not
    depend on the device: weights pre-trained on one are reused on another."""
    dt = float(cfg.env.dt)
    if cfg.get("pretrain_checkpoint"):
        return load_checkpoint(cfg.pretrain_checkpoint, cfg.model, dt).to(run_device(cfg))

    def build(target: Path) -> Pretrained:
        data = logs if logs is not None else load_or_build_demos(cfg, progress=progress)
        log_dir = target.with_suffix("")  # the training logs, beside the entry
        shutil.rmtree(log_dir, ignore_errors=True)  # a rebuild (of a corrupt entry) starts its own logs
        return train(cfg, data, log_dir=log_dir, progress=progress)

    return cached(pretrain_entry(cfg), build=build, save=lambda r, tmp: save_checkpoint(r, tmp, cfg.model),
                  load=lambda p: load_checkpoint(p, cfg.model, dt), what="pre-trained planner and predictor",
                  cache_dir=cfg.cache_dir).to(run_device(cfg))


def format_metrics(metrics: dict) -> str:
    return (f"held-out ({metrics.get('samples', 0)} samples): planner minADE {metrics['min_ade']:.2f} m, "
            f"top-score ADE {metrics['top_ade']:.2f} m, constant velocity {metrics['cv_ade']:.2f} m; "
            f"predictor ADE {metrics['pred_ade']:.2f} m vs constant velocity {metrics['pred_cv_ade']:.2f} m "
            f"({metrics.get('neighbors', 0)} agents)")


def pretrain_stage(cfg: DictConfig, logs: TensorDict) -> Pretrained:
    """Stage 2 of a run: the pre-trained planner and predictor for ``cfg`` (cached), from ``logs``."""
    result = load_or_pretrain(cfg, logs)
    log.info("%s", format_metrics(result.metrics))
    return result


register()


@hydra.main(version_base="1.3", config_path=CONFIG_PATH, config_name=CONFIG_NAME)
def main(cfg: DictConfig) -> None:
    """``python -m forsim.pretrain [overrides]``: build (or load) the driving logs and the pre-trained
    planner and predictor for ``cfg``, and print their held-out quality against constant velocity."""
    validate(cfg)
    start = time.perf_counter()
    result = load_or_pretrain(cfg)
    print(format_metrics(result.metrics))
    m = result.metrics
    print(f"planner minADE / constant-velocity ADE = {m['min_ade'] / m['cv_ade']:.3f} (target <= 0.5); "
          f"top-score ADE / CV = {m['top_ade'] / m['cv_ade']:.3f} (< 1); predictor ADE / CV = "
          f"{m['pred_ade'] / m['pred_cv_ade']:.3f} (< 1); {m.get('epochs', '?')} epochs; "
          f"{time.perf_counter() - start:.0f} s (logs and pre-training, 0 if cached)")


if __name__ == "__main__":
    main()
