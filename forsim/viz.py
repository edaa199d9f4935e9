"""Figures: metric bar charts, training curves, the rollout-paradigm picture and episode GIFs.

- ``plot_metric_bars(frame, columns, path)``: one bar chart per metric (a panel each), a bar per table
  row with a result, its 95 % bootstrap interval as error bar (± the std over seeds where a cell has none);
  ``forsim.tables`` and ``forsim.report`` write one per table.
- ``plot_training_curves(run_dir)``: every fine-tuning scalar of a run (``<run>/finetune/scalars/*.csv``,
  torchrl ``CSVLogger``: ``step,value`` lines, no header) -> ``<run>/training_curves.png``.
- ``plot_paradigms(scene, center, planner, predictor, cfg, pairs, path)``: for one real state, every
  branch's virtual rollout (``forsim.rollout.forward.ForwardSimulator``) under each (centre, others)
  paradigm pair, drawn on the Scene's lanes: the centre agent's trajectory per branch (one colour per
  branch, its t=0 candidate dotted), the other agents' virtual trajectories in the branch's colour, the
  boxes at t=0 (AV red, centre agent purple, others blue). The panel title counts the distinct
  candidates the branches follow at the last re-plan and the spread of their end points, so
  ``max_likelihood``'s collapse and ``aligned``'s diversity can be read off as well as seen.
- ``save_episode_gif(cfg, planner, path, seed)``: one greedy evaluation episode rendered by highway-env
  (``rgb_array``, headless through ``SDL_VIDEODRIVER=dummy``) at every 10 Hz frame, written with PIL.

Commands::

    python -m forsim.viz paradigms [--state S --agent A] [--scenario NAME] [--out F.png] [hydra overrides]
    python -m forsim.viz gif [--run RUN_DIR] [--seed N | --scenario NAME] [--out F.gif] [hydra overrides]

Under ``env=mix``, ``--scenario roundabout`` draws a state of the roundabout's logged episodes (``--state``
then indexes those) and plays the first evaluation episode whose seed draws the roundabout.
    python -m forsim.viz curves RUN_DIR

``paradigms`` takes a real state from the driving logs (``forsim.demos``) and the cached pre-trained
planner and predictor (``forsim.pretrain.load_or_pretrain``) of the composed config; without
``--state`` it scores a pool of states (background vehicles near the AV with three reference lines)
and draws the one where the two paradigms' end-point spreads differ most, printing the pool's mean
spreads so the picture is read against the average.
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import sys
from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
import torch  # noqa: E402
from matplotlib.patches import Polygon  # noqa: E402
from matplotlib.ticker import MaxNLocator  # noqa: E402

from forsim.cache import atomic_write  # noqa: E402
from forsim.metrics import box_corners, get_metric  # noqa: E402
from forsim.scene import ROLE_AV, AgentFeature  # noqa: E402

log = logging.getLogger("forsim.viz")

COLORS = {"av": "#d62728", "center": "#8e44ad", "cbv": "#8e44ad", "other": "#1f77b4"}
DEFAULT_PAIRS = (("max_likelihood", "stepwise"), ("aligned", "stepwise"))


def _save(fig, path: str | Path, dpi: int = 120) -> Path:
    path = Path(path)
    atomic_write(path, lambda p: fig.savefig(p, format="png", dpi=dpi, bbox_inches="tight"))
    plt.close(fig)
    return path


# --- bar charts ------------------------------------------------------------------------------------


def plot_metric_bars(frame: pd.DataFrame, columns: Sequence[str], path: str | Path, title: str | None = None) -> Path:
    """One panel per metric (``columns``: keys of ``forsim.metrics.REGISTRY``), a horizontal bar per table row
    *with a result* at its mean over seeds. ``frame`` has a row per table row (index: label) and columns
    ``(metric, "mean" | "std" | "n")``, and optionally ``(metric, "low")``, ``(metric, "high")`` (the cell's 95 %
    bootstrap interval, NaN where it has none) and ``(metric, "mark")`` (``"best"`` / ``"second"`` / ``""``: the
    tables' ranking); ``forsim.tables.render.bars_frame`` makes it from a table.

    - Rows without any result (every mean NaN) are not drawn; the footnote names them. A row without a value for
      one metric (undefined there) is marked "n/a" in that panel.
    - The error bar is the 95 % interval where the cell has one (black), else ± the std over seeds (grey, and the
      panel's title says so: S-SW, A-SW and S-WD have no interval).
    - The bar of the tables' best cell (bold in the table) is outlined.
    - The title (``title``, wrapped) sits above the panels' own titles (constrained layout: they never overlap)."""
    import textwrap

    has = frame[[(key, "mean") for key in columns]].apply(pd.to_numeric, errors="coerce").notna().any(axis=1)
    shown, hidden = frame[has.to_numpy()], [str(label) for label in frame.index[~has.to_numpy()]]
    labels = [str(label) for label in shown.index]
    ncols = len(columns) if len(columns) <= 4 else 4 if len(columns) > 9 else 3
    nrows = math.ceil(len(columns) / ncols)
    width = 3.3 * ncols + 0.09 * max((len(x) for x in labels), default=10)
    fig, axes = plt.subplots(nrows, ncols, figsize=(width, (0.3 * max(len(labels), 1) + 1.1) * nrows + 1.0),
                             squeeze=False, sharey=True, layout="constrained")
    y = np.arange(len(labels))

    def column(key: str, stat: str, fill=math.nan) -> np.ndarray:
        if (key, stat) not in shown.columns:
            return np.full(len(shown), fill, dtype=object if isinstance(fill, str) else float)
        values = shown[(key, stat)]
        return values.fillna("").to_numpy(dtype=object) if isinstance(fill, str) else values.to_numpy(dtype=float)

    for ax, key in zip(axes.flat, columns, strict=False):
        metric = get_metric(key)
        mean, std = column(key, "mean"), column(key, "std")
        low, high, mark = column(key, "low"), column(key, "high"), column(key, "mark", "")
        ok = np.isfinite(mean)
        interval = ok & np.isfinite(low) & np.isfinite(high)
        spread = ok & ~interval & np.isfinite(std)
        colors = np.array(["#b99ad0" if "ForSim" in lab or "Aligned" in lab or "Stepwise" in lab else "#c5cacd"
                           for lab in labels], dtype=object)
        edges = np.array(["black" if m == "best" else "none" for m in mark], dtype=object)
        ax.barh(y[ok], mean[ok], color=list(colors[ok]), edgecolor=list(edges[ok]), linewidth=1.4)
        if interval.any():
            xerr = [mean[interval] - low[interval], high[interval] - mean[interval]]
            ax.errorbar(mean[interval], y[interval], xerr=xerr, fmt="none", ecolor="black", elinewidth=1.5,
                        capsize=3.5, capthick=1.5)
        if spread.any():
            ax.errorbar(mean[spread], y[spread], xerr=std[spread], fmt="none", ecolor="#666666", elinewidth=1.3,
                        capsize=3, capthick=1.3)
        for k in np.flatnonzero(~ok):
            ax.text(0, y[k], " n/a", va="center", ha="left", color="#555555", fontsize=7)
        ax.axvline(0, color="#444444", linewidth=0.6)
        ax.set_yticks(y, labels, fontsize=8)
        ax.set_ylim(len(labels) - 0.5, -0.5)  # first row on top
        unit = f" [{metric.unit}]" if metric.unit else ""
        ax.set_title(f"{key}{unit} {metric.arrow}" + (" (± std)" if spread.any() and not interval.any() else ""),
                     fontsize=10)
        ax.grid(axis="x", alpha=0.3)
        ax.tick_params(axis="x", labelsize=8)
    for ax in list(axes.flat)[len(columns):]:
        ax.axis("off")
    notes = ["bar: mean over seeds; black error bar: 95 % bootstrap interval over the evaluation episodes; grey: "
             "± std over seeds (no interval); outlined: the table's best"]
    if hidden:
        notes.append("not drawn (no result): " + ", ".join(hidden))
    fig.supxlabel("\n".join(line for note in notes for line in textwrap.wrap(note, width=int(width * 16),
                                                                           break_on_hyphens=False)),
                  fontsize=8, color="#333333")
    if title:
        fig.suptitle("\n".join(textwrap.wrap(title, width=int(width * 11))), fontsize=11)
    return _save(fig, path)


# --- training curves -------------------------------------------------------------------------------


def scalar_files(run_dir: str | Path) -> list[Path]:
    """The fine-tuning scalar CSVs of a run (``<run>/finetune/scalars/**.csv``), sorted."""
    folder = Path(run_dir) / "finetune" / "scalars"
    return sorted(folder.rglob("*.csv")) if folder.is_dir() else []


def read_scalar(path: str | Path) -> pd.DataFrame:
    """A torchrl CSVLogger file (``step,value`` lines without header) as a DataFrame; empty if unreadable."""
    try:
        df = pd.read_csv(path, header=None, names=["step", "value"])
    except (pd.errors.EmptyDataError, pd.errors.ParserError):
        return pd.DataFrame(columns=["step", "value"])
    return df.apply(pd.to_numeric, errors="coerce").dropna()


# The training curves' panels, grouped by what they tell: (group, [(scalar name pattern, unit)]). A scalar
# takes the first pattern it matches (fnmatch on its name below finetune/scalars, without .csv); scalars
# that match none go to "other".
CURVE_GROUPS: tuple[tuple[str, tuple[tuple[str, str], ...]], ...] = (
    ("objective", (("loss_*", "loss"), ("return_mean", "return"), ("return_group_std", "return"),
                   ("return_std", "return"), ("advantage_std", ""), ("baseline", "return"), ("log_prob", "nats"),
                   ("sft_cross_entropy", "nats"), ("accuracy", "fraction"), ("labelled_fraction", "fraction"),
                   ("explained_variance", ""))),
    ("how far the policy moved", (("probe/kl_to_il", "nats"), ("probe/greedy_changed", "fraction"),
                                  ("probe/entropy", "nats"), ("kl_old", "nats"), ("kl_ref", "nats"),
                                  ("kl_approx", "nats"), ("clip_fraction", "fraction"),
                                  ("dual_clip_fraction", "fraction"), ("ratio_*", "pi / pi_old"),
                                  ("max_ratio", "pi / pi_old"), ("mean_ratio", "pi / pi_old"), ("ESS", ""),
                                  ("entropy", "nats"), ("grad_norm", ""))),
    ("closed-loop outcomes", (("closed_loop/reward_*", "reward / step"), ("closed_loop/collisions", "count"),
                              ("closed_loop/offroad", "steps"), ("closed_loop/episodes", "count"))),
    ("the virtual world's fidelity", (("fidelity/recall", "fraction"), ("fidelity/precision", "fraction"),
                                       ("fidelity/cbv_ade", "m"), ("fidelity/real_collisions", "count"),
                                       ("fidelity/rows", "rows"))),
    ("the predictor", (("predictor/*", "loss"),)),
    ("data and time", (("rows", "rows"), ("optimizer_steps", "steps"), ("time/steps_per_s", "steps / s"),
                       ("time/*", "s"))),
)


def curve_groups(names: Sequence[str]) -> list[tuple[str, list[tuple[str, str]]]]:
    """``names`` (scalar names) sorted into ``CURVE_GROUPS``: ``[(group, [(name, unit), ...]), ...]`` in the
    registry's order, empty groups left out, unmatched names in a last "other" group."""
    from fnmatch import fnmatchcase

    groups: dict[str, list[tuple[int, str, str]]] = {}
    for name in names:
        for g, (group, patterns) in enumerate(CURVE_GROUPS):
            hit = next(((i, unit) for i, (pat, unit) in enumerate(patterns) if fnmatchcase(name, pat)), None)
            if hit is not None:
                groups.setdefault(group, []).append((g * 100 + hit[0], name, hit[1]))
                break
        else:
            groups.setdefault("other", []).append((10_000, name, ""))
    order = [g for g, _ in CURVE_GROUPS] + ["other"]
    return [(g, [(n, u) for _, n, u in sorted(groups[g])]) for g in order if g in groups]


def plot_training_curves(run_dir: str | Path, path: str | Path | None = None, ncols: int = 5) -> Path:
    """The run's fine-tuning scalars against iteration -> ``<run>/training_curves.png``: one block of
    panels per group of :data:`CURVE_GROUPS` (the objective; how far the policy moved; closed-loop
    outcomes; the virtual world's fidelity; the predictor; data and time), each panel titled with its unit."""
    run_dir = Path(run_dir)
    root = run_dir / "finetune" / "scalars"
    files = {f.relative_to(root).with_suffix("").as_posix(): f for f in scalar_files(run_dir)}
    groups = curve_groups(list(files))
    path = Path(path) if path is not None else run_dir / "training_curves.png"
    rows = [(group, entries[i:i + ncols]) for group, entries in groups for i in range(0, len(entries), ncols)]
    fig, axes = plt.subplots(max(1, len(rows)), ncols, figsize=(3.2 * ncols, 2.5 * max(1, len(rows))), squeeze=False)
    for r, (group, entries) in enumerate(rows):
        for c, ax in enumerate(axes[r]):
            if c >= len(entries):
                ax.axis("off")
                continue
            name, unit = entries[c]
            df = read_scalar(files[name])
            if len(df):
                ax.plot(df.step, df.value, marker="o" if len(df) < 30 else None, ms=3, lw=1.2)
            else:
                ax.text(0.5, 0.5, "no data", transform=ax.transAxes, ha="center", va="center")
            ax.set_title(f"{name} [{unit}]" if unit else name, fontsize=9)
            if c == 0:
                ax.set_ylabel(group, fontsize=9, fontweight="bold")
            ax.set_xlabel("iteration", fontsize=8)
            ax.xaxis.set_major_locator(MaxNLocator(integer=True))
            ax.tick_params(labelsize=7)
            ax.grid(alpha=0.3)
    if not rows:
        axes[0, 0].text(0.5, 0.5, "no fine-tuning scalars", transform=axes[0, 0].transAxes, ha="center")
        for ax in axes.flat:
            ax.axis("off")
    fig.suptitle(f"fine-tuning: {run_dir.name}", fontsize=10)
    fig.tight_layout(rect=(0, 0, 1, 0.985))
    return _save(fig, path)


# --- the paradigm picture --------------------------------------------------------------------------


def _group_cfg(cfg, group: str, name: str):
    """``cfg.<group>`` if it is ``name``, else that choice of the group as Hydra composes it (an unknown
    choice fails with Hydra's list of the valid ones)."""
    from forsim.config import compose

    current = cfg.get(group)
    if current is not None and current.get("name") == name:
        return current
    return compose([f"{group}={name}"])[group]


def make_simulator(cfg, planner, predictor, center_name: str, others_name: str):
    """A ``ForwardSimulator`` for one paradigm pair, the rest (reward, collision check, model, dt, horizon) from
    ``cfg``."""
    from hydra.utils import instantiate

    from forsim.rollout.forward import ForwardSimulator

    dt = float(cfg.env.dt)
    collision = instantiate(cfg.collision) if cfg.get("collision") is not None else None
    return ForwardSimulator(instantiate(_group_cfg(cfg, "rollout", center_name)),
                            instantiate(_group_cfg(cfg, "others", others_name)), planner, predictor,
                            instantiate(cfg.reward), cfg.model, dt=dt, horizon_s=int(cfg.model.horizon) * dt,
                            collision=collision)


def end_spread(center_states: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """``[*S]``: mean pairwise distance [m] between the end points of the valid branches
    (``center_states [*S, G, T, F]``, ``valid [*S, G]``); 0 with fewer than two."""
    end = center_states[..., -1, :2]
    d = torch.linalg.vector_norm(end.unsqueeze(-2) - end.unsqueeze(-3), dim=-1)
    pair = valid.unsqueeze(-1) & valid.unsqueeze(-2)
    n = pair.sum((-1, -2)) - valid.sum(-1)
    return torch.where(n > 0, (d * pair).sum((-1, -2)) / n.clamp_min(1), torch.zeros_like(n, dtype=d.dtype))


def simulate_pairs(scene, center: torch.Tensor, planner, predictor, cfg, pairs: Sequence[tuple[str, str]]):
    """Plan once at the real states (``scene [B]``, ``center [B]``), then forward-simulate every candidate
    under each paradigm pair. Returns ``(candidates [B, G, T, 6], valid [B, G], {pair: TensorDict [B, G]})``."""
    sims = {pair: make_simulator(cfg, planner, predictor, *pair) for pair in pairs}
    first = next(iter(sims.values()))
    candidates, _, valid = first.plan(scene, center)
    outs = {pair: sim(scene, center, candidates, valid) for pair, sim in sims.items()}
    return candidates, valid, outs


def _lane_polylines(scene, xlim) -> list[tuple[np.ndarray, float]]:
    """The valid lanes of an unbatched Scene inside ``xlim`` (with 20 m margin): ``(points [P, 2], width)``."""
    lanes = []
    for k in np.flatnonzero(scene.lane_valid.numpy()):
        pts = scene.lanes[k][scene.lane_point_valid[k]].numpy().astype(np.float64)
        if len(pts) < 2:
            continue
        if len(pts) == 2:  # a straight lane: sample it so that clipping to the view keeps it
            pts = np.linspace(pts[0], pts[1], 400)
        keep = (pts[:, 0] >= xlim[0] - 20) & (pts[:, 0] <= xlim[1] + 20)
        if keep.sum() >= 2:
            lanes.append((pts[keep], float(scene.lane_width[k])))
    return lanes


def _lane_edges(pts: np.ndarray, width: float) -> tuple[np.ndarray, np.ndarray]:
    tangent = np.gradient(pts, axis=0)
    tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-9)
    normal = np.stack([-tangent[:, 1], tangent[:, 0]], 1)
    return pts + 0.5 * width * normal, pts - 0.5 * width * normal


def _draw_lanes(ax, lanes) -> None:
    """Road area (grey), lane edges and dashed centre lines."""
    for pts, width in lanes:
        left, right = _lane_edges(pts, width)
        ax.add_patch(Polygon(np.concatenate([left, right[::-1]]), closed=True, facecolor="#ececec",
                             edgecolor="#b0b0b0", lw=0.6, zorder=0))
        ax.plot(pts[:, 0], pts[:, 1], ls=(0, (6, 6)), color="#9a9a9a", lw=0.6, zorder=1)


def _draw_box(ax, row: np.ndarray, color: str, z: int = 5, alpha: float = 1.0) -> None:
    box = row[[AgentFeature.X, AgentFeature.Y, AgentFeature.YAW, AgentFeature.LENGTH, AgentFeature.WIDTH]]
    ax.add_patch(Polygon(box_corners(box.astype(np.float64)), closed=True, facecolor=color, edgecolor="black",
                         lw=0.6, alpha=alpha, zorder=z))


def _view(scene, center: int, outs: Sequence, valid: np.ndarray, margin: float = 6.0):
    """x and y limits: the centre agent, the AV and every valid branch's centre trajectory along x; the
    lanes there, plus the trajectories up to ``margin`` metres beyond them, across."""
    cur = scene.current.numpy()
    av = int(np.flatnonzero(scene.role.numpy() == ROLE_AV)[0]) if (scene.role == ROLE_AV).any() else center
    pts = [cur[[center, av], :2]] + [o["center_states"].numpy()[valid][..., :2].reshape(-1, 2) for o in outs]
    pts = np.concatenate(pts)
    xlim = (float(pts[:, 0].min()) - 12.0, float(pts[:, 0].max()) + 12.0)
    road = []
    for lane, width in _lane_polylines(scene, xlim):
        inside = (lane[:, 0] >= xlim[0]) & (lane[:, 0] <= xlim[1])
        road += [lane[inside, 1].min() - width / 2, lane[inside, 1].max() + width / 2] if inside.any() else []
    lo, hi = (min(road), max(road)) if road else (float(pts[:, 1].min()), float(pts[:, 1].max()))
    lo = max(min(lo, float(pts[:, 1].min())), lo - margin)
    hi = min(max(hi, float(pts[:, 1].max())), hi + margin)
    return xlim, (lo - 1.0, hi + 1.0)


def _draw_panel(ax, scene, center: int, candidates, valid, out, title: str, xlim, ylim) -> None:
    cur = scene.current.numpy()
    present = scene.current_valid.numpy()
    cs = out["center_states"].numpy()  # [G, T, F]
    agents = out["agents"].numpy()  # [G, N, T, F]
    avalid = out["agent_valid"].numpy()  # [G, N]
    collision = out["collision"].numpy()  # [G, T]
    ok = valid.numpy()
    G = cs.shape[0]
    cmap = plt.get_cmap("tab20" if G > 10 else "tab10")
    _draw_lanes(ax, _lane_polylines(scene, xlim))
    for g in np.flatnonzero(ok):
        color = cmap(g % cmap.N)
        for n in np.flatnonzero(avalid[g]):
            tr = agents[g, n]
            if tr[:, 0].max() >= xlim[0] and tr[:, 0].min() <= xlim[1]:
                ax.plot(tr[:, 0], tr[:, 1], color=color, lw=0.7, alpha=0.4, zorder=2)
        ref = candidates[g].numpy()
        ax.plot(ref[:, 0], ref[:, 1], color=color, lw=0.9, ls=":", zorder=3)
        ax.plot(cs[g, :, 0], cs[g, :, 1], color=color, lw=2.0, zorder=4)
        ax.plot(cs[g, -1, 0], cs[g, -1, 1], "o", color=color, ms=4, zorder=4)
        hit = np.flatnonzero(collision[g])
        if len(hit):
            ax.plot(cs[g, hit[0], 0], cs[g, hit[0], 1], "x", color="black", ms=7, mew=2, zorder=8)
    role = scene.role.numpy()
    for n in np.flatnonzero(present):
        if xlim[0] - 5 <= cur[n, AgentFeature.X] <= xlim[1] + 5:
            color = COLORS["center"] if n == center else COLORS["av"] if role[n] == ROLE_AV else COLORS["other"]
            _draw_box(ax, cur[n], color, z=7 if n == center else 5)
    ax.set_xlim(*xlim)
    ax.set_ylim(ylim[1], ylim[0])  # y grows downwards, as on highway-env's screen
    ax.set_title(title, fontsize=9, loc="left")
    ax.tick_params(labelsize=7)


def plot_paradigms(scene, center: int, planner, predictor, cfg,
                   pairs: Sequence[tuple[str, str]] = DEFAULT_PAIRS, path: str | Path = "paradigms.png",
                   yscale: float = 1.0, note: str | None = None) -> Path:
    """For one real state (unbatched ``Scene``) and centre agent index ``center``: every candidate's
    virtual rollout under each (centre paradigm, others paradigm) pair, one panel per pair, same view
    (see the module docstring). ``yscale`` stretches the lateral axis so lane changes stay visible."""
    scene_b = scene.unsqueeze(0) if len(scene.batch_size) == 0 else scene
    one = scene_b[0]
    c = torch.tensor([int(center)])
    candidates, valid, outs = simulate_pairs(scene_b, c, planner, predictor, cfg, pairs)
    ok = valid[0]
    xlim, ylim = _view(one, int(center), [outs[p][0] for p in pairs], ok.numpy())
    width = 13.0
    height = max(1.2, width * yscale * (ylim[1] - ylim[0]) / (xlim[1] - xlim[0]))
    fig, axes = plt.subplots(len(pairs), 1, figsize=(width, (height + 0.75) * len(pairs) + 0.9), squeeze=False)
    for ax, pair in zip(axes[:, 0], pairs, strict=True):
        out = outs[pair][0]
        last = out["chosen"][:, -1][ok]
        spread = float(end_spread(out["center_states"], ok))
        crashed = int((out["collision"].any(-1) & ok).sum())
        title = (f"centre: {pair[0]}, others: {pair[1]}: the {int(ok.sum())} branches follow "
                 f"{len(torch.unique(last))} distinct candidate(s) after the last re-plan; end points "
                 f"{spread:.1f} m apart on average; {crashed} collide")
        _draw_panel(ax, one, int(center), candidates[0], ok, out, title, xlim, ylim)
        ax.set_aspect(yscale)
        ax.set_ylabel("y [m]" if yscale == 1 else f"y [m] (x{yscale:g})", fontsize=8)
    axes[-1, 0].set_xlabel("x [m]", fontsize=8)
    head = (f"one real state (t = {float(one.time):.1f} s): each of the {len(ok)} candidates of the purple vehicle "
            f"simulated {int(cfg.model.horizon) * float(cfg.env.dt):g} s in its own virtual world")
    fig.suptitle(head + (f"\n{note}" if note else ""), fontsize=9)
    fig.text(0.01, 0.003, "thick: centre agent per branch (one colour per branch), dotted: its t=0 candidate, thin: "
             "the other agents in that branch; boxes at t=0: red AV, purple centre agent, blue others; x: first "
             "collision", fontsize=7)
    fig.tight_layout(rect=(0, 0.02, 1, 1))
    return _save(fig, path, dpi=130)


def pick_states(logs, cfg, planner, radius: float = 40.0, pool: int = 12) -> tuple[torch.Tensor, torch.Tensor]:
    """Up to ``pool`` (state, agent) pairs from the driving logs: a background vehicle within ``radius``
    of the AV with all ``n_ref`` reference lines valid, spread over the logs. Returns ``state [P]``,
    ``agent [P]`` indices."""
    from forsim.features import featurize

    scene = logs["scene"]
    cur = scene.agents[:, :, -1]
    near = torch.linalg.vector_norm(cur[..., :2] - cur[:, :1, :2], dim=-1) <= radius
    ok = scene.agent_valid[:, :, -1] & near & (scene.role == 2)
    s_idx, a_idx = ok.nonzero(as_tuple=True)
    if len(s_idx) == 0:
        raise RuntimeError("no background vehicle near the AV in the driving logs")
    step = max(1, len(s_idx) // (4 * pool))
    s_idx, a_idx = s_idx[::step], a_idx[::step]
    with torch.no_grad():
        feats = featurize(scene[s_idx], a_idx, cfg.model)
        refs = planner(feats)["valid"].any(-1).sum(-1)  # [P] valid reference lines
    full = refs == int(cfg.model.n_ref)
    if full.any():
        s_idx, a_idx = s_idx[full], a_idx[full]
    pick = torch.linspace(0, len(s_idx) - 1, min(pool, len(s_idx))).round().long()
    return s_idx[pick], a_idx[pick]


def scenario_logs(logs, cfg, scenario: str):
    """The driving-log steps of ``scenario``'s episodes: under ``env=mix`` those whose seed draws it
    (``forsim.envs.mix.scenario_of``); otherwise all of them, if it is the env's own scenario."""
    from forsim.envs.mix import is_mix, scenario_of, weights_of

    if not is_mix(cfg.env):
        if scenario != cfg.env.name:
            raise ValueError(f"--scenario {scenario}: env={cfg.env.name} has no other scenario (use env=mix)")
        return logs
    probabilities = weights_of(cfg.env)
    if scenario not in probabilities:
        raise ValueError(f"--scenario {scenario}: not drawn by env=mix (its scenarios: {', '.join(probabilities)})")
    keep = torch.tensor([scenario_of(int(s), probabilities) == scenario for s in logs["seed"].tolist()])
    return logs[keep]


def first_seed_of(cfg, scenario: str, search: int = 1000) -> int:
    """The first evaluation seed of ``cfg.seed`` whose episode plays ``scenario`` (under ``env=mix``)."""
    from forsim.demos import episode_seeds
    from forsim.envs.mix import is_mix, scenario_of, weights_of

    seeds = episode_seeds("eval", int(cfg.seed), search)
    if not is_mix(cfg.env):
        if scenario != cfg.env.name:
            raise ValueError(f"--scenario {scenario}: env={cfg.env.name} has no other scenario (use env=mix)")
        return seeds[0]
    probabilities = weights_of(cfg.env)
    found = [s for s in seeds if scenario_of(s, probabilities) == scenario]
    if not found:
        raise ValueError(f"--scenario {scenario}: no evaluation seed of env=mix draws it ({', '.join(probabilities)})")
    return found[0]


def paradigms_command(cfg, out: str | Path, state: int | None = None, agent: int | None = None,
                      pairs: Sequence[tuple[str, str]] = DEFAULT_PAIRS, pool: int = 12,
                      scenario: str | None = None) -> Path:
    """The ``paradigms`` command: pick a real state (or take ``state``/``agent``; with ``scenario``, among
    that scenario's steps of the logs), draw ``plot_paradigms``."""
    from forsim.demos import load_or_build_demos
    from forsim.pretrain import load_or_pretrain

    logs = load_or_build_demos(cfg)
    pre = load_or_pretrain(cfg, logs)
    if scenario is not None:
        logs = scenario_logs(logs, cfg, scenario)
    note = None
    if state is None:
        s_idx, a_idx = pick_states(logs, cfg, pre.planner, pool=pool)
        _, valid, outs = simulate_pairs(logs["scene"][s_idx], a_idx, pre.planner, pre.predictor, cfg, pairs)
        spreads = {p: end_spread(o["center_states"], valid) for p, o in outs.items()}
        means = ", ".join(f"{p[0]}+{p[1]} {float(s.mean()):.1f} m" for p, s in spreads.items())
        if len(pairs) >= 2:
            gap = spreads[tuple(pairs[-1])] - spreads[tuple(pairs[0])]
            best = int(gap.argmax())
        else:
            best = 0
        state, agent = int(s_idx[best]), int(a_idx[best])
        note = (f"drawn: the state of {len(s_idx)} sampled from the driving logs where the end-point spreads differ "
                f"most; mean spread over all {len(s_idx)}: {means}")
        log.info("%s", note)
    elif agent is None:
        raise ValueError("--state needs --agent (the row of the centre vehicle in that Scene)")
    log.info("drawing driving-log state %d, agent %d", state, agent)
    return plot_paradigms(logs["scene"][state], int(agent), pre.planner, pre.predictor, cfg, pairs, out, note=note)


# --- episode GIF ----------------------------------------------------------------------------------


CBV_RGB, AV_RGB = (142, 68, 173), (214, 39, 40)


# The GIF's frame (pixels) and scale (pixels per metre) per scenario: a strip along straight roads, a square
# around a junction (the roundabout's ring with its entries, the intersection's four approaches).
GIF_VIEWS = {"highway": ((900, 220), 5.5), "merge": ((900, 220), 5.5), "roundabout": ((560, 560), 4.0),
             "intersection": ((560, 560), 4.0)}


def save_episode_gif(cfg, planner, path: str | Path, seed: int, duration: float | None = None,
                     every: int = 1, size: tuple[int, int] | None = None, scaling: float | None = None) -> Path:
    """Render one greedy evaluation episode (AV rule-based, CBVs driven by ``planner``) on highway-env
    seed ``seed`` and write it as a GIF: every ``every``-th 10 Hz frame, AV red, CBVs purple, other
    vehicles highway-env's colours, the scenario named (under ``env=mix``, the one the seed draws).
    ``duration`` [s] defaults to ``cfg.budget.eval.duration``; ``size`` (pixels) and ``scaling`` (pixels
    per metre) to the scenario's ``GIF_VIEWS``."""
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    os.environ.setdefault("SDL_AUDIODRIVER", "dummy")
    from PIL import Image, ImageDraw
    from torchrl.envs.utils import step_mdp

    from forsim.envs.batched import make_batched_env
    from forsim.policy import TrafficPolicy

    duration = float(cfg.budget.eval.duration if duration is None else duration)
    env = make_batched_env(cfg, batch=1, world="highway_env", duration=duration)  # highway-env's World renders
    policy = TrafficPolicy(planner.eval(), cfg.model, mode="greedy")
    td = env.start([0], [int(seed)])
    world = env.world.worlds[0]
    world = getattr(world, "current", world)  # under env=mix: the scenario's own World
    hw = world.env
    view = GIF_VIEWS.get(world.scenario, GIF_VIEWS["highway"])
    size, scaling = size or view[0], scaling or view[1]
    # rgb_array rendering switched on after creation: highway-env reads render_mode at render() time
    # and already renders offscreen for any mode but "human".
    hw.render_mode = "rgb_array"
    hw.config.update(screen_width=int(size[0]), screen_height=int(size[1]), scaling=float(scaling))
    from highway_env.envs.common.graphics import EnvViewer

    hw.viewer = EnvViewer(hw)
    hw.viewer.enabled = True  # highway-env disables drawing under SDL's dummy driver; offscreen it works
    frames: list = []
    count = [0]

    def render() -> None:
        if count[0] % every == 0:
            cbvs = {int(v) for v in env.selector.slots[0].tolist() if v >= 0}
            for v in hw.road.vehicles:
                vid = getattr(v, "forsim_id", None)
                v.color = AV_RGB if vid == 0 else CBV_RGB if vid in cbvs else None
            image = Image.fromarray(np.asarray(hw.render()).copy())
            ImageDraw.Draw(image).text((6, 4), f"{world.scenario}   t = {world.time:4.1f} s   AV red, CBVs purple",
                                       fill=(255, 255, 255))
            frames.append(image)
        count[0] += 1

    step_frame = world.step_frame

    def step_and_render(overrides=None) -> None:
        step_frame(overrides)
        render()

    world.step_frame = step_and_render  # this instance only: every simulated frame is drawn
    with torch.no_grad():
        render()
        while True:
            td = env.step(policy(td))
            if bool(td["next", "done"].any()):  # the episode's end: no reset, which would draw the next one
                break
            td = step_mdp(td)
    hw.close()
    images = frames
    ms = int(round(1000 * float(cfg.env.dt) * every))
    path = Path(path)
    atomic_write(path, lambda p: images[0].save(p, format="GIF", save_all=True, append_images=images[1:],
                                                duration=ms, loop=0))
    log.info("episode gif: %d frames of highway-env seed %d -> %s", len(images), seed, path)
    return path


# --- command line ----------------------------------------------------------------------------------


def _compose(overrides: Sequence[str], run: str | None = None):
    """The config of ``run`` (its recorded overrides composed again, plus ``overrides``), or the default
    run's with ``overrides``."""
    from forsim.config import compose, run_overrides

    return compose([*(run_overrides(run) if run is not None else []), *overrides])


def _planner_of_run(cfg, run: str | None):
    from forsim.pretrain import load_or_pretrain

    pre = load_or_pretrain(cfg)
    planner = pre.planner
    if run is not None and (Path(run) / "finetune.pt").exists():
        ckpt = torch.load(Path(run) / "finetune.pt", weights_only=False, map_location="cpu")
        planner.load_state_dict(ckpt["planner"])
        log.info("planner: fine-tuned weights of %s", run)
    return planner


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m forsim.viz", description="forsim figures")
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("paradigms", help="every branch's virtual rollout under two paradigm pairs")
    p.add_argument("--state", type=int, default=None, help="index of the driving-log state")
    p.add_argument("--agent", type=int, default=None, help="row of the centre vehicle in that Scene")
    p.add_argument("--pairs", default="max_likelihood+stepwise,aligned+stepwise",
                   help="comma-separated centre+others paradigm pairs")
    p.add_argument("--pool", type=int, default=12, help="states scored when --state is not given")
    p.add_argument("--scenario", default=None, help="under env=mix: a state of this scenario (e.g. roundabout)")
    p.add_argument("--out", default="paradigms.png")
    p.add_argument("overrides", nargs="*", help="hydra overrides of forsim's config (budget=..., cache_dir=...)")
    g = sub.add_parser("gif", help="an evaluation episode as a GIF")
    g.add_argument("--run", default=None, help="run folder: its config and fine-tuned planner")
    g.add_argument("--seed", type=int, default=None, help="highway-env seed (default: the first evaluation seed)")
    g.add_argument("--scenario", default=None, help="under env=mix: the first evaluation seed of this scenario")
    g.add_argument("--duration", type=float, default=None)
    g.add_argument("--every", type=int, default=1, help="keep every n-th 10 Hz frame")
    g.add_argument("--out", default=None, help="the GIF (default: episode.gif in the --run folder, else here)")
    g.add_argument("overrides", nargs="*")
    c = sub.add_parser("curves", help="a run's fine-tuning scalars")
    c.add_argument("run")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    torch.set_num_threads(max(1, min(4, torch.get_num_threads())))
    if args.command == "paradigms":
        cfg = _compose(args.overrides)
        pairs = [tuple(x.split("+")) for x in args.pairs.split(",")]
        path = paradigms_command(cfg, args.out, args.state, args.agent, pairs, args.pool, args.scenario)
    elif args.command == "gif":
        from forsim.demos import episode_seeds

        if args.run is not None and not (Path(args.run) / ".hydra" / "overrides.yaml").is_file():
            what = ("no such folder" if not Path(args.run).is_dir()
                    else "not a forsim run folder (no .hydra/overrides.yaml)")
            g.error(f"--run {args.run}: {what}")
        cfg = _compose(args.overrides, args.run)
        seed = args.seed if args.seed is not None else episode_seeds("eval", int(cfg.seed), 1)[0]
        if args.scenario is not None and args.seed is None:
            seed = first_seed_of(cfg, args.scenario)
        out = args.out or (Path(args.run) / "episode.gif" if args.run is not None else "episode.gif")
        path = save_episode_gif(cfg, _planner_of_run(cfg, args.run), out, seed, args.duration, args.every)
    else:
        path = plot_training_curves(args.run)
    print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
