"""``python -m forsim.bench fidelity [--states N] [--pairs ...] [overrides]``: how faithful is each virtual world?

The measures of :mod:`forsim.fidelity` for every (rollout x others) pair on the cached pre-trained model of the
config the overrides compose (``budget=small`` by default, the main job's; built and cached if missing, as the
main job would): Stage A on ``--episodes`` closed-loop episodes of the probe range, Stage B on about ``--states``
of their states (``world=torch``; on ``world=highway_env`` only Stage A runs: highway-env's ``World`` cannot be
copied cheaply).

Printed: one table per stage, one row per pair, every figure with its 95 % bootstrap interval over the units (Stage
A: (state, CBV) rows; Stage B: states); then the answers: which pair is most faithful to Q^pi (the highest rho,
and its paired difference to the next), and ForSim's pair minus RIFT's on the headline measures, with paired
intervals. On ``env=mix``, the same again for each scenario's units alone (the same states and models). Written to
``--out``: ``fidelity.csv`` (every measure of every pair; ``scenario`` ``all`` over every unit, else one scenario's),
``fidelity_differences.csv`` (ForSim - RIFT, best - next; the same ``scenario`` column), ``fidelity.png`` (rho,
recall and sign agreement per pair, with interval bars), ``fidelity_scenarios.png`` (the same per scenario, on
``env=mix``) and ``config.yaml`` (the composed config the bench measured on: env, world, budget, periods, seed).
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

from forsim.bench.common import set_threads
from forsim.config import compose

HELP = "fidelity of every virtual world: the executed candidate vs the real future (A), candidates vs real Q^pi (B)"

TABLE_A = ("cbv_ade", "cbv_fde", "recall", "precision", "recall_0_1s",
           "recall_1_2s", "recall_2_4s", "return_mae")
TABLE_OTHERS = ("others_ade_1s", "others_ade_2s", "others_ade", "others_cv_ade_1s", "others_cv_ade_2s",
                "others_cv_ade")
TABLE_B = ("rho", "rho_real_aligned", "rho_real_tracking", "recall", "precision", "sign_agreement")
HEADLINE = (("B", "rho"), ("B", "sign_agreement"), ("B", "recall"), ("B", "precision"), ("A", "cbv_ade"),
            ("A", "recall"), ("A", "precision"), ("A", "others_ade"))
FIGURE = (("B", "rho", "Spearman rho with real Q^pi"), ("B", "recall", "collision recall (candidates)"),
          ("B", "sign_agreement", "advantage sign agreement"), ("A", "recall", "collision recall (executed)"))


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("overrides", nargs="*", help="config overrides (budget=small env=highway seed=0 ...); a key of "
                   "rollout or others (others.held=acceleration) holds for every pair")
    p.add_argument("--states", type=int, default=128, help="Stage B: real states, every candidate of each copied "
                   "(0: Stage A only)")
    p.add_argument("--episodes", type=int, default=64, help="Stage A: closed-loop episodes (probe-range seeds)")
    p.add_argument("--steps", type=int, default=None,
                   help="decision steps per episode (default: budget.probe.duration / env.decision_period)")
    p.add_argument("--pairs", default="all", help="comma-separated rollout+others pairs (e.g. "
                   "trajectory_tracking+constant_action,aligned+stepwise), or all")
    p.add_argument("--out", default=None, help="folder of the CSVs and the figure (default outputs/fidelity/...)")
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")


def pair_labels() -> dict[str, tuple[str, str]]:
    """``rollout+others`` -> (rollout, others): every pair of the ``rollout`` and ``others`` config groups (15 today),
    RIFT's and ForSim's first."""
    from forsim.config import group_choices
    from forsim.rows import FORSIM_SIM, RIFT_SIM

    every = [(c, o) for c in group_choices("rollout") for o in group_choices("others")]
    pairs = [RIFT_SIM, FORSIM_SIM] + [p for p in every if p not in (RIFT_SIM, FORSIM_SIM)]
    return {f"{c}+{o}": (c, o) for c, o in pairs}


def _label(pair: str) -> str:
    from forsim.rows import FORSIM_SIM, RIFT_SIM

    tag = {"+".join(RIFT_SIM): " (RIFT)", "+".join(FORSIM_SIM): " (ForSim)"}.get(pair, "")
    return pair + tag


def _cell(value: float, low: float, high: float, digits: int = 2) -> str:
    if not math.isfinite(value):
        return "n/a"
    if not (math.isfinite(low) and math.isfinite(high)):
        return f"{value:.{digits}f}"
    return f"{value:.{digits}f} [{low:.{digits}f}, {high:.{digits}f}]"


def print_table(summary, stage: str, measures, title: str = "") -> None:
    import pandas as pd

    rows = summary[summary.stage == stage]
    if rows.empty:
        return
    table = {}
    for pair, part in rows.groupby("pair", sort=False):
        by = part.set_index("measure")
        table[_label(pair)] = {m: _cell(*by.loc[m, ["value", "low", "high"]]) for m in measures if m in by.index}
    frame = pd.DataFrame.from_dict(table, orient="index")
    units = int(rows.units.iloc[0])
    print(f"\nStage {stage}{title} ({units} {'(state, CBV) rows' if stage == 'A' else 'states'}; "
          "95 % bootstrap intervals):")
    print(frame.to_string())


def differences(result, pairs: dict[str, tuple[str, str]], scenario: str = "all"):
    """ForSim's pair minus RIFT's on the headline measures, and the highest-rho pair minus the next, over the units
    of ``scenario`` (``all``: every unit): a DataFrame, ``scenario`` its first column."""
    import pandas as pd

    from forsim.fidelity import MEASURES, WHOLE, difference, scenario_parts

    table = result.summary if scenario == WHOLE else result.by_scenario().query("scenario == @scenario")
    parts = {stage: scenario_parts(result.parts[stage], scenario) for stage in ("A", "B")}
    out = []
    for a, b, stage, m in comparisons(table, pairs):
        if a not in parts[stage] or b not in parts[stage] or not len(parts[stage][a]):
            continue
        e = difference(parts[stage][a], parts[stage][b], MEASURES[stage][m])
        out.append(dict(scenario=scenario, a=a, b=b, stage=stage, measure=m, value=e.value, low=e.low, high=e.high,
                        excludes_zero=e.has_interval and e.excludes_zero, reason=e.reason))
    return pd.DataFrame(out, columns=["scenario", "a", "b", "stage", "measure", "value", "low", "high",
                                      "excludes_zero", "reason"])


def comparisons(table, pairs) -> list[tuple[str, str, str, str]]:
    """``(a, b, stage, measure)``: ForSim's pair minus RIFT's on each ``HEADLINE`` measure, and the pair of the
    highest rho in ``table`` (a summary) minus the next."""
    from forsim.rows import FORSIM_SIM, RIFT_SIM

    rift, forsim = "+".join(RIFT_SIM), "+".join(FORSIM_SIM)
    out = [(forsim, rift, stage, m) for stage, m in HEADLINE] if rift in pairs and forsim in pairs else []
    rho = table[(table.stage == "B") & (table.measure == "rho")].sort_values("value", ascending=False)
    if len(rho) >= 2 and (rho.pair.iloc[0], rho.pair.iloc[1], "B", "rho") not in out:
        out.append((rho.pair.iloc[0], rho.pair.iloc[1], "B", "rho"))
    return out


def print_differences(diffs) -> None:
    for d in diffs.itertuples():
        star = " *" if d.excludes_zero else ""
        print(f"  {d.stage}/{d.measure}: {_label(d.a)} - {_label(d.b)} = {_cell(d.value, d.low, d.high, 3)}{star}")


def per_scenario_labels(table):
    """``table`` (:meth:`FidelityResult.by_scenario`) with each ``pair`` labelled ``scenario: pair``, for
    :func:`plot`'s one row per (scenario, pair)."""
    return table.assign(pair=table.scenario + ": " + table.pair.map(_label))


def plot(summary, path: Path) -> Path:
    """``FIGURE``'s measures per pair (one panel each, the pairs shared down the left): the value as a dot, its 95 %
    interval as an error bar; a hollow dot has no interval (too few units, e.g. real collisions)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    panels = [(s, m, t) for s, m, t in FIGURE if not summary[(summary.stage == s) & (summary.measure == m)].empty]
    pairs = list(dict.fromkeys(summary.pair))
    fig, axes = plt.subplots(1, max(len(panels), 1), sharey=True, squeeze=False,
                             figsize=(2.6 * max(len(panels), 1) + 3.2, 0.32 * len(pairs) + 1.3))
    y = {p: len(pairs) - 1 - i for i, p in enumerate(pairs)}
    for ax, (stage, measure, title) in zip(axes[0], panels, strict=False):
        rows = summary[(summary.stage == stage) & (summary.measure == measure)]
        for r in rows.itertuples():
            has = np.isfinite(r.low) and np.isfinite(r.high)
            if has:
                ax.errorbar(r.value, y[r.pair], xerr=[[r.value - r.low], [r.high - r.value]], fmt="o", ms=4,
                            color="#1f5fa8", ecolor="#1f5fa8", capsize=2.5, lw=1)
            elif np.isfinite(r.value):
                ax.plot(r.value, y[r.pair], "o", ms=4, mfc="white", mec="#1f5fa8")
        ax.set_title(f"Stage {stage}: {title}", fontsize=8)
        lows = np.concatenate([rows.low.dropna().to_numpy(), rows.value.dropna().to_numpy(), [1.0]])
        ax.set_xlim(max(-1.0, float(lows.min()) - 0.05), 1.02)  # every measure drawn is at most 1
        ax.grid(alpha=0.3)
        ax.tick_params(labelsize=7)
    axes[0][0].set_yticks(list(y.values()), [_label(p) for p in y], fontsize=7)
    for ax in axes[0][len(panels):]:
        ax.axis("off")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def run(args: argparse.Namespace) -> None:
    import pandas as pd
    from omegaconf import OmegaConf

    from forsim.fidelity import WHOLE, measure
    from forsim.pretrain import load_or_pretrain

    set_threads(args.threads)
    cfg = compose(list(args.overrides))
    all_pairs = pair_labels()
    if args.pairs == "all":
        pairs = all_pairs
    else:
        unknown = [p for p in args.pairs.split(",") if p not in all_pairs]
        if unknown:
            raise SystemExit(f"--pairs: unknown {unknown}; choose from {', '.join(all_pairs)}")
        pairs = {p: all_pairs[p] for p in args.pairs.split(",")}
    for name, value, low in (("--states", args.states, 0), ("--episodes", args.episodes, 1),
                             ("--steps", args.steps, 1)):
        if value is not None and value < low:
            raise SystemExit(f"{name}={value} must be >= {low}")
    out = Path(args.out or f"outputs/fidelity/{cfg.env.name}_{cfg.budget.name}_s{cfg.seed}")
    t0 = time.perf_counter()
    pre = load_or_pretrain(cfg, progress=False)
    print(f"fidelity: env={cfg.env.name} world={cfg.world.name} budget={cfg.budget.name} seed={cfg.seed}, "
          f"pre-trained model ready in {time.perf_counter() - t0:.0f} s; {args.episodes} episodes, "
          f"about {args.states} Stage B states, {len(pairs)} pairs", flush=True)
    if cfg.world.name != "torch" and args.states:
        print("Stage B needs world=torch: highway-env's World (a road network of Python objects, vehicles with "
              "their own generators) cannot be copied per candidate cheaply; Stage A only.", flush=True)
    result = measure(list(args.overrides), pre.planner, pre.predictor, pairs, episodes=args.episodes,
                     states=args.states, steps=args.steps)
    info = result.info
    print(f"played {info['episodes']} episodes x {info['steps']} steps in {info['play_s']:.0f} s "
          f"({info['world']}): {info['rows']} Stage A rows, {info['states']} Stage B states")
    print_table(result.summary, "A", TABLE_A)
    print_table(result.summary, "A", TABLE_OTHERS, ", the other agents' ADE [m] over the first 1, 2 and 4 s")
    print_table(result.summary, "B", TABLE_B)
    diffs = differences(result, pairs)
    if len(diffs):
        print("\nPaired differences (a - b, 95 % interval; * the interval excludes 0):")
        print_differences(diffs)
    scenarios = result.by_scenario()
    for name in result.scenarios if len(scenarios) else []:
        own = scenarios[scenarios.scenario == name].drop(columns="scenario")
        print(f"\n=== scenario {name} alone ===")
        print_table(own, "A", TABLE_A)
        print_table(own, "B", TABLE_B)
        more = differences(result, pairs, name)
        print_differences(more)
        diffs = pd.concat([diffs, more], ignore_index=True)
    rho = result.summary[(result.summary.stage == "B") & (result.summary.measure == "rho")]
    if len(rho):
        best = rho.sort_values("value", ascending=False).iloc[0]
        print(f"\nmost faithful to Q^pi (highest rho): {_label(best.pair)}, "
              f"rho = {_cell(best.value, best.low, best.high)}")
    out.mkdir(parents=True, exist_ok=True)
    pd.concat([result.summary.assign(scenario=WHOLE)[scenarios.columns], scenarios], ignore_index=True).to_csv(
        out / "fidelity.csv", index=False)
    diffs.to_csv(out / "fidelity_differences.csv", index=False)
    OmegaConf.save(cfg, out / "config.yaml", resolve=True)
    figures = [plot(result.summary, out / "fidelity.png")]
    if len(scenarios):
        figures.append(plot(per_scenario_labels(scenarios), out / "fidelity_scenarios.png"))
    print(f"\nwrote {out / 'fidelity.csv'}, {out / 'fidelity_differences.csv'}, {out / 'config.yaml'}, "
          f"{', '.join(map(str, figures))}; {time.perf_counter() - t0:.0f} s in all")
