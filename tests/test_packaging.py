"""The package list of pyproject.toml covers every Python package of the checkout (it is explicit
because conf/ and sweeps/ are mapped onto forsim.conf and forsim.sweeps)."""

import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
MAPPED = {"forsim.conf": "conf", "forsim.sweeps": "sweeps"}


@pytest.mark.skipif(not (ROOT / "pyproject.toml").exists(), reason="runs in the checkout, not against a wheel")
def test_every_package_is_listed():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    assert project["package-dir"] == MAPPED
    found = {".".join(p.parent.relative_to(ROOT).parts) for p in (ROOT / "forsim").rglob("__init__.py")}
    assert set(project["packages"]) == found | set(MAPPED)
    for package, folder in MAPPED.items():
        assert (ROOT / folder / "__init__.py").exists(), f"{folder}/ must be a package ({package})"


def _forsim_imports() -> dict[str, set[str]]:
    """Each forsim module's imports of other forsim modules, at its top and inside its functions alike."""
    import ast

    import forsim

    top = Path(forsim.__file__).resolve().parent
    modules = {".".join(("forsim", *p.relative_to(top).with_suffix("").parts)).removesuffix(".__init__"): p
               for p in top.rglob("*.py")}
    graph = {}
    for name, path in modules.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        targets = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                found = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = ".".join([*package.split(".")[: len(package.split(".")) + 1 - node.level], node.module or ""]
                                ).strip(".") if node.level else node.module or ""
                found = [f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base for a in node.names]
            else:
                continue
            for target in found:
                while target and target not in modules:
                    target = target.rpartition(".")[0]
                if target and target != name:
                    targets.add(target)
        graph[name] = targets
    return graph


def test_forsim_has_no_import_cycle():
    """No forsim module imports, even inside a function, a module that imports it back (directly or not)."""
    graph = _forsim_imports()

    def reach(start: str) -> set[str]:
        seen, todo = set(), list(graph[start])
        while todo:
            m = todo.pop()
            if m not in seen:
                seen.add(m)
                todo.extend(graph[m])
        return seen

    cycles = sorted(m for m in graph if m in reach(m))
    assert not cycles, f"modules on an import cycle: {cycles}"
