"""The benchmark package: a quick ``--help``, no imports between benchmarks, the pairs of the row registry."""

import ast
import subprocess
import sys
from pathlib import Path

import pytest

import forsim.bench
from forsim.bench.forward import FORWARD_PAIRS
from forsim.rows import FORSIM_SIM, RIFT_SIM, paradigm_pairs

BENCHMARKS = ("env", "planner", "forward", "evallog")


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
