"""The README's two set-up commands stay the ones CI runs."""

from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_ci_runs_the_readme_install_and_test_commands():
    readme = (ROOT / "README.md").read_text()
    ci = (ROOT / ".ci" / "run").read_text()
    test_cmd = 'pip install -e ".[test]" && python -m pytest -q'
    assert test_cmd in readme
    assert 'pip install -e ".[test]"' in ci and "python -m pytest -q" in ci
    assert "tier fast\n" in ci and "tier slow -m slow\n" in ci  # both tiers: the README's command is the fast one
    assert "pip install -e . && python -m forsim.run" in readme
