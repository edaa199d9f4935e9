"""forsim.report on a hand-made sweep: the page's cells are the sweep's results, and bad input writes nothing."""

from __future__ import annotations

import re
from datetime import datetime, timedelta
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from omegaconf import OmegaConf

from forsim.metrics import REGISTRY, episode_columns, get_metric, metric_keys, table_metrics
from forsim.report import main

SEEDS = (0, 1)
SCENARIOS = ["highway"] * 3 + ["roundabout"] * 3  # the evaluation episodes of every run, by scenario
CHOICES = {"il": ("il", "aligned", "stepwise"), "rift": ("rift", "trajectory_tracking", "constant_action"),
           "forsim": ("rift", "aligned", "stepwise"), "grpo": ("grpo", "trajectory_tracking", "constant_action")}
LABELS = {"il": "Pluto", "rift": "RIFT-Pluto", "forsim": "ForSim-Pluto (ours)"}
T0 = datetime(2026, 1, 1, 10, 0, 0)
# each run's attempts (start, end) in minutes after T0: forsim seed 1 was resumed half an hour after the sweep's end
TIMES = {("il", 0): [(0, 10)], ("il", 1): [(0, 12)], ("rift", 0): [(10, 20)], ("rift", 1): [(12, 22)],
         ("forsim", 0): [(20, 30)], ("forsim", 1): [(22, 25), (60, 65)], ("grpo", 0): [(25, 28)],
         ("grpo", 1): [(30, 31)]}


def episode_values(name: str, seed: int) -> dict[str, np.ndarray]:
    """Per-episode values of the ratio metrics (parts (value, 1): a run's value is the mean of its episodes).
    ForSim's CPK is RIFT's - 2 on the highway and - 1 on the roundabout (-1.5 over the mix), its UC RIFT's - 1, its
    RP RIFT's; IL's CPK is RIFT's + 1; RIFT's R is IL's - 0.5, ForSim's IL's + 1."""
    rng = np.random.default_rng(seed)
    cpk, rp, uc, r = rng.uniform(3, 9, 6), rng.uniform(400, 800, 6), rng.uniform(20, 40, 6), rng.uniform(4, 8, 6)
    scenario_shift = np.array([-2.0 if s == "highway" else -1.0 for s in SCENARIOS])
    values = {"il": {"CPK": cpk + 1, "RP": rp, "UC": uc, "R": r},
              "rift": {"CPK": cpk, "RP": rp, "UC": uc, "R": r - 0.5},
              "forsim": {"CPK": cpk + scenario_shift, "RP": rp, "UC": uc - 1.0, "R": r + 1.0}}[name]
    return {**values, "ORR": rng.uniform(0, 1, 6), "ACT": rng.uniform(1, 3, 6)}


def write_run(sweep: Path, name: str, seed: int, finished: bool = True, period: float = 0.5,
              cpk_shift: float = 0.0) -> Path:
    """One run folder; ``period`` its decision and re-plan period [s], ``cpk_shift`` added to each episode's CPK."""
    folder = sweep / f"experiment={name},seed={seed}"
    algo, rollout, others = CHOICES[name.removesuffix("_vmax20")]
    v_max = 20.0 if name.endswith("_vmax20") else None  # RIFT's CARLA bound of the velocity reward: an ablation row
    (folder / ".hydra").mkdir(parents=True)
    cfg = {"experiment": name, "seed": seed, "algo": {"name": algo},
           "rollout": {"name": rollout, "replan_period": period}, "others": {"name": others},
           "demos": {"name": "human"}, "world": {"name": "torch"},
           "env": {"name": "mix", "dt": 0.1, "decision_period": period, "mix": {"highway": 1.0, "roundabout": 1.0}},
           "budget": {"name": "small"}, "cache_dir": "outputs/cache"}
    OmegaConf.save(OmegaConf.create(cfg), folder / ".hydra" / "config.yaml")
    task = [f"experiment={name}", f"seed={seed}", "sweep=main"]
    OmegaConf.save(OmegaConf.create(task), folder / ".hydra" / "overrides.yaml")
    OmegaConf.save(OmegaConf.create({"hydra": {
        "sweep": {"dir": str(sweep)}, "sweeper": {"params": {"experiment": "il,rift,forsim,grpo", "seed": "0,1"}},
        "overrides": {"hydra": [f"hydra.sweep.dir={sweep}", "hydra.mode=MULTIRUN"], "task": task}}}),
        folder / ".hydra" / "hydra.yaml")
    log = []
    for start, end in TIMES.get((name, seed), [(30, 40)]):
        stamp = lambda minutes: f"[{T0 + timedelta(minutes=minutes):%Y-%m-%d %H:%M:%S},000]"  # noqa: E731
        log += [f"{stamp(start)}[forsim][INFO] - forsim run: env=mix algo={algo} seed={seed}",
                f"{stamp(start)}[forsim][INFO] - run folder: {folder.resolve()}",
                f"{stamp(start)}[forsim][INFO] - threads: 1 intra-op threads",
                *([f"{stamp(start)}[forsim][INFO] - code: {'ab12' * 10}",
                   f"{stamp(start)}[forsim][INFO] - machine: TestOS (x86_64), 2 CPU cores"] if seed == 0 else []),
                f"{stamp(end)}[forsim][INFO] - stage evaluate done in 1.0 s"]
    (folder / "run.log").write_text("\n".join(log) + "\n")
    if not finished:
        return folder
    values = episode_values(name.removesuffix("_vmax20"), seed)
    values["CPK"] = values["CPK"] + cpk_shift
    frame = pd.DataFrame({"episode": range(6), "seed": [100 * seed + k for k in range(6)]})
    for m in REGISTRY:
        frame[m.key] = np.asarray(values.get(m.key, np.full(6, 0.5)), dtype=float)
        if m.parts is not None:
            num, den, scale = m.part_columns
            frame[num], frame[den], frame[scale] = frame[m.key], 1.0, 1.0
    frame = frame[list(episode_columns())]
    frame.insert(2, "scenario", SCENARIOS)
    frame.to_csv(folder / "episode_metrics.csv", index=False)
    identity = {"experiment": name, "algo": algo, "rollout": rollout, "others": others, "demos": "human", "env": "mix",
                "world": "torch", "budget": "small", "v_max": v_max, "seed": seed}
    pd.DataFrame([{**frame[list(metric_keys())].mean().to_dict(), **identity}]).to_csv(folder / "metrics.csv",
                                                                                        index=False)
    by_scenario = frame.groupby("scenario", sort=False)[list(metric_keys())].mean().reset_index()
    by_scenario.assign(**identity).to_csv(folder / "scenario_metrics.csv", index=False)
    if name in ("rift", "forsim"):
        scalars = folder / "finetune" / "scalars"
        scalars.mkdir(parents=True)
        (scalars / "return_mean.csv").write_text("".join(f"{i},{seed + i * (2 if name == 'forsim' else 1)}\n"
                                                         for i in range(1, 5)))
    return folder


@pytest.fixture
def sweep(tmp_path):
    """A main sweep on a torch mix of two scenarios: IL, RIFT and ForSim finished on seeds 0 and 1, GRPO unfinished."""
    sweep = tmp_path / "sweeps" / "main"
    for name in CHOICES:
        for seed in SEEDS:
            write_run(sweep, name, seed, finished=name != "grpo")
    OmegaConf.save(OmegaConf.create({"hydra": {
        "sweeper": {"params": {"experiment": "${forsim.presets:I}", "seed": "0,1"}},
        "overrides": {"hydra": [f"hydra.sweep.dir={sweep}", "hydra.mode=MULTIRUN"], "task": ["sweep=main"]}}}),
        sweep / "multirun.yaml")
    return sweep


def expected_means(name: str, scenario: str | None) -> dict[str, tuple[float, float]]:
    """(mean, std over seeds) per metric of a row, from the values written (not through forsim)."""
    per_seed = []
    for seed in SEEDS:
        values = episode_values(name, seed)
        keep = [s == scenario or scenario is None for s in SCENARIOS]
        per_seed.append({m.key: float(np.mean(np.asarray(values.get(m.key, np.full(6, 0.5)))[keep])) for m in REGISTRY})
    return {k: (float(np.mean([p[k] for p in per_seed])), float(np.std([p[k] for p in per_seed], ddof=1)))
            for k in per_seed[0]}


CELL = re.compile(r"^(?:\*\*|<u>)?(?P<mean>-?\d+\.\d+)(?:\*\*|</u>)?(?: ± (?P<std>\d+\.\d+))?"
                  r"(?: \[(?P<low>-?\d+\.\d+), (?P<high>-?\d+\.\d+)\])?(?: \((?P<n>\d+)/(?P<of>\d+)\))?$")


def table_block(page: str, env: str) -> list[str]:
    """The lines of the page's Table I of ``env`` (its Markdown rows)."""
    lines = page.splitlines()
    start = next(i for i, x in enumerate(lines) if x.startswith("#### Table I:") and f"(env={env}," in x) + 2
    end = next(i for i in range(start, len(lines)) if not lines[i].startswith("|"))
    return lines[start + 2:end]  # after the header and the rule


def check_table(page: str, env: str, scenario: str | None, intervals: dict | None = None) -> None:
    """Every cell of the rows with results equals the mean ± std over seeds of the values written, at the table's
    decimals; ``intervals``: (row, metric) -> the Estimate forsim.tables computes, which the cell's bracket shows."""
    rows = {x.split("|")[1].strip(): [c.strip() for c in x.strip().strip("|").split("|")]
            for x in table_block(page, env)}
    metrics = table_metrics("I")
    for name, label in LABELS.items():
        cells = rows[label][2:]  # after the label and the Type column
        want = expected_means(name, scenario)
        for m, text in zip(metrics, cells, strict=True):
            found = CELL.match(text)
            assert found, f"{label} {m.key}: {text!r}"
            mean, std = want[m.key]
            assert found["mean"] == f"{mean:.{m.decimals}f}", (label, m.key, text)
            assert found["std"] == f"{std:.{m.decimals}f}", (label, m.key, text)
            if m.parts is None:
                assert found["low"] is None, (label, m.key, text)  # S-SW, A-SW, S-WD: no interval
            if intervals and (name, m.key) in intervals:
                e = intervals[(name, m.key)]
                assert (found["low"], found["high"]) == (f"{e.low:.{m.decimals}f}", f"{e.high:.{m.decimals}f}")
    assert rows["GRPO-Pluto"][2:] == ["—"] * len(metrics) and rows["PPO-Pluto"][2:] == ["—"] * len(metrics)


def paired_cell(page: str, env: str, label: str, metric: str) -> str:
    lines = page.splitlines()
    start = next(i for i, x in enumerate(lines) if x.startswith("#### Paired differences vs RIFT-Pluto")
                 and f"(env={env}," in x)
    row = next(x for x in lines[start:] if x.startswith(f"| {label} |"))
    return row.strip().strip("|").split("|")[1 + metric_keys().index(metric)].strip()


@pytest.mark.slow  # 3-6 s: the whole page with its 11 figures
def test_the_page_shows_the_sweeps_results(sweep, tmp_path, monkeypatch):
    from forsim import viz
    from forsim.tables import find_runs, stats
    from forsim.tables.stats import cell_interval

    monkeypatch.setattr(stats, "N_RESAMPLES", 999)  # the page's intervals and those checked below alike: faster
    drawn: dict[str, list[str]] = {}
    save = viz._save

    def capture(fig, path, dpi=120):
        """What each figure draws: the bars figures' rows; the first one's suptitle clears its panels' titles."""
        name = Path(path).name
        if name == "bars_table_I_mix_torch_small.png":
            fig.canvas.draw()
            renderer = fig.canvas.get_renderer()
            top = fig._suptitle.get_window_extent(renderer).y0
            assert all(top >= ax.title.get_window_extent(renderer).y1 for ax in fig.axes if ax.get_title())
        drawn[name] = [t.get_text() for t in fig.axes[0].get_yticklabels()]
        return save(fig, path, dpi)

    monkeypatch.setattr(viz, "_save", capture)
    fidelity = tmp_path / "fidelity"
    fidelity.mkdir()
    pairs = (("trajectory_tracking+constant_action", 0.8), ("aligned+stepwise", 0.9))
    pd.DataFrame([{"scenario": scenario, "pair": p, "stage": s, "measure": m, "value": v - shift,
                   "low": v - shift - 0.05, "high": v - shift + 0.05, "units": units, "reason": ""}
                  for scenario, shift, units in (("all", 0.0, 40), ("roundabout", 0.2, 10)) for p, base in pairs
                  for s, m, v in (("B", "rho", base), ("A", "recall", base - 0.1))]).to_csv(fidelity / "fidelity.csv",
                                                                                          index=False)
    pd.DataFrame([{"scenario": u, "a": "aligned+stepwise", "b": "trajectory_tracking+constant_action", "stage": "B",
                   "measure": "rho", "value": v, "low": v - 0.01, "high": v + 0.01, "excludes_zero": True, "reason": ""}
                  for u, v in (("all", 0.1), ("roundabout", 0.2))]).to_csv(fidelity / "fidelity_differences.csv",
                                                                           index=False)
    (fidelity / "config.yaml").write_text("seed: 0\nenv: {name: mix, decision_period: 0.5}\nworld: {name: torch}\n"
                                          "budget: {name: small}\nrollout: {replan_period: 0.5}\n")
    out = tmp_path / "site"
    assert main([str(sweep), "--out", str(out), "--fidelity", str(fidelity)]) == 0
    page = (out / "results.md").read_text()

    # The tables: every cell of the whole mix and of each scenario is the mean ± std over seeds of what was written,
    # the whole mix's intervals those forsim.tables.stats computes from the runs' episodes.
    runs = {(r.algo, r.rollout, r.seed): r for r in find_runs([sweep]) if r.status == "ok"}
    intervals = {(name, m): cell_interval({s: runs[(CHOICES[name][0], CHOICES[name][1], s)] for s in SEEDS},
                                          get_metric(m)) for name in LABELS for m in ("CPK", "RP", "R")}
    check_table(page, "mix@torch", None, intervals)
    check_table(page, "mix/highway@torch", "highway")
    check_table(page, "mix/roundabout@torch", "roundabout")
    row = table_block(page, "mix@torch")[[x.startswith("| RIFT-Pluto |") for x in table_block(page, "mix@torch")]
                                          .index(True)]
    cells = row.split(" | ")
    k = 2 + [m.key for m in table_metrics("I")].index("CPK")
    mean = f"{expected_means('rift', None)['CPK'][0]:.2f}"
    assert mean in cells[k]
    off = " | ".join(cells[:k] + [cells[k].replace(mean, f"{float(mean) + 0.01:.2f}", 1)] + cells[k + 1:])
    with pytest.raises(AssertionError, match="RIFT-Pluto"):  # the check itself: one cell off in its last digit fails it
        check_table(page.replace(row, off), "mix@torch", None)

    # Tables II and III: their rows with a result (RIFT's and ForSim's runs) are Table I's runs, so not shown again.
    assert "## Table I:" in page and "## Table II" not in page and "## Table III" not in page
    assert r"Table II is not shown: its rows with a result (Trajectory Tracking\*, Trajectory-Aligned)" in page

    # The paired view against RIFT: ForSim's CPK is RIFT's - 1.5 over the mix, - 2 on the highway, - 1 on the
    # roundabout.
    mix = re.fullmatch(r"-1\.50 \[(-\d\.\d\d), (-\d\.\d\d)\]\*",
                       paired_cell(page, "mix@torch", "ForSim-Pluto (ours)", "CPK"))
    assert mix and -2.0 <= float(mix[1]) < -1.5 < float(mix[2]) <= -1.0  # pairs of -2 and -1 resampled
    assert paired_cell(page, "mix/highway@torch", "ForSim-Pluto (ours)", "CPK") == "-2.00 [-2.00, -2.00]*"
    assert paired_cell(page, "mix/roundabout@torch", "ForSim-Pluto (ours)", "CPK") == "-1.00 [-1.00, -1.00]*"

    # The claims, on the whole mix and on each scenario: C1 supported, RIFT's R below IL's, ForSim's above.
    claims = page.split("## Claims", 1)[1].split("\n## ", 1)[0]
    c1 = next(x for x in claims.splitlines() if x.startswith("| C1:")).split(" | ")[1:]
    assert len(c1) == 3 and all(c.startswith("**supported**<br>CPK -") for c in c1), c1
    assert f"CPK -1.50 [{mix[1]}, {mix[2]}]: supported" in c1[0] and "CPK -2.00 [-2.00, -2.00]: supported" in c1[1]
    rift = next(x for x in claims.splitlines() if x.startswith("| C4 rift:"))
    assert rift.count("**contradicted**<br>R -0.50 [-0.50, -0.50]") == 3
    assert next(x for x in claims.splitlines() if x.startswith("| C4 forsim:")).count("**supported**<br>R +1.00") == 3
    assert "- C2 (" in claims and "`python -m forsim.run -m sweep=center`" in claims
    assert "C4 grpo" in claims and "no results for GRPO-Pluto" in claims

    # The fidelity table, the differences from the paper's setting (the runs' settings), the provenance.
    assert "| trajectory_tracking+constant_action (RIFT) | 0.80 [0.75, 0.85] | 0.70 [0.65, 0.75] |" in page
    assert "| roundabout: aligned+stepwise (ForSim) | 0.70 [0.65, 0.75] | 0.60 [0.55, 0.65] |" in page
    assert "Measured on `env=mix world=torch budget=small seed=0`, decisions every 0.5 s" in page
    assert ("| aligned+stepwise (ForSim) − trajectory_tracking+constant_action (RIFT) | B: rho | "
            "+0.100 [+0.090, +0.110]* | +0.200 [+0.190, +0.210]* |") in page
    assert "`env.decision_period` = 0.5 s" in page and "weights highway 1.0, roundabout 1.0" in page
    assert "The 0.1 s cadence" in page and "no run of the row \"Pluto, matched logs\"" in page
    assert f"`python -m forsim.run -m sweep=main hydra.sweep.dir={sweep}`" in page
    total = sum(b - a for attempts in TIMES.values() for a, b in attempts)
    assert (f"| `{sweep}` | 6 / 8 | 2026-01-01 10:00:00 | 2026-01-01 11:05:00 | 1 h 05 min | "
            f"{total // 60} h {total % 60:02d} min | 2 |") in page
    assert "1 run(s) resumed" in page and "2 run(s) unfinished" in page and "ran in 2 parts" in page
    assert "hydra/launcher=submitit_slurm" in page
    # the code and machine the runs logged (seed 0's here), and a plain word on the runs that logged none
    assert f"`{'ab12' * 10}`: " in page and "TestOS (x86_64), 2 CPU cores" in page and "record no commit" in page

    # The figures: one per table, the rows with a result only; the curves; the fidelity chart.
    bars = {f"bars_table_I_mix{s}_torch_small.png" for s in ("", "_highway", "_roundabout")}
    written = {p.name for p in (out / "figures").iterdir()}
    assert written == bars | {"training_curves_rift_forsim.png", "fidelity_fidelity.png",
                              "fidelity_fidelity_scenarios.png"}
    for name in bars:
        assert drawn[name] == list(LABELS.values()), name  # not GRPO (no result), not PPO (no run)
        assert f"](figures/{name})" in page
    caption = next(x for x in page.splitlines() if x.startswith("*Figure: Table I, env=mix@torch,"))
    assert "with a result (Pluto, RIFT-Pluto, ForSim-Pluto (ours))" in caption and "GRPO-Pluto" in caption


@pytest.mark.slow  # two pages, 7 s each, as the page test above
@pytest.mark.parametrize("how", ["folder", "setting"])
def test_a_setting_the_sweeps_vary_is_measured_row_by_row(sweep, tmp_path, how):
    """RIFT at 0.1 s on seed 0 (each episode's CPK its 0.5 s value + 0.25) beside the sweep at 0.5 s: the page's
    cadence item gives RIFT at 0.1 s minus RIFT at 0.5 s, paired over seed 0's episodes, whether its folder is one of
    the tables' or a --setting folder (then kept out of the tables and claims)."""
    cadence = tmp_path / "sweeps" / "cadence"
    seeds = (0,) if how == "folder" else SEEDS  # as a --setting folder, as many seeds as the sweep: still the base
    for seed in seeds:
        write_run(cadence, "rift", seed, period=0.1, cpk_shift=0.25)
        write_run(cadence, "forsim", seed, period=0.1, cpk_shift=0.25)
    for seed in SEEDS:  # and the ablation row with RIFT's bound of the velocity reward: CPK RIFT's - 0.5
        write_run(sweep, "rift_vmax20", seed, cpk_shift=-0.5)
    given = [str(cadence)] if how == "folder" else ["--setting", str(cadence)]
    assert main([str(sweep), *given, "--out", str(tmp_path / "site")]) == 0
    page = (tmp_path / "site" / "results.md").read_text()
    body = page[:page.index("## What differs")]
    assert ("decision_period=0.1" in body) == (how == "folder")  # a --setting run is in no table, no claim
    assert f"- `{cadence}` ({2 * len(seeds)} run folders):" in page  # its command and wall time are in the provenance
    item = next(x for x in page.splitlines() if x.startswith("2. **0.1 s ticks -> 0.5 s decisions.**"))
    assert "`env.decision_period` varies: 0.1 s, 0.5 s" in item
    effect = item[item.index("Each row at the other setting"):]
    assert "RIFT-Pluto [env.decision_period=0.1, rollout.replan_period=0.1] − RIFT-Pluto [env.decision_period=0.5, " \
           "rollout.replan_period=0.5] (seeds " + ", ".join(map(str, seeds)) + "): CPK +0.25 [+0.25, +0.25]" in effect
    forsim = ("ForSim-Pluto (ours) [env.decision_period=0.1, rollout.replan_period=0.1] − ForSim-Pluto (ours) "
              "[env.decision_period=0.5, rollout.replan_period=0.5] (seeds " + ", ".join(map(str, seeds))
              + "): CPK +0.25 [+0.25, +0.25]*")
    assert forsim in effect and "IL" not in effect and "GRPO" not in effect  # RIFT and ForSim ran at 0.1 s
    # and C1's comparison at 0.1 s: ForSim's CPK RIFT's - 2 on the highway, - 1 on the roundabout (seed 0's 6 episodes)
    c1 = ("ForSim-Pluto (ours) [env.decision_period=0.1, rollout.replan_period=0.1] − RIFT-Pluto "
          "[env.decision_period=0.1, rollout.replan_period=0.1]: CPK -1.50 [")
    assert c1 in effect
    carla = next(x for x in page.splitlines() if x.startswith("1. **CARLA towns"))
    vmax = {"folder": "RIFT-Pluto, v_max 20 m/s [env.decision_period=0.5] − RIFT-Pluto [env.decision_period=0.5, "
                      "rollout.replan_period=0.5]", "setting": "RIFT-Pluto, v_max 20 m/s − RIFT-Pluto"}[how]
    assert vmax + ": CPK -0.50 [-0.50, -0.50]*" in carla


@pytest.mark.parametrize("case", ["empty", "missing", "run folder", "out parent", "fidelity", "setting"])
def test_bad_input_fails_early_and_writes_nothing(sweep, tmp_path, capsys, case):
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "notes.txt").write_text("not a run\n")
    out = tmp_path / "out"
    argv = {"empty": [str(empty)], "missing": [str(tmp_path / "nowhere")],
            "run folder": [str(sweep / "experiment=il,seed=0")],
            "out parent": [str(sweep), "--out", str(tmp_path / "no" / "such" / "docs")],
            "fidelity": [str(sweep), "--fidelity", str(empty)], "setting": [str(sweep), "--setting", str(empty)]}[case]
    assert main(argv + (["--out", str(out)] if "--out" not in argv else [])) == 2
    err = capsys.readouterr().err
    assert "nothing written" in err
    expected = {"empty": [str(empty), "no run folder below it", "python -m forsim.run -m sweep=main"],
                "missing": ["nowhere: no such folder"], "run folder": ["a run folder, not a sweep folder", str(sweep)],
                "out parent": ["parent folder", "does not exist"], "fidelity": ["no fidelity.csv"],
                "setting": [str(empty), "no run folder below it"]}[case]
    assert all(x in err for x in expected), err
    assert not out.exists() and not (tmp_path / "no").exists()
    assert not any(p.name in ("results.md", "figures") for p in tmp_path.rglob("*"))
