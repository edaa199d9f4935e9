"""forsim's thread policy (forsim.threads) and its benchmark (python -m forsim.bench threads): what a user relies
on, no timings (the machine is shared)."""

from __future__ import annotations

import argparse
import csv
import os
import subprocess
import sys

import pytest
import torch

from forsim.threads import ENV_POLICY, OPT_OUT, apply_env_policy, default_threads, set_threads

POLICY_VARS = ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT", OPT_OUT)


def fresh_python(code: str, **env: str) -> subprocess.CompletedProcess:
    """``python -c code`` in a fresh process whose environment has none of the policy's variables, plus ``env``."""
    base = {k: v for k, v in os.environ.items() if k not in POLICY_VARS}
    return subprocess.run([sys.executable, "-c", code], env={**base, **env}, capture_output=True, text=True,
                          timeout=120, check=True)


def test_the_policy_sets_only_what_is_unset_and_a_users_value_wins():
    env = {}
    assert apply_env_policy(env) == ENV_POLICY and env == ENV_POLICY
    env = {"OMP_WAIT_POLICY": "ACTIVE"}
    assert apply_env_policy(env) == {} and env == {"OMP_WAIT_POLICY": "ACTIVE"}
    env = {"GOMP_SPINCOUNT": "10000"}  # a spin count of the user's: libgomp's wait is theirs to choose
    assert apply_env_policy(env) == {} and env == {"GOMP_SPINCOUNT": "10000"}
    env = {OPT_OUT: "off"}
    assert apply_env_policy(env) == {} and env == {OPT_OUT: "off"}


def test_importing_forsim_puts_the_wait_policy_in_the_environment_before_torch_is_imported():
    out = fresh_python("import sys, os, forsim; print(os.environ.get('OMP_WAIT_POLICY'), 'torch' in sys.modules)")
    assert out.stdout.split() == [ENV_POLICY["OMP_WAIT_POLICY"], "False"]
    mine = fresh_python("import os, forsim; print(os.environ.get('OMP_WAIT_POLICY'))", OMP_WAIT_POLICY="ACTIVE")
    assert mine.stdout.strip() == "ACTIVE"


def test_torch_imported_before_forsim_is_said_once_at_info_level_when_logging_is_on():
    # as under Hydra: logging is configured after the imports, then a run sets its threads
    code = ("import logging, torch, forsim\n"
            "from forsim.threads import set_threads\n"
            "logging.basicConfig(level=logging.INFO, format='%(levelname)s %(message)s')\n"
            "set_threads(1); set_threads(1)\n")
    err = fresh_python(code).stderr
    assert err.count("torch was imported before forsim") == 1
    assert "INFO torch was imported before forsim" in err


@pytest.mark.parametrize("bad", [0, -2, 1.5, "2", True])
def test_set_threads_rejects_a_bad_value_naming_the_fix(bad):
    with pytest.raises(ValueError, match=r"must be a whole number >= 1 .* or None \(null in the config\)"):
        set_threads(bad)


def test_set_threads_none_is_the_policys_default_at_most_the_cores_this_process_may_use(monkeypatch):
    before = torch.get_num_threads()
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    try:
        assert set_threads(None) == default_threads() == torch.get_num_threads()
        assert 1 <= default_threads() <= len(os.sched_getaffinity(0))
        assert set_threads(1) == 1 == torch.get_num_threads()
        monkeypatch.setenv("OMP_NUM_THREADS", "3")  # the user's number wins
        assert set_threads(None) == 3 == torch.get_num_threads()
    finally:
        torch.set_num_threads(before)


@pytest.mark.slow
def test_the_bench_times_a_policy_alone_and_beside_a_competitor_and_writes_its_columns(tmp_path, capsys):
    from forsim.bench import threads as bench

    p = argparse.ArgumentParser()
    bench.add_arguments(p)
    args = p.parse_args(["--workload", "matmul", "--seconds", "0.05", "--policies", "forsim", "--competitors", "busy",
                         "--retries", "0", "--out", str(tmp_path / "threads.csv")])
    rows = bench.run(args)
    assert [(r["policy"], r["competitor"]) for r in rows] == [("forsim", "alone"), ("forsim", "busy")]
    alone, beside = rows
    assert alone["env"] == ",".join(f"{k}={v}" for k, v in ENV_POLICY.items())  # the child's import applied it
    assert alone["vs_alone"] == 1.0 and beside["competitor_cores"] > 0 and beside["steps"] >= 1
    assert "x default alone" in capsys.readouterr().out
    with open(tmp_path / "threads.csv") as f:
        table = list(csv.DictReader(f))
    assert tuple(table[0]) == bench.COLUMNS and len(table) == 2


def test_the_benchs_default_is_libgomps_defaults_whatever_the_shell_set(monkeypatch):
    from forsim.bench.threads import _env

    monkeypatch.setenv("OMP_WAIT_POLICY", "PASSIVE")
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    env = _env("default")
    assert env[OPT_OUT] == "off" and "OMP_WAIT_POLICY" not in env and "OMP_NUM_THREADS" not in env
    assert "OMP_WAIT_POLICY" not in _env("forsim") and OPT_OUT not in _env("forsim")  # the child's import sets it
