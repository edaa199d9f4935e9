"""forsim.tables on hand-made sweep folders."""

from __future__ import annotations

import logging
import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from forsim.metrics import metric_keys, table_metrics
from forsim.rows import IDENTITY
from forsim.tables import find_runs, make_tables
from forsim.tables.__main__ import main

BASE = {"S-SW": 0.9, "S-WD": 5.0, "A-SW": 0.9, "CPK": 5.0, "RP": 800.0, "2D-TTC": 2.5, "ACT": 2.5, "ORR": 0.5,
        "UC": 60.0, "R": 3.0, "BR": 0.0}
N_I = len(table_metrics("I"))  # Table I's metric columns


def make_run(folder, experiment, algo, rollout, others, seed, metrics=None, budget="small", demos="human",
             world=None, config=None):
    """A run folder: .hydra/config.yaml always, metrics.csv only when ``metrics`` is given. ``world`` None: a run
    from before the world group (no world key or column). ``config``: more keys of its config (merged in)."""
    (folder / ".hydra").mkdir(parents=True)
    (folder / ".hydra" / "config.yaml").write_text(
        f"experiment: {experiment or 'null'}\nseed: {seed}\nalgo:\n  name: {algo}\nrollout:\n  name: {rollout}\n"
        f"others:\n  name: {others}\ndemos:\n  name: {demos}\nenv:\n  name: highway\nbudget:\n  name: {budget}\n"
        + ("" if world is None else f"world:\n  name: {world}\n")
        + "cache_dir: ${oc.env:FORSIM_CACHE,outputs/cache}\n")
    if config:
        from omegaconf import OmegaConf

        path = folder / ".hydra" / "config.yaml"
        OmegaConf.save(OmegaConf.merge(OmegaConf.load(path), config), path)
    if metrics is not None:
        row = {**BASE, **metrics, "experiment": experiment, "algo": algo, "rollout": rollout, "others": others,
               "demos": demos, "env": "highway", **({} if world is None else {"world": world}), "budget": budget,
               "seed": seed}
        pd.DataFrame([row]).to_csv(folder / "metrics.csv", index=False)


PRESETS = {"il": ("il", "aligned", "stepwise"), "rift": ("rift", "trajectory_tracking", "constant_action"),
           "forsim": ("rift", "aligned", "stepwise")}
CPK = {"il": [6.0, 8.0, 10.0], "rift": [4.0, 6.0, 8.0], "forsim": [3.0, 5.0, None]}
RP = {"il": [500.0, 600.0, 700.0], "rift": [900.0, 1000.0, 1100.0], "forsim": [1000.0, 1020.0, None]}
ORR = {"il": 0.5, "rift": 0.6, "forsim": 0.3}


@pytest.fixture
def sweeps(tmp_path):
    """A main sweep (il, rift, forsim x seeds 0-2; forsim seed 2 failed) and a centre sweep holding only
    the Perfect Tracking* runs: RIFT and ForSim are Table II's Trajectory Tracking* and Trajectory-Aligned."""
    main_sweep = tmp_path / "multirun" / "main"
    for exp, (algo, rollout, others) in PRESETS.items():
        for seed in range(3):
            metrics = None if CPK[exp][seed] is None else {"CPK": CPK[exp][seed], "RP": RP[exp][seed], "ORR": ORR[exp]}
            make_run(main_sweep / f"{seed}_experiment={exp},seed={seed}", exp, algo, rollout, others, seed, metrics)
    scalars = main_sweep / "0_experiment=forsim,seed=0" / "finetune" / "scalars"
    scalars.mkdir(parents=True)
    (scalars / "loss_total.csv").write_text("1,0.5\n2,0.4\n3,0.35\n")
    center = tmp_path / "multirun" / "center"
    for seed in range(3):
        make_run(center / f"{seed}_seed={seed}", None, "rift", "perfect_tracking", "constant_action", seed,
                 {"ORR": 0.2})
    return main_sweep, center, tmp_path / "out"


def cells(markdown: str, label: str) -> list[str]:
    line = next(x for x in markdown.splitlines() if x.startswith(f"| {label} |"))
    return [c.strip() for c in line.strip("|").split("|")]


def test_tables_cells_bolding_missing_seed_and_warning(sweeps, caplog):
    main_sweep, center, out = sweeps
    with caplog.at_level(logging.WARNING, logger="forsim.tables"):
        report = make_tables([main_sweep, center], out, figures=True, curves=True)
    names = [(r.table.name, r.budget) for r in report.results]
    # Table I covers 3 rows (il, rift, forsim), Table II 3 (perfect tracking, rift, forsim), Table III 1.
    assert names == [("I", "small"), ("II", "small")]
    md = report.markdown
    header = next(x for x in md.splitlines() if x.startswith("| Method |"))
    arrows = ("S-SW ↑", "S-WD ↓", "A-SW ↑", "CPK ↓", "RP ↑", "2D-TTC ↑", "ACT ↑", "ORR ↓", "UC ↓", "R ↑")
    assert header.split("|")[3:13] == [f" {m} " for m in arrows]
    col = {m: 2 + i for i, m in enumerate(metric_keys()[:9])}
    forsim, rift, il = cells(md, "ForSim-Pluto (ours)"), cells(md, "RIFT-Pluto"), cells(md, "Pluto")
    assert forsim[1] == "RLFT" and il[1] == "IL"
    # CPK (lower is better): forsim 4.00 ± 1.41 over its 2 of 3 seeds (best), rift 6.00 ± 2.00 (second), il 8.00.
    assert forsim[col["CPK"]] == "**4.00** ± 1.41 (2/3)"
    assert rift[col["CPK"]] == "<u>6.00</u> ± 2.00"
    assert il[col["CPK"]] == "8.00 ± 2.00"
    # RP (higher is better): forsim 1010 best, rift 1000 second.
    assert forsim[col["RP"]] == "**1010.00** ± 14.14 (2/3)"
    assert rift[col["RP"]] == "<u>1000.00</u> ± 100.00"
    assert il[col["RP"]] == "600.00 ± 100.00"
    # Equal values all share the best mark.
    assert il[col["UC"]] == rift[col["UC"]] == "**60.00** ± 0.00"
    # Rows without any run are em dashes.
    assert cells(md, "PPO-Pluto")[2:] == ["—"] * N_I
    assert "forsim seed 2: no metrics.csv (failed or not run)" in caplog.text
    assert "ppo: no run (row left empty)" in caplog.text
    assert any("forsim seed 2: no metrics.csv" in w for w in report.warnings)

    # Table II: the three centre paradigms run (two of them the main sweep's RIFT and ForSim runs), the
    # two others em dashes; ORR best / second best.
    assert cells(md, "Perfect Tracking*")[3] == "**0.20** ± 0.00"
    assert cells(md, "Trajectory-Aligned")[3] == "<u>0.30</u> ± 0.00 (2/3)"
    assert cells(md, "Trajectory Tracking*")[3] == "0.60 ± 0.00"
    assert cells(md, "Max-Likelihood")[1:] == ["—"] * 4

    tex = (out / "tables.tex").read_text()
    assert r"\toprule" in tex and r"\bottomrule" in tex and r"\midrule" in tex
    assert r"\textbf{4.00} $\pm$ 1.41\,(2/3)" in tex
    assert r"\textcolor{DarkBlue}{\textbf{6.00}} $\pm$ 2.00" in tex
    assert r"CPK $\downarrow$" in tex and r"Perfect Tracking\textsuperscript{*}" in tex
    assert (out / "tables.md").read_text().strip() == md.strip()

    results = pd.read_csv(out / "results.csv")
    assert len(results) == 9 + 3
    failed = results[results.status == "failed"]
    assert failed[["experiment", "seed"]].values.tolist() == [["forsim", 2]]
    rift_rows = results.loc[results.experiment == "rift", "tables"].tolist()
    assert rift_rows == ["I:rift;II:trajectory_tracking+constant_action"] * 3  # every row it matches
    for name in ("bars_table_I.png", "bars_table_II.png"):
        assert (out / name).stat().st_size > 1000
    assert (main_sweep / "0_experiment=forsim,seed=0" / "training_curves.png").stat().st_size > 1000


def test_missing_run_folder_and_cli(sweeps, capsys, caplog):
    main_sweep, _, out = sweeps
    for f in (main_sweep / "1_experiment=rift,seed=1").iterdir():
        if f.is_file():
            f.unlink()
    (main_sweep / "1_experiment=rift,seed=1" / ".hydra" / "config.yaml").unlink()
    assert len(find_runs([main_sweep])) == 8
    with caplog.at_level(logging.WARNING, logger="forsim.tables"):
        assert main([str(main_sweep), "--out", str(out), "--no-figures", "--no-curves"]) == 0
    printed = capsys.readouterr().out
    assert "### Table I" in printed
    assert cells(printed, "RIFT-Pluto")[5] == "<u>6.00</u> ± 2.83 (2/3)"  # seeds 0 and 2: 4, 8
    assert "rift seed 1: no run folder (not run)" in caplog.text




# --- which tables: rows by what ran ----------------------------------------------------------------


def test_rows_by_what_ran_not_by_preset_name(tmp_path):
    # python -m forsim.run -m algo=il,rift budget=tiny seed=0,1: no experiment name; IL and RIFT are two
    # rows of Table I (RIFT is one row of Table II): Table I, the rest of it dashes.
    sweep = tmp_path / "multirun"
    for seed in (0, 1):
        make_run(sweep / f"algo=il,seed={seed}", None, "il", "aligned", "stepwise", seed, {"CPK": 9.0}, "tiny")
        make_run(sweep / f"algo=rift,seed={seed}", None, "rift", "trajectory_tracking", "constant_action", seed,
                 {"CPK": 3.0}, "tiny")
    report = make_tables([sweep], figures=False, curves=False)
    assert [(r.table.name, r.budget) for r in report.results] == [("I", "tiny")]
    md, cpk = report.markdown, 2 + metric_keys().index("CPK")
    assert cells(md, "Pluto")[cpk] == "<u>9.00</u> ± 0.00"
    assert cells(md, "RIFT-Pluto")[cpk] == "**3.00** ± 0.00"
    assert cells(md, "SFT-Pluto")[2:] == cells(md, "ForSim-Pluto (ours)")[2:] == ["—"] * N_I
    # --tables chooses: Table II shows the RIFT runs as Trajectory Tracking*.
    report = make_tables([sweep], tmp_path / "two", figures=False, curves=False, tables=["II"])
    assert [r.table.name for r in report.results] == ["II"]
    assert cells(report.markdown, "Trajectory Tracking*")[4] == "**3.00** ± 0.00"
    assert main([str(sweep), "--tables", "I,III", "--no-figures", "--no-curves"]) == 0  # III: no run, not shown
    assert "### Table I:" in (sweep / "tables.md").read_text() and "Table III" not in (sweep / "tables.md").read_text()
    with pytest.raises(SystemExit):
        main([str(sweep), "--tables", "IV"])


def test_a_forsim_run_is_a_row_of_all_three_tables(tmp_path):
    make_run(tmp_path / "sweep" / "forsim", None, "rift", "aligned", "stepwise", 0, {"BR": 4.0})
    report = make_tables([tmp_path / "sweep"], figures=False, curves=False)
    assert [r.table.name for r in report.results] == ["I", "II", "III"]  # one row each: a tie
    md = report.markdown
    assert cells(md, "ForSim-Pluto (ours)")[2] == "**0.900**"
    assert cells(md, "Trajectory-Aligned")[1] == cells(md, "Stepwise Prediction")[1] == "**4.00**"
    assert pd.read_csv(tmp_path / "sweep" / "results.csv").tables.tolist() == [
        "I:forsim;II:aligned+stepwise;III:stepwise"]
    # With every row of Table III run, Table III is complete: it alone is produced.
    make_run(tmp_path / "sweep" / "constant", "others_constant_action", "rift", "aligned", "constant_action", 0, {})
    make_run(tmp_path / "sweep" / "single", "others_single", "rift", "aligned", "single", 0, {})
    report = make_tables([tmp_path / "sweep"], figures=False, curves=False)
    assert [r.table.name for r in report.results] == ["III"]


def test_the_driving_logs_are_a_row_choice_and_reference_rows_are_not_ranked(tmp_path):
    # IL on the other domain's logs (the paper's row), IL on the closed-loop world's own logs (an ablation
    # row) and the IDM reference row; the ablation and the reference are shown but never marked best.
    sweep = tmp_path / "sweep"
    make_run(sweep / "il", "il", "il", "aligned", "stepwise", 0, {"CPK": 9.0})
    make_run(sweep / "il_matched", "il_matched", "il", "aligned", "stepwise", 0, {"CPK": 1.0}, demos="matched")
    make_run(sweep / "idm", "idm", "idm", "aligned", "stepwise", 0, {"CPK": 0.5})
    make_run(sweep / "rift", "rift", "rift", "trajectory_tracking", "constant_action", 0, {"CPK": 3.0})
    md = make_tables([sweep], figures=False, curves=False).markdown
    cpk = 2 + metric_keys().index("CPK")
    assert cells(md, "Pluto, matched logs (ref.)")[cpk] == "1.00"
    assert cells(md, "IDM (the world's drivers) (ref.)")[cpk] == "0.50"
    assert cells(md, "RIFT-Pluto")[cpk] == "**3.00**" and cells(md, "Pluto")[cpk] == "<u>9.00</u>"
    # A metrics.csv from before the demos column: the run's config names its logs ...
    frame = pd.read_csv(sweep / "il_matched" / "metrics.csv").drop(columns=["demos"])
    frame.to_csv(sweep / "il_matched" / "metrics.csv", index=False)
    assert {r.path.name: r.demos for r in find_runs([sweep])}["il_matched"] == "matched"
    # ... and a config from before the demos group means the closed-loop world's own logs.
    config = sweep / "il" / ".hydra" / "config.yaml"
    config.write_text(config.read_text().replace("demos:\n  name: human\n", ""))
    pd.read_csv(sweep / "il" / "metrics.csv").drop(columns=["demos"]).to_csv(sweep / "il" / "metrics.csv", index=False)
    runs = {r.path.name: r for r in find_runs([sweep])}
    assert runs["il"].status == "ok" and runs["il"].demos == "matched"


def test_runs_of_the_two_real_domains_never_share_a_table(tmp_path):
    """The same row and seed on highway-env (a run from before the world column) and on world=torch (world=auto's
    choice, recorded unresolved in its config): two tables, env=highway and env=highway@torch."""
    sweep = tmp_path / "sweep"
    make_run(sweep / "il_env", "il", "il", "aligned", "stepwise", 0, {"CPK": 9.0})
    make_run(sweep / "il_torch", "il", "il", "aligned", "stepwise", 0, {"CPK": 2.0}, world="torch")
    config = sweep / "il_torch" / ".hydra" / "config.yaml"  # as world=auto records it: resolved when read
    config.write_text(config.read_text().replace("world:\n  name: torch\n",
                                                 "world:\n  name: ${forsim.world:${env.name}}\n"))
    pd.read_csv(sweep / "il_torch" / "metrics.csv").drop(columns=["world"]).to_csv(
        sweep / "il_torch" / "metrics.csv", index=False)
    runs = {r.path.name: r for r in find_runs([sweep])}
    assert (runs["il_env"].world, runs["il_torch"].world) == ("highway_env", "torch")
    md = make_tables([sweep], figures=False, curves=False).markdown
    assert "env=highway, budget=small" in md and "env=highway@torch, budget=small" in md
    cpk = 2 + metric_keys().index("CPK")
    for env, value in (("highway", "9.00"), ("highway@torch", "2.00")):  # each table holds its own run alone
        table = md.split(f"(env={env}, budget=small; seeds 0)")[1]
        assert cells(table, "Pluto")[cpk].strip("*<u/>") == value, env


# --- runs of different configs: a line each --------------------------------------------------------------


RIFT = ("rift", "trajectory_tracking", "constant_action")


def test_a_sweep_over_a_key_gives_a_line_per_value_and_pools_the_seeds_of_each(tmp_path, caplog):
    # -m algo.optimizer.lr=1e-4,3e-4 seed=0,1 over RIFT, beside IL (its default config): two RIFT lines,
    # each the mean over its two seeds.
    sweep = tmp_path / "sweep"
    cpk = {1e-4: [4.0, 6.0], 3e-4: [2.0, 2.0]}
    for lr, values in cpk.items():
        for seed in (0, 1):
            make_run(sweep / f"algo.optimizer.lr={lr},seed={seed}", "rift", *RIFT, seed, {"CPK": values[seed]},
                     config={"algo": {"optimizer": {"lr": lr}}})
    for seed in (0, 1):
        make_run(sweep / f"il,seed={seed}", "il", "il", "aligned", "stepwise", seed, {"CPK": 9.0})
    with caplog.at_level(logging.WARNING, logger="forsim.tables"):
        report = make_tables([sweep], figures=False, curves=False, tables=["I"], baseline="il")
    md, col = report.markdown, 2 + metric_keys().index("CPK")
    assert cells(md, "RIFT-Pluto [algo.optimizer.lr=0.0001]")[col] == "<u>5.00</u> ± 1.41"
    assert cells(md, "RIFT-Pluto [algo.optimizer.lr=0.0003]")[col] == "**2.00** ± 0.00"
    assert cells(md, "Pluto")[col] == "9.00 ± 0.00"  # IL's runs agree on every key: no config in its label
    assert not any(x.startswith("| RIFT-Pluto |") for x in md.splitlines())
    assert "several runs" not in caplog.text
    assert r"RIFT-Pluto [algo.optimizer.lr=0.0003] & RLFT" in (sweep / "tables.tex").read_text()
    tidy = pd.read_csv(sweep / "tables.csv").set_index(["row", "config", "metric"])
    assert tidy.loc[("rift", "algo.optimizer.lr=0.0003", "CPK"), "mean"] == 2.0
    assert tidy.loc[("rift", "algo.optimizer.lr=0.0001", "CPK"), "n"] == 2
    assert tidy.loc[("rift", "algo.optimizer.lr=0.0001", "CPK"), "label"] == "RIFT-Pluto [algo.optimizer.lr=0.0001]"
    results = pd.read_csv(sweep / "results.csv").set_index("path")
    assert results.loc[str(sweep / "algo.optimizer.lr=0.0003,seed=1"), "tables"] == "I:rift [algo.optimizer.lr=0.0003]"
    # The paired view: each line against the baseline (IL, one config).
    paired = pd.read_csv(sweep / "paired.csv").set_index(["row", "config", "metric"])
    assert paired.loc[("rift", "algo.optimizer.lr=0.0003", "CPK"), "difference"] == -7.0
    assert cells(md.split("### Paired differences")[1], "RIFT-Pluto [algo.optimizer.lr=0.0001]")[col - 1] == "-4.00"
    # Against a baseline of two configs: each line against each comparable baseline line.
    view = make_tables([sweep], figures=False, curves=False, tables=["I"]).views[0]
    assert sorted(view.cells) == ["il vs rift [algo.optimizer.lr=0.0001]", "il vs rift [algo.optimizer.lr=0.0003]"]
    assert view.cells["il vs rift [algo.optimizer.lr=0.0003]"]["CPK"].value == 7.0


def test_runs_of_one_row_and_seed_with_another_config_are_not_merged(tmp_path, caplog):
    # One model.horizon=8 run and one default run of RIFT, seed 0 (before: one row, one of them, a warning that
    # did not say their configs differ); two identical runs still share one cell, with a warning.
    sweep = tmp_path / "sweep"
    make_run(sweep / "default", "rift", *RIFT, 0, {"CPK": 4.0}, config={"model": {"horizon": 6}})
    make_run(sweep / "horizon8", "rift", *RIFT, 0, {"CPK": 1.0}, config={"model": {"horizon": 8}})
    make_run(sweep / "horizon8_again", "rift", *RIFT, 0, {"CPK": 3.0}, config={"model": {"horizon": 8}})
    with caplog.at_level(logging.WARNING, logger="forsim.tables"):
        md = make_tables([sweep], figures=False, curves=False, tables=["I"]).markdown
    col = 2 + metric_keys().index("CPK")
    assert cells(md, "RIFT-Pluto [model.horizon=6]")[col] == "<u>4.00</u>"
    assert cells(md, "RIFT-Pluto [model.horizon=8]")[col] == "**1.00**"
    assert (f"rift [model.horizon=8] seed 0: several runs of the same config, using {sweep / 'horizon8'} "
            f"(not {sweep / 'horizon8_again'})") in caplog.text
    # A key outside the rows' own groups names every row's line (here IL's, of one config), so that the rows
    # compared are seen to differ in it.
    make_run(sweep / "il", "il", "il", "aligned", "stepwise", 0, {"CPK": 9.0}, config={"model": {"horizon": 8}})
    md = make_tables([sweep], figures=False, curves=False, tables=["I"]).markdown
    assert cells(md, "Pluto [model.horizon=8]")[col] == "9.00"
    # Keys that do not change results (the seed, the preset's name, cache_dir, threads, workers) split nothing.
    other = tmp_path / "other"
    make_run(other / "a", "rift", *RIFT, 0, {"CPK": 4.0}, config={"threads": 1, "workers": 2, "cache_dir": "/a"})
    make_run(other / "b", None, *RIFT, 1, {"CPK": 2.0}, config={"threads": 4, "workers": None, "cache_dir": "/b"})
    assert cells(make_tables([other], figures=False, curves=False).markdown, "RIFT-Pluto")[col] == "**3.00** ± 1.41"


def test_the_tables_name_every_failed_job(tmp_path, caplog, capsys):
    # A job that failed its config check leaves only FAILED; one that failed while running, FAILED and its config.
    sweep = tmp_path / "sweep"
    make_run(sweep / "il", "il", "il", "aligned", "stepwise", 0, {})
    (sweep / "bad_horizon").mkdir()
    (sweep / "bad_horizon" / "FAILED").write_text("invalid config:\n  - model.horizon: -1, expected > 0\n"
                                                  "  - seed: -2, expected >= 0\n")
    make_run(sweep / "ppo", "ppo", "ppo", "aligned", "stepwise", 0)
    (sweep / "ppo" / "FAILED").write_text("Traceback (most recent call last):\n  ...\nValueError: boom\n")
    with caplog.at_level(logging.WARNING, logger="forsim.tables"):
        assert main([str(sweep), "--no-figures", "--no-curves"]) == 0
    printed = capsys.readouterr().out
    section = printed.split("### Failed runs (2)")[1]
    assert f"- {sweep / 'bad_horizon'}: model.horizon: -1, expected > 0; seed: -2, expected >= 0" in section
    assert f"- {sweep / 'ppo'}: ValueError: boom" in section
    assert (sweep / "tables.md").read_text().strip() == printed.strip()
    assert f"%   {sweep / 'bad_horizon'}: model.horizon: -1" in (sweep / "tables.tex").read_text()
    assert f"2 failed job(s) (FAILED in the folder): {sweep / 'bad_horizon'}: model.horizon" in caplog.text
    results = pd.read_csv(sweep / "results.csv").set_index("path")
    assert results.loc[str(sweep / "bad_horizon"), "status"] == "skipped"
    assert results.loc[str(sweep / "ppo"), "failed"] == "ValueError: boom"
    # Where every job failed its config check there is no table, and the warning names each.
    alone = tmp_path / "alone"
    (alone / "job0").mkdir(parents=True)
    (alone / "job0" / "FAILED").write_text("invalid config:\n  - env.dt: 0\n")
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="forsim.tables"):
        assert main([str(alone)]) == 1
    assert f"{alone / 'job0'}: env.dt: 0" in caplog.text


def test_a_run_folder_given_alone_is_not_written_into(tmp_path, capsys):
    run = tmp_path / "runs" / "rift_s0"
    make_run(run, "rift", *RIFT, 0, {"CPK": 4.0})
    before = sorted(p.name for p in run.iterdir())
    assert main([str(run), "--no-figures", "--no-curves"]) == 2  # the default (the folder itself): refused
    err = capsys.readouterr().err
    assert "no table written" in err and f"is the run folder {run}" in err and "--out" in err
    assert main([str(run), "--out", str(run / "tables")]) == 2  # inside it: refused too
    assert "is inside the run folder" in capsys.readouterr().err
    assert sorted(p.name for p in run.iterdir()) == before and not (tmp_path / "runs" / "tables.md").exists()
    assert main([str(run), "--out", str(tmp_path / "out"), "--no-figures", "--no-curves"]) == 0
    assert (tmp_path / "out" / "tables.md").exists() and sorted(p.name for p in run.iterdir()) == before


# --- errors ------------------------------------------------------------------------------------------


def test_an_empty_folder_writes_nothing_and_fails(tmp_path, capsys):
    empty, missing = tmp_path / "empty", tmp_path / "missing"
    empty.mkdir()
    assert main([str(empty), "--out", str(tmp_path / "out")]) == 1
    err = capsys.readouterr().err
    assert "no table written: no run folder" in err and str(empty) in err
    assert list(empty.iterdir()) == [] and not (tmp_path / "out").exists()
    assert main([str(missing)]) == 1
    assert f"{missing}: does not exist" in capsys.readouterr().err


def test_unusable_metrics_csv_names_the_reason(tmp_path, capsys, caplog):
    sweep = tmp_path / "sweep"
    (sweep / "garbage").mkdir(parents=True)
    (sweep / "garbage" / "metrics.csv").write_text('S-SW,CPK\n1,2,3\n"x')  # no config either
    with caplog.at_level(logging.WARNING, logger="forsim.tables"):
        assert main([str(sweep), "--no-figures", "--no-curves"]) == 1
    assert "garbage: skipped: unreadable metrics.csv (ParserError: Error tokenizing data" in caplog.text
    assert "no .hydra/config.yaml" in caplog.text
    assert "none of the 1 run folder(s)" in capsys.readouterr().err
    assert sorted(p.name for p in sweep.iterdir()) == ["garbage"]

    # Beside a good run: a metrics.csv without some columns is unusable, the run failed, the table names it.
    make_run(sweep / "il", "il", "il", "aligned", "stepwise", 0, {})
    make_run(sweep / "rift", "rift", "rift", "trajectory_tracking", "constant_action", 0, {})
    pd.read_csv(sweep / "rift" / "metrics.csv").drop(columns=["UC", "seed"]).to_csv(sweep / "rift" / "metrics.csv")
    make_run(sweep / "ppo", "ppo", "ppo", "aligned", "stepwise", 0)  # a sweep job that failed: FAILED, no metrics
    (sweep / "ppo" / "FAILED").write_text("Traceback (most recent call last):\n  ...\nValueError: boom\n")
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="forsim.tables"):
        report = make_tables([sweep], figures=False, curves=False)
    assert "rift seed 0: metrics.csv lacks the column(s) UC, seed" in caplog.text
    assert "ppo seed 0: failed: ValueError: boom" in caplog.text
    assert cells(report.markdown, "RIFT-Pluto")[2:] == ["—"] * N_I
    results = pd.read_csv(sweep / "results.csv").set_index("path")
    assert results.loc[str(sweep / "garbage"), "status"] == "skipped"
    assert results.loc[str(sweep / "rift"), "status"] == "failed"


# --- the metric registry ---------------------------------------------------------------------------


def test_a_new_metric_is_one_function_and_one_entry(tmp_path, monkeypatch):
    from omegaconf import OmegaConf

    from forsim import metrics
    from forsim.evaluate import write_metrics

    from .test_metrics import CFG, track

    def fast_share(ctx: metrics.MetricContext) -> float:  # [%] CBV ticks above a threshold speed
        return 100.0 * float((ctx.cbv.speed > float(ctx.section("throwaway")["speed"])).mean())

    entry = metrics.Metric("FAST", "down", "%", 1, "Reward", fast_share, {"I": 11})
    monkeypatch.setattr(metrics.definitions, "REGISTRY", [*metrics.REGISTRY, entry])
    cfg = OmegaConf.create({"metrics": {**CFG, "throwaway": {"speed": 15.0}}, "experiment": None,
                            "algo": {"name": "il"}, "rollout": {"name": "aligned"}, "others": {"name": "stepwise"},
                            "demos": {"name": "human"}, "env": {"name": "highway"}, "budget": {"name": "tiny"},
                            "seed": 0})
    speed = np.r_[np.full(10, 10.0), np.full(10, 20.0)]  # half the CBV ticks above 15 m/s
    log = pd.concat([track(0, "av", np.arange(20.0) - 50), track(1, "cbv", np.cumsum(speed) * 0.1, speed=speed),
                     track(2, "background", np.arange(20.0), y=4.0)])
    run = tmp_path / "sweep" / "algo=il"
    run.mkdir(parents=True)
    values = write_metrics(run, log, cfg)
    assert values["FAST"] == 50.0
    written = pd.read_csv(run / "metrics.csv")
    assert tuple(written.columns) == (*metric_keys()[:-1], "FAST", *IDENTITY)
    assert written.FAST[0] == 50.0 and written.algo[0] == "il" and written.experiment.isna()[0]

    report = make_tables([tmp_path / "sweep"], tmp_path / "out", figures=True, curves=False)
    header = next(x for x in report.markdown.splitlines() if x.startswith("| Method |"))
    assert header.rstrip(" |").endswith("UC ↓ | R ↑ | FAST ↓")
    assert cells(report.markdown, "Pluto")[-1] == "**50.0**"
    tex = (tmp_path / "out" / "tables.tex").read_text()
    assert r"& R $\uparrow$ & FAST $\downarrow$ \\" in tex
    assert r"\multicolumn{2}{c}{\textbf{Reward}}" in tex and r"\cmidrule(lr){12-13}" in tex
    assert (tmp_path / "out" / "bars_table_I.png").exists()


# --- bootstrap intervals and paired differences -------------------------------------------------------


def test_a_constant_sample_has_a_zero_width_interval_at_its_value():
    from forsim.tables.stats import mean_over_seeds, single_ratio

    e = mean_over_seeds([np.array([[6.0, 3.0]] * 4), np.array([[2.0, 1.0]] * 7)], single_ratio)
    assert (e.value, e.low, e.high, e.seeds, e.episodes) == (2.0, 2.0, 2.0, 2, 11)


def test_the_interval_of_a_ratio_of_sums_by_enumeration():
    import itertools

    from forsim.tables.stats import mean_over_seeds, single_ratio

    # One seed, three episodes (numerator, denominator) with ratios 1, 2, 3. Of the 27 equally likely
    # resamples the ratio of summed parts is smallest (1) for (e0, e0, e0) and largest (3) for (e2, e2,
    # e2), each with probability 1/27 > 2.5 %: the 2.5 % and 97.5 % quantiles are exactly 1 and 3.
    episodes = np.array([[1.0, 1.0], [4.0, 2.0], [9.0, 3.0]])
    ratios = sorted(episodes[list(i), 0].sum() / episodes[list(i), 1].sum()
                    for i in itertools.product(range(3), repeat=3))
    assert ratios[0] == 1.0 and ratios[-1] == 3.0 and ratios[1] > 1.0 and ratios[-2] < 3.0
    e = mean_over_seeds([episodes], single_ratio)
    assert e.value == pytest.approx(14.0 / 6.0)
    assert (e.low, e.high) == (1.0, 3.0)
    # A second, constant seed (value 5) is averaged in: the interval is (5 + [1, 3]) / 2.
    e = mean_over_seeds([episodes, np.array([[5.0, 1.0]] * 3)], single_ratio)
    assert (e.low, e.high) == (3.0, 4.0) and e.value == pytest.approx((14.0 / 6.0 + 5.0) / 2)


def test_a_large_sample_interval_is_the_normal_approximation():
    from forsim.tables.stats import mean_over_seeds, single_ratio

    # 400 episodes: collisions ~ Poisson(0.5) over distances ~ U(200, 800) m. The ratio estimator's
    # standard error (delta method) is sqrt(sum (x - R y)^2) / sum y.
    rng = np.random.default_rng(3)
    x, y = rng.poisson(0.5, 400).astype(float), rng.uniform(200.0, 800.0, 400)
    ratio = x.sum() / y.sum()
    se = np.sqrt(((x - ratio * y) ** 2).sum()) / y.sum()
    e = mean_over_seeds([np.stack([x, y], 1)], single_ratio)
    assert e.value == pytest.approx(ratio)
    assert e.low == pytest.approx(ratio - 1.96 * se, rel=0.05)
    assert e.high == pytest.approx(ratio + 1.96 * se, rel=0.05)


def test_a_seed_with_one_episode_gets_no_interval():
    from forsim.tables.stats import mean_over_seeds, single_ratio

    e = mean_over_seeds([np.array([[1.0, 1.0], [3.0, 1.0]]), np.array([[2.0, 1.0]])], single_ratio)
    assert e.value == pytest.approx(2.0) and not e.has_interval and "fewer than 2 episodes" in e.reason


def write_episodes(folder, seeds, values):
    """``episode_metrics.csv`` of a hand-made run: one row per evaluation episode seed; a metric's
    per-episode value from ``values`` (metric -> list, default BASE's) and, for a ratio metric, parts
    (value, 1) with scale 1, so that the run's value is the mean over its episodes. Returns those means."""
    from forsim.metrics import REGISTRY, episode_columns

    frame = pd.DataFrame({"episode": range(len(seeds)), "seed": seeds})
    for m in REGISTRY:
        frame[m.key] = np.asarray(values.get(m.key, [BASE[m.key]] * len(seeds)), dtype=float)
        if m.parts is not None:
            num, den, scale = m.part_columns
            frame[num], frame[den], frame[scale] = frame[m.key], 1.0, 1.0
    frame[list(episode_columns())].to_csv(folder / "episode_metrics.csv", index=False)
    return {m.key: float(frame[m.key].mean()) for m in REGISTRY}


def make_run_with_episodes(folder, algo, rollout, others, seed, values, seeds=None, budget="small", config=None):
    """A finished run (``make_run``, ``config`` its extra config keys) whose metrics.csv holds the means of its
    episodes (``write_episodes``; the evaluation episode seeds ``seeds``, default 100 x seed + 0, 1, ...)."""
    n = len(next(iter(values.values())))
    seeds = [100 * seed + k for k in range(n)] if seeds is None else seeds
    make_run(folder, None, algo, rollout, others, seed, {}, budget, config=config)
    metrics = write_episodes(folder, seeds, values)
    pd.DataFrame([{**metrics, "experiment": None, "algo": algo, "rollout": rollout, "others": others,
                   "demos": "human", "env": "highway", "budget": budget, "seed": seed}]).to_csv(
        folder / "metrics.csv", index=False)


def test_paired_differences_are_row_minus_baseline_over_the_same_episodes(tmp_path):
    # IL and RIFT, two seeds of four evaluation episodes. RIFT's RP is IL's + 1 on every paired episode,
    # its R one more on some and one less on others. Each run also has an episode the other lacks
    # (seed 99 / 98) with values far off: not paired, not used.
    sweep = tmp_path / "sweep"
    rp = {0: [500.0, 640.0, 420.0, 700.0], 1: [300.0, 910.0, 650.0, 580.0]}
    for seed in (0, 1):
        seeds = [100 * seed + k for k in range(4)]
        make_run_with_episodes(sweep / f"il{seed}", "il", "aligned", "stepwise", seed,
                               {"RP": rp[seed] + [9000.0], "R": [2.0, 4.0, 6.0, 8.0, -50.0]}, seeds + [99])
        make_run_with_episodes(sweep / f"rift{seed}", "rift", "trajectory_tracking", "constant_action", seed,
                               {"RP": [v + 1.0 for v in rp[seed]] + [-9000.0], "R": [3.0, 3.0, 7.0, 7.0, 50.0]},
                               seeds + [98])
    report = make_tables([sweep], figures=False, curves=False, tables=["I"], baseline="il")
    paired = pd.read_csv(sweep / "paired.csv").set_index(["row", "metric"])
    rp_diff = paired.loc[("rift", "RP")]
    assert (rp_diff.difference, rp_diff.ci_low, rp_diff.ci_high) == (1.0, 1.0, 1.0)
    assert rp_diff.excludes_zero and rp_diff.pairs == 8 and rp_diff.seeds == 2
    r_diff = paired.loc[("rift", "R")]
    assert r_diff.difference == 0.0 and r_diff.ci_low < 0 < r_diff.ci_high and not r_diff.excludes_zero
    md = report.markdown
    assert "### Paired differences vs Pluto: Table I" in md
    line = cells(md.split("### Paired differences")[1], "RIFT-Pluto")
    assert line[1 + metric_keys().index("RP")] == "+1.00 [+1.00, +1.00]*"
    assert line[1 + metric_keys().index("S-SW")] == "+0.000"  # no parts: the difference of metrics.csv values
    assert "Paired differences vs Pluto" in (sweep / "tables.tex").read_text()

    # The cells carry the bootstrap interval over episodes within seeds (here the extra episode counts).
    rift_cell = cells(md, "RIFT-Pluto")[2 + metric_keys().index("R")]
    assert rift_cell.startswith("**14.00** ± 0.00 [")  # (3 + 3 + 7 + 7 + 50) / 5 in both seeds
    tidy = pd.read_csv(sweep / "tables.csv").set_index(["row", "metric"])
    assert tidy.loc[("rift", "R"), "episodes"] == 10 and tidy.loc[("rift", "R"), "ci_low"] < 14.0
    assert tidy.loc[("rift", "S-SW"), "no_interval"].startswith("S-SW is not a ratio")

    # Against the default baseline (rift) the difference flips sign; a baseline without runs has no view.
    report = make_tables([sweep], figures=False, curves=False, tables=["I"])
    assert pd.read_csv(sweep / "paired.csv").set_index(["row", "metric"]).loc[("il", "RP"), "difference"] == -1.0
    report = make_tables([sweep], figures=False, curves=False, tables=["I"], baseline="forsim")
    assert "No paired view: the baseline row forsim has no run." in report.markdown


def test_a_mismatched_episode_seed_is_not_paired():
    from forsim.metrics import get_metric
    from forsim.tables.runs import Run
    from forsim.tables.stats import paired_difference

    def run(seeds, values):
        frame = pd.DataFrame({"seed": seeds, "RP.distance_m": values, "RP.episodes": 1.0, "RP.scale": 1.0})
        return Run(Path("x"), "ok", seed=0, metrics={"RP": float(np.mean(values))}, episodes=frame)

    a = run([1, 2, 3, 4], [10.0, 20.0, 30.0, 40.0])
    b = run([2, 3, 4, 5], [21.0, 31.0, 41.0, 0.0])  # seed 5 has no partner, nor has a's seed 1
    e = paired_difference({0: b}, {0: a}, get_metric("RP"))
    assert (e.value, e.low, e.high, e.episodes) == (1.0, 1.0, 1.0, 3)
    assert paired_difference({0: a}, {0: b}, get_metric("RP")).value == -1.0
    # No episode in common: nothing to pair.
    e = paired_difference({0: run([7, 8], [1.0, 2.0])}, {0: a}, get_metric("RP"))
    assert math.isnan(e.value) and "no evaluation episode seed in common" in e.reason


def test_a_run_without_episode_metrics_gets_no_interval_and_a_warning(sweeps, caplog):
    main_sweep, _, out = sweeps
    with caplog.at_level(logging.WARNING, logger="forsim.tables"):
        report = make_tables([main_sweep], out, figures=False, curves=False)
    assert ("rift: no bootstrap interval for CPK, RP, 2D-TTC, ACT, ORR, UC, R: no episode data (seed 0: no "
            "episode_metrics.csv" in caplog.text)
    assert cells(report.markdown, "RIFT-Pluto")[2 + metric_keys().index("CPK")] == "<u>6.00</u> ± 2.00"
    view = report.views[0]
    assert view.baseline == "rift" and view.cells["il"]["CPK"].value == pytest.approx(2.0)
    assert not view.cells["il"]["CPK"].has_interval


def test_a_damaged_episode_metrics_csv_is_named_and_an_unknown_baseline_refused(tmp_path, caplog):
    sweep = tmp_path / "sweep"
    for seed in (0, 1):
        make_run_with_episodes(sweep / f"il{seed}", "il", "aligned", "stepwise", seed, {"CPK": [1.0, 2.0, 3.0]})
    frame = pd.read_csv(sweep / "il1" / "episode_metrics.csv")
    frame.assign(seed=7).to_csv(sweep / "il1" / "episode_metrics.csv", index=False)
    with caplog.at_level(logging.WARNING, logger="forsim.tables"):
        report = make_tables([sweep], figures=False, curves=False)
    assert ("il: no bootstrap interval for CPK, RP, 2D-TTC, ACT, ORR, UC, R: no episode data (seed 1: "
            "episode_metrics.csv repeats an episode seed" in caplog.text)
    assert cells(report.markdown, "Pluto")[2 + metric_keys().index("CPK")] == "**2.00** ± 0.00"
    with pytest.raises(SystemExit):
        main([str(sweep), "--baseline", "nonesuch"])
