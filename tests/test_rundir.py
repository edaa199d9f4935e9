"""Run folders that cannot lie: provenance, one process per folder, completion, leftovers, early errors."""

from __future__ import annotations

import errno
import hashlib
import os
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import pandas as pd
import pytest
import torch

from forsim.cache import OutOfSpaceError, atomic_write
from forsim.rundir import PID, RunFolderBusy, config_differences, is_complete, open_run


def cli(*args: str, cwd: Path, timeout: int = 600) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "forsim.run", *args], cwd=cwd, capture_output=True, text=True,
                          timeout=timeout)


def snapshot(folder: Path) -> dict[str, str]:
    """Every file below ``folder`` (hidden ones included) with the hash of its bytes."""
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def finished_il(tmp_path_factory, cache_dir):
    """A finished ``algo=il budget=tiny`` run folder (the cheapest complete run)."""
    cwd = tmp_path_factory.mktemp("finished")
    res = cli("algo=il", "budget=tiny", f"cache_dir={cache_dir}", "hydra.run.dir=run", cwd=cwd)
    assert res.returncode == 0, res.stderr[-3000:]
    return cwd


def copy_of(src: Path, dst: Path) -> Path:
    import shutil

    shutil.copytree(src / "run", dst / "run")
    return dst


@pytest.mark.slow
def test_a_finished_folder_refuses_another_config_and_stays_as_it_was(finished_il, cache_dir, tmp_path):
    cwd = copy_of(finished_il, tmp_path)
    before = snapshot(cwd / "run")
    res = cli("algo=ppo", "budget=tiny", f"cache_dir={cache_dir}", "hydra.run.dir=run", cwd=cwd)
    assert res.returncode == 1
    out = res.stdout + res.stderr
    assert "holds a run with another config" in out and "algo.name: 'il' (recorded) != 'ppo'" in out
    assert snapshot(cwd / "run") == before  # .hydra/ and run.log included: the folder is untouched
    # A bad value is rejected before the folder is touched too.
    res = cli("algo=il", "budget=tiny", "model.horizon=0", f"cache_dir={cache_dir}", "hydra.run.dir=run", cwd=cwd)
    assert res.returncode == 2 and "model.horizon=0 must be a whole number (>= 1)" in res.stdout + res.stderr
    assert snapshot(cwd / "run") == before


@pytest.mark.slow
def test_the_same_config_is_reported_complete(finished_il, cache_dir, tmp_path):
    cwd = copy_of(finished_il, tmp_path)
    metrics = (cwd / "run" / "metrics.csv").read_bytes()
    res = cli("algo=il", "budget=tiny", f"cache_dir={cache_dir}", "hydra.run.dir=run", cwd=cwd)
    assert res.returncode == 0 and "already complete" in res.stdout
    assert (cwd / "run" / "metrics.csv").read_bytes() == metrics
    assert not list((cwd / "run").glob(".hydra-pending-*"))


@pytest.mark.slow
def test_an_unfinished_folder_refuses_another_config(finished_il, cache_dir, tmp_path):
    cwd = copy_of(finished_il, tmp_path)
    run = cwd / "run"
    (run / "metrics.csv").unlink()  # unfinished: its config, log and evaluation files, no metrics
    before = snapshot(run)
    res = cli("algo=rift", "budget=tiny", f"cache_dir={cache_dir}", "hydra.run.dir=run", cwd=cwd)
    assert res.returncode == 1 and "algo.name: 'il' (recorded) != 'rift'" in res.stdout + res.stderr
    assert snapshot(run) == before


@pytest.mark.slow
def test_an_empty_metrics_file_is_not_complete(finished_il, cache_dir, tmp_path):
    cwd = copy_of(finished_il, tmp_path)
    good = pd.read_csv(cwd / "run" / "metrics.csv")
    (cwd / "run" / "metrics.csv").write_text("")
    assert is_complete(cwd / "run", ["CPK"], ["algo"])[0] is False
    res = cli("algo=il", "budget=tiny", f"cache_dir={cache_dir}", "hydra.run.dir=run", cwd=cwd)
    assert res.returncode == 0, res.stderr[-3000:]
    assert "not complete, recomputing" in res.stdout
    pd.testing.assert_frame_equal(pd.read_csv(cwd / "run" / "metrics.csv"), good)


def test_is_complete_names_what_is_missing(tmp_path):
    assert is_complete(tmp_path, ["CPK"], ["algo"]) == (False, "")
    (tmp_path / "metrics.csv").write_text("CPK,RP\n0.1,3\n")
    ok, why = is_complete(tmp_path, ["CPK", "RP"], ["algo", "seed"])
    assert not ok and "lacks the columns algo, seed" in why
    (tmp_path / "metrics.csv").write_text("CPK,algo\n0.1,il\n")
    assert is_complete(tmp_path, ["CPK"], ["algo"]) == (True, "")


@pytest.mark.slow
def test_two_processes_on_one_folder(tmp_path, cache_dir):
    run = tmp_path / "run"
    with open_run(run, log_file=False):
        res = cli("algo=il", "budget=tiny", f"cache_dir={cache_dir}", "hydra.run.dir=run", cwd=tmp_path, timeout=120)
        assert res.returncode == 1
        assert f"run folder {run} is in use by process {os.getpid()}" in res.stdout + res.stderr
        assert not (run / "metrics.csv").exists()
        with pytest.raises(RunFolderBusy, match=str(os.getpid())):  # in-process too
            with open_run(run, log_file=False):
                pass
    # Released on exit: the folder can be held again (and a folder left empty is removed).
    assert not run.exists()
    with open_run(run, log_file=False):
        assert (run / PID).read_text().strip() == str(os.getpid())


def test_a_dead_holder_is_taken_over_with_a_warning(tmp_path, caplog):
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    run = tmp_path / "run"
    run.mkdir()
    (run / PID).write_text(f"{dead.pid}\n")  # SIGKILLed holder: its pid file stays, its lock is gone
    with caplog.at_level("WARNING"), open_run(run, log_file=False):
        assert (run / PID).read_text().strip() == str(os.getpid())
    assert f"taking over the lock of process {dead.pid}" in caplog.text


@pytest.mark.slow
def test_failed_then_fixed_sweep_job_and_the_sweep_exit_code(tmp_path, cache_dir):
    args = ["-m", "algo=il", "budget=tiny", f"cache_dir={cache_dir}", "hydra.sweep.dir=sweep",
            "hydra.sweep.subdir=job${hydra.job.num}", "seed=-1,0", "hydra/launcher=basic"]
    res = cli(*args, cwd=tmp_path)
    assert res.returncode == 1  # one job failed: the sweep says so
    assert "1 job(s) failed" in res.stderr and "job0" in res.stderr and "seed=-1" in res.stderr
    assert (tmp_path / "sweep" / "job0" / "FAILED").exists()
    assert (tmp_path / "sweep" / "job1" / "metrics.csv").exists()
    fixed = cli(*[a.replace("seed=-1,0", "seed=0") for a in args], cwd=tmp_path)
    assert fixed.returncode == 0, fixed.stderr[-3000:]
    assert not (tmp_path / "sweep" / "job0" / "FAILED").exists()
    assert (tmp_path / "sweep" / "job0" / "metrics.csv").exists()


@pytest.mark.parametrize(("override", "message"), [
    ("seed=-5", "seed=-5 must be a whole number (>= 0, <= 9_223_372_036_853)"),
    ("pretrain_checkpoint=/no/such/file.pt", "pretrain_checkpoint=/no/such/file.pt: no such file"),
    ("+budget.finetune.nonsense=1", "budget.finetune.nonsense: added with '+', but no code reads it"),
])
@pytest.mark.slow
def test_bad_values_exit_2_before_any_stage(override, message, tmp_path, cache_dir):
    res = cli("algo=il", "budget=tiny", override, f"cache_dir={cache_dir}", "hydra.run.dir=run", cwd=tmp_path,
              timeout=120)
    out = res.stdout + res.stderr
    assert res.returncode == 2 and message in out
    assert "stage demos" not in out and not (tmp_path / "run").exists()


@pytest.mark.parametrize(("args", "missing", "listed"), [
    (["experiment=no_such_preset"], "experiment/no_such_preset", "forsim"),
    (["-m", "sweep=no_such_sweep"], "sweep/no_such_sweep", "main"),
])
@pytest.mark.slow
def test_unknown_presets_and_sweeps_list_the_valid_ones(args, missing, listed, tmp_path):
    res = cli(*args, cwd=tmp_path, timeout=120)
    assert res.returncode != 0
    assert f"Could not find '{missing}'" in res.stderr and f"\t{listed}\n" in res.stderr


def test_a_full_disk_is_named_and_loses_nothing(tmp_path, monkeypatch):
    path = tmp_path / "finetune.pt"
    path.write_bytes(b"the last good checkpoint")

    def full(_):
        raise OSError(errno.ENOSPC, "No space left on device")

    with pytest.raises(OutOfSpaceError, match=f"disk full while writing {path}; nothing complete was lost"):
        atomic_write(path, full)
    assert path.read_bytes() == b"the last good checkpoint" and [p.name for p in tmp_path.iterdir()] == [path.name]

    # torch.save reports a full disk without an errno; low free space identifies it.
    import forsim.cache as cache

    monkeypatch.setattr(cache.shutil, "disk_usage", lambda _: SimpleNamespace(free=1024))

    def torch_full(p):
        raise RuntimeError("[enforce fail at inline_container.cc:672] . unexpected pos 64 vs 0")

    with pytest.raises(OutOfSpaceError, match="disk full while writing"):
        atomic_write(path, torch_full)
    assert path.read_bytes() == b"the last good checkpoint"


@pytest.mark.slow
def test_a_full_disk_during_a_run_exits_with_the_message(tmp_path, cache_dir):
    """The CLI turns a full disk into a one-line error naming the file (exit 1), not a traceback."""
    script = tmp_path / "full.py"
    script.write_text(
        "import errno, sys\n"
        "import forsim.cache as cache\n"
        "real = cache.atomic_write\n"
        "def write(path, fn):\n"
        "    if str(path).endswith('metrics.csv'):\n"
        "        return real(path, lambda p: (_ for _ in ()).throw(OSError(errno.ENOSPC, 'No space left')))\n"
        "    return real(path, fn)\n"
        "cache.atomic_write = write\n"
        "import forsim.evaluate\n"
        "forsim.evaluate.atomic_write = write\n"
        "from forsim.run import main\n"
        "sys.argv = ['forsim.run'] + sys.argv[1:]\n"
        "main()\n")
    res = subprocess.run([sys.executable, str(script), "algo=il", "budget=tiny", f"cache_dir={cache_dir}",
                          "hydra.run.dir=run"], cwd=tmp_path, capture_output=True, text=True, timeout=600)
    out = res.stdout + res.stderr
    assert res.returncode == 1 and "disk full while writing" in out and "metrics.csv" in out
    assert "Traceback" not in out
    assert (tmp_path / "run" / "eval_log.parquet").exists() and not (tmp_path / "run" / "metrics.csv").exists()


def test_config_differences_lead_with_the_choices():
    a = {"algo": {"name": "rift", "lr": 1.0}, "threads": 1, "seed": 0}
    b = {"algo": {"name": "ppo", "lr": 2.0}, "threads": 2, "seed": 0}
    assert config_differences(a, b) == ["algo.name: 'rift' (recorded) != 'ppo' (this command)",
                                        "algo.lr: 1.0 (recorded) != 2.0 (this command)"]


@pytest.mark.slow
def test_a_fresh_start_drops_a_killed_attempts_scalars(cache_dir, tiny_pretrained, tmp_path):
    from forsim.finetune import FineTuner

    from .conftest import compose_cfg

    cfg = compose_cfg("budget=tiny", f"cache_dir={cache_dir}", "algo=sft")
    scalars = tmp_path / "finetune" / "scalars"
    scalars.mkdir(parents=True)
    (scalars / "rows.csv").write_text("1,99.0\n")  # an attempt killed before its first checkpoint
    torch.manual_seed(0)
    FineTuner(cfg, tiny_pretrained, tmp_path, progress=False).run()
    text = (scalars / "rows.csv").read_bytes()
    assert text.count(b"\n") == 1 and b"\r" not in text and not text.startswith(b"1,99.0")


@pytest.mark.slow
def test_a_value_torch_would_refuse_leaves_no_folder(tmp_path, cache_dir):
    """threads=-2 used to fail inside torch after the folder was made (.hydra/, .run.lock, run.log left)."""
    res = cli("algo=il", "budget=tiny", "threads=-2", f"cache_dir={cache_dir}", "hydra.run.dir=run", cwd=tmp_path,
              timeout=120)
    assert res.returncode == 2 and "threads=-2 must be a whole number (>= 1)" in res.stdout + res.stderr
    assert not (tmp_path / "run").exists()


@pytest.mark.slow
def test_an_unwritable_run_folder_is_one_line_naming_it(tmp_path):
    (tmp_path / "file").write_text("not a folder")  # stops root as well as a user (a read-only folder would not)
    res = cli("algo=il", "budget=tiny", "hydra.run.dir=file/run", cwd=tmp_path, timeout=120)
    assert res.returncode == 2 and "Traceback" not in res.stderr
    assert "cannot make the run folder file/run" in res.stderr, res.stderr[-2000:]


def test_a_complete_folder_is_not_logged_into(tmp_path, monkeypatch):
    """A complete folder's rerun reports on the console only: its run.log stays as its run left it."""
    import forsim.rundir
    from forsim.run import run_in_folder

    monkeypatch.setattr(forsim.rundir, "is_complete", lambda *args: (True, ""))
    (tmp_path / "run.log").write_text("the run's log\n")
    assert run_in_folder(None, tmp_path) == {}
    assert (tmp_path / "run.log").read_text() == "the run's log\n"


def test_a_record_without_results_is_replaced_by_the_attempts(tmp_path):
    """A folder that holds no results yet takes this attempt's .hydra/ (its threads), not the failed one's."""
    from forsim.rundir import pending_dir

    run = tmp_path / "run"
    (run / ".hydra").mkdir(parents=True)
    (run / ".hydra" / "config.yaml").write_text("seed: 0\nthreads: 3\n")
    (run / ".hydra" / "overrides.yaml").write_text("- threads=3\n")
    pending = pending_dir(run)
    pending.mkdir()
    (pending / "config.yaml").write_text("seed: 0\nthreads: 1\n")
    (pending / "overrides.yaml").write_text("- threads=1\n")
    with open_run(run, log_file=False):
        pass
    assert (run / ".hydra" / "overrides.yaml").read_text() == "- threads=1\n"
