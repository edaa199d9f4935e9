"""The fast tier's one whole run: the main job (ForSim: rift + aligned + stepwise) at ``budget=tiny``, in-process,
in the session's cache (its driving logs and pre-training are the session fixtures'). The command line around
``run_in_folder`` is the slow tier's (tests/test_rundir.py)."""

from __future__ import annotations

import math

import pandas as pd
import pytest

from forsim.evallog import read_eval_log
from forsim.metrics import metrics_csv_columns
from forsim.rows import run_identity
from forsim.run import run_in_folder

from .conftest import compose_cfg


def test_the_main_job_runs_tiny_in_process_and_writes_its_folder(cache_dir, tiny_pretrained, tmp_path):
    cfg = compose_cfg("budget=tiny", f"cache_dir={cache_dir}")
    assert (cfg.algo.name, cfg.rollout.name, cfg.others.name) == ("rift", "aligned", "stepwise")
    evaluation = run_in_folder(cfg, tmp_path)

    metrics = pd.read_csv(tmp_path / "metrics.csv")
    assert tuple(metrics.columns) == metrics_csv_columns() and len(metrics) == 1
    row = metrics.iloc[0]
    for key, value in run_identity(cfg).items():  # what ran, as the tables read it
        assert row[key] == value or (pd.isna(row[key]) and value is None), key
    for key in ("CPK", "RP", "R"):  # defined on any run with CBVs: the evaluation drove some
        assert math.isfinite(row[key]) and row[key] == evaluation[key], key
    assert len(read_eval_log(tmp_path)) > 0
    episodes = pd.read_csv(tmp_path / "episode_metrics.csv")
    assert len(episodes) == cfg.budget.eval.episodes == 2  # world=auto took the batched world (tiny: 2 episodes there)
    assert (tmp_path / "finetune.pt").exists() and (tmp_path / "training_curves.png").exists()
    # RIFT's protocol (schedule=rift): iteration 1's mean rate is the mean of its 16 passes' warm-up cosine
    lr = pd.read_csv(tmp_path / "finetune" / "scalars" / "lr.csv", header=None)
    peak, floor = 1e-4, 0.9e-4
    passes = [peak * (e + 1) / 3 if e < 3 else floor + (peak - floor) * (1 + math.cos(math.pi * (e - 3) / 13)) / 2
              for e in range(cfg.algo.epochs)]
    assert lr.iloc[0, 1] == pytest.approx(sum(passes) / len(passes), rel=1e-6)
    assert run_in_folder(cfg, tmp_path) == {}  # a complete folder is reported complete, not run again
