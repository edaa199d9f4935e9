"""Experiment presets and sweeps: they compose, run through joblib and submitit_local, skip finished runs."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from omegaconf import OmegaConf

from forsim.config import compose, group_choices, register, sweep_names
from forsim.rows import ROWS, presets_of, row_of, run_identity

from .conftest import compose_cfg


def test_every_preset_file_is_a_row_preset():
    """Each preset runs at least one row, and each row's preset exists: one registry (forsim.rows)."""
    files = group_choices("experiment")
    assert files == sorted({r.preset for r in ROWS})


@pytest.mark.parametrize("row", ROWS, ids=lambda r: f"{r.table}:{r.key}")
def test_row_preset_selects_the_row_choices(row):
    cfg = compose_cfg(f"experiment={row.preset}")
    assert cfg.experiment == row.preset
    identity = run_identity(cfg)
    assert row.matches(identity)
    assert row_of(row.table, identity) == row


def test_identical_rows_share_one_preset():
    by_choices: dict = {}
    for r in ROWS:
        by_choices.setdefault(tuple(sorted(r.choices.items())), set()).add(r.preset)
    assert all(len(p) == 1 for p in by_choices.values())
    forsim = {"algo": "rift", "rollout": "aligned", "others": "stepwise", "demos": "human"}
    assert row_of("II", forsim).preset == "forsim" and row_of("III", forsim).preset == "forsim"
    assert row_of("I", {**forsim, "demos": "matched"}) is None  # the logs are part of what ran


def cli(*args: str, cwd: Path, timeout: int = 600) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "forsim.run", *args], cwd=cwd, capture_output=True, text=True,
                          timeout=timeout)


ALL = ["I", "II", "III"]


@pytest.mark.parametrize(("sweep", "presets"), [
    ("main", presets_of(["I"])), ("center", presets_of(["II"])), ("others", presets_of(["III"])),
    ("ablations", presets_of(ALL, ablation=True)), ("all", presets_of(ALL) + presets_of(ALL, ablation=True))])
def test_sweep_composes(sweep, presets):
    """In-process: the sweep's parameters are its tables' presets x 3 seeds (each preset composes:
    test_row_preset_selects_the_row_choices)."""
    params = compose([f"sweep={sweep}"], return_hydra_config=True).hydra.sweeper.params
    _assert_presets_x_3_seeds(params, presets)


def _assert_presets_x_3_seeds(params, presets) -> None:
    n = 1
    for value in params.values():
        n *= len(str(value).split(","))
    assert str(params.experiment).split(",") == presets
    assert n == 3 * len(presets)


@pytest.mark.slow
def test_the_command_line_prints_a_sweeps_parameters(tmp_path):
    res = cli("sweep=main", "--cfg", "hydra", cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    register()  # the printed config keeps ${forsim.presets:I}: forsim's resolvers read it
    _assert_presets_x_3_seeds(OmegaConf.create(res.stdout).hydra.sweeper.params, presets_of(["I"]))


@pytest.mark.slow
@pytest.mark.parametrize("launcher", ["joblib", "submitit_local"])
def test_two_job_tiny_sweep_runs_and_rerun_skips_finished(launcher, tmp_path, cache_dir):
    """Two jobs of a sweep run side by side and a rerun skips them; under joblib a third job (seed=-1) fails its
    config check without stopping the others, and the sweep exits non-zero, each time."""
    seeds = "-1,0,1" if launcher == "joblib" else "0,1"
    args = ["-m", "sweep=main", "budget=tiny", f"cache_dir={cache_dir}", "hydra.sweep.dir=sweep", "experiment=il",
            f"seed={seeds}", f"hydra/launcher={launcher}"]
    if launcher == "submitit_local":
        args.append("hydra.launcher.timeout_min=10")
    failing = launcher == "joblib"
    res = cli(*args, cwd=tmp_path)
    if failing:
        assert res.returncode == 1 and "1 job(s) failed" in res.stderr, res.stderr[-3000:]
        assert (tmp_path / "sweep" / "budget=tiny,experiment=il,seed=-1" / "FAILED").exists()
    else:
        assert res.returncode == 0, res.stderr[-3000:]
    runs = sorted(p for p in (tmp_path / "sweep").iterdir() if p.is_dir() and not p.name.startswith(".")
                  and not p.name.endswith("seed=-1"))
    assert [p.name for p in runs] == ["budget=tiny,experiment=il,seed=0", "budget=tiny,experiment=il,seed=1"]
    for run in runs:
        assert (run / "metrics.csv").exists() and (run / ".hydra" / "config.yaml").exists()
    if failing:
        again = cli(*args, cwd=tmp_path)
        assert again.returncode == 1
        logs = {run: (run / "run.log").read_text() for run in runs}
        assert (again.stdout + again.stderr).count("already complete") == 2  # said on the console
        assert all("already complete" not in text for text in logs.values())  # a complete run's log is untouched


def test_every_sweep_file_is_tested():
    assert sweep_names() == ["ablations", "all", "center", "main", "others"]
