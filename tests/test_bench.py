"""The benchmark package: a quick ``--help``, no imports between benchmarks, the pairs of the row registry."""

import ast
import subprocess
import sys
from pathlib import Path

import pytest

import forsim.bench
from forsim.bench.forward import FORWARD_PAIRS
from forsim.rows import FORSIM_SIM, RIFT_SIM, paradigm_pairs

BENCHMARKS = ("env", "planner", "forward", "evallog", "predictor")


@pytest.mark.slow
def test_help_imports_neither_torchrl_nor_tensordict_nor_highway_env():
    code = (
        "import sys\n"
        "from forsim.bench.__main__ import main\n"
        "try:\n    main(['--help'])\nexcept SystemExit:\n    pass\n"
        "print(sorted(m for m in ('torchrl', 'tensordict', 'highway_env', 'gymnasium') if m in sys.modules))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert "env" in out and "forward" in out  # the help itself
    assert out.strip().splitlines()[-1] == "[]"


def test_benchmark_modules_import_only_common_of_the_package():
    folder = Path(forsim.bench.__file__).parent
    for name in (*BENCHMARKS, "common"):
        tree = ast.parse((folder / f"{name}.py").read_text())
        imported = {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}
        imported |= {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
        inside = {m for m in imported if m == "forsim.bench" or m.startswith("forsim.bench.")}
        assert inside <= ({"forsim.bench.common"} if name != "common" else set()), (name, inside)


def test_forward_pairs_are_the_registry_pairs_rift_and_forsim_first():
    assert sorted(FORWARD_PAIRS.values()) == sorted(paradigm_pairs())
    assert len(set(FORWARD_PAIRS.values())) == len(FORWARD_PAIRS)
    assert list(FORWARD_PAIRS)[:2] == ["rift", "forsim"]
    assert FORWARD_PAIRS["rift"] == RIFT_SIM and FORWARD_PAIRS["forsim"] == FORSIM_SIM
    assert all(label == f"{c}+{o}" for label, (c, o) in list(FORWARD_PAIRS.items())[2:])


@pytest.mark.slow
def test_the_predictor_bench_compares_its_variants_with_constant_velocity_on_the_same_held_out_samples(cache_dir):
    cmd = [sys.executable, "-m", "forsim.bench", "predictor", "--variants", "joint,own_clip,position", "--threads",
           "1", "budget=tiny", f"cache_dir={cache_dir}"]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    for text in ("ADE/CV 1 s", "ADE/CV 4 s", "own_clip - joint", "position - joint"):
        assert text in res.stdout
    bad = subprocess.run(cmd[:5] + ["nope"] + cmd[6:], capture_output=True, text=True, timeout=600)
    assert bad.returncode != 0 and "unknown variant(s) nope" in bad.stderr


def test_the_position_only_anchor_ignores_heading_and_velocity_errors():
    import torch

    from forsim.bench.predictor import position_loss
    from forsim.models.predictor import predictor_loss

    target = torch.randn(2, 3, 5, 6)
    valid = torch.ones(2, 3, 5, dtype=torch.bool)
    pred = target.clone()
    pred[..., 2:] += 0.5  # heading and velocity off, positions exact
    assert position_loss(pred, target, valid, 0.1)["loss_anchor"] == 0
    assert predictor_loss(pred, target, valid, 0.1)["loss_anchor"] > 0
    pred[..., :2] += 0.2
    assert position_loss(pred, target, valid, 0.1)["loss_anchor"].item() == pytest.approx(0.5 * 0.2**2)
