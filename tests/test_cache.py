"""The on-disk cache (``forsim.cache.cached``) with a small fake builder: read-only caches (another user's, a
``chmod 0555`` folder, a read-only bind mount) load complete entries with no write and fail on a missing one with
one line naming the fix; layers (``rw:ro``) read in order and build into the first writable one; a writable
cache keeps its exclusive build lock and its rebuild of corrupt entries.

The suite usually runs as root, whom ``chmod`` does not stop: the read-only checks then run in a forked child
that has become user ``nobody`` (uid 65534), and (``unshare``) on a read-only bind mount; run as another user,
they run in-process on the ``chmod``-ed folders."""

from __future__ import annotations

import json
import logging
import os
import shutil
import subprocess
import sys
import tempfile
import textwrap
import threading
import time
from pathlib import Path

import pytest

from forsim.cache import ReadOnlyCacheError, cache_layers, cached, config_hash, entry_path

ENTRY = "demos/0123456789ab.pt"
NOBODY = 65534
ROOT = os.geteuid() == 0


def save(value, path: Path) -> None:
    path.write_text(json.dumps(value))


def load(path: Path):
    value = json.loads(path.read_text())
    if not isinstance(value, dict):
        raise ValueError("not an entry")
    return value


class Builder:
    """A fake build: records each call (the target path it was given) and returns a small value."""

    def __init__(self, pause: float = 0.0):
        self.calls: list[Path] = []
        self.pause = pause

    def __call__(self, target: Path) -> dict:
        self.calls.append(target)
        time.sleep(self.pause)
        return {"built_at": str(target)}


def get(cache_dir, builder=None, entry: str = ENTRY):
    return cached(entry, builder or Builder(), save, load, what="fake logs", cache_dir=cache_dir)


def put(layer: Path, value: dict, entry: str = ENTRY) -> Path:
    path = layer / entry
    path.parent.mkdir(parents=True, exist_ok=True)
    save(value, path)
    return path


def snapshot(root: Path) -> dict[str, tuple[int, int]]:
    """Every file and folder under ``root`` (itself included) with its mtime and size: a write changes it."""
    return {str(p.relative_to(root)): (p.stat().st_mtime_ns, p.stat().st_size) for p in [root, *root.rglob("*")]}


def read_only(root: Path) -> None:
    for p in [root, *root.rglob("*")]:
        p.chmod(0o555 if p.is_dir() else 0o444)


@pytest.fixture
def shared_tmp():
    """A folder every user can reach (pytest's own tmp_path is the user's private one), removed afterwards."""
    base = Path(tempfile.mkdtemp(prefix="forsim-cache-test-"))
    base.chmod(0o755)
    yield base
    for p in [base, *base.rglob("*")]:
        if p.is_dir() and not p.is_symlink():
            p.chmod(0o755)
    shutil.rmtree(base)


def _outcome(fn) -> dict:
    try:
        return {"value": fn()}
    except Exception as err:  # noqa: BLE001 - reported to the test
        return {"error": type(err).__name__, "message": str(err)}


def as_nobody(fn):
    """``fn()`` as a user whom the tests' ``chmod`` stops: as root, in a forked child that has become user nobody
    (no exec: the interpreter and forsim stay loaded; skips where it cannot switch); else in this process.
    Returns ``{"value": ...}`` or ``{"error": class name, "message": ...}``, through JSON."""
    if not ROOT:
        return json.loads(json.dumps(_outcome(fn), default=str))
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:  # pragma: no cover - the child
        try:
            os.close(r)
            try:
                os.setgroups([])
                os.setgid(NOBODY)
                os.setuid(NOBODY)
            except OSError as err:
                out = {"skip": f"cannot become user nobody ({err})"}
            else:
                out = _outcome(fn)
            os.write(w, json.dumps(out, default=str).encode())
        finally:
            os._exit(0)
    os.close(w)
    with os.fdopen(r, "rb") as pipe:
        data = pipe.read()
    os.waitpid(pid, 0)
    out = json.loads(data)
    if "skip" in out:
        pytest.skip(out["skip"])
    return out


# --- read-only caches ------------------------------------------------------------------------------------------


def test_a_complete_entry_loads_from_another_users_read_only_cache_with_no_write(shared_tmp):
    cache = shared_tmp / "cache"
    put(cache, {"logs": 1})
    read_only(cache)
    before = snapshot(cache)
    builder = Builder()
    out = as_nobody(lambda: [get(cache, builder), len(builder.calls)])
    assert out == {"value": [{"logs": 1}, 0]}
    assert snapshot(cache) == before  # no lock file, no temporary file, nothing touched


def test_a_complete_entry_loads_with_another_users_lock_file_there(shared_tmp):
    """A lab cache built by its owner keeps the owner's ``.lock`` files (0644): a reader takes a shared lock
    through a read-only descriptor."""
    cache = shared_tmp / "cache"
    path = put(cache, {"logs": 2})
    path.with_name(path.name + ".lock").touch(0o644)
    read_only(cache)
    before = snapshot(cache)
    assert as_nobody(lambda: get(cache)) == {"value": {"logs": 2}}
    assert snapshot(cache) == before


@pytest.mark.parametrize("layout", ["empty", "other entries", "missing folder"])
def test_a_missing_entry_in_a_read_only_cache_is_one_line_naming_the_cache_and_the_fix(shared_tmp, layout):
    cache = shared_tmp / "cache"
    cache.mkdir()
    if layout == "other entries":
        put(cache, {"logs": 1}, entry="demos/another.pt")
    target = cache / "not-there" if layout == "missing folder" else cache
    read_only(cache)
    before = snapshot(cache)
    out = as_nobody(lambda: get(target))
    assert out["error"] == "ReadOnlyCacheError", out
    message = out["message"]
    assert "\n" not in message
    assert str(target) in message and ENTRY in message and "read-only" in message
    assert f"FORSIM_CACHE=rw{os.pathsep}ro" in message
    assert snapshot(cache) == before


@pytest.mark.skipif(ROOT, reason="root ignores chmod 0555: the tests above check it as user nobody")
def test_a_chmod_read_only_cache_as_this_user(tmp_path):
    cache, rw = tmp_path / "ro", tmp_path / "rw"
    put(cache, {"logs": 1})
    read_only(cache)
    try:
        before = snapshot(cache)
        builder = Builder()
        assert get(cache, builder) == {"logs": 1} and not builder.calls
        with pytest.raises(ReadOnlyCacheError, match=f"FORSIM_CACHE=rw{os.pathsep}ro"):
            get(cache, entry="demos/missing.pt")
        value = get(f"{rw}{os.pathsep}{cache}", builder, entry="demos/missing.pt")
        assert value == {"built_at": str(rw / "demos/missing.pt")} and (rw / "demos/missing.pt").exists()
        assert snapshot(cache) == before
    finally:
        for p in [cache, *cache.rglob("*")]:
            p.chmod(0o755)


CHILD = """
import json, sys
from pathlib import Path
from forsim.cache import ReadOnlyCacheError, cached
ro, rw, entry = Path(sys.argv[1]), Path(sys.argv[2]), sys.argv[3]
save = lambda v, p: p.write_text(json.dumps(v))
load = lambda p: json.loads(p.read_text())
calls = []
build = lambda target: calls.append(str(target)) or {"built_at": str(target)}
out = {"loaded": cached(entry, build, save, load, cache_dir=str(ro)), "calls": list(calls)}
try:
    cached("demos/missing.pt", build, save, load, cache_dir=str(ro))
except ReadOnlyCacheError as err:
    out["error"] = str(err)
out["layered"] = cached("demos/missing.pt", build, save, load, cache_dir=f"{rw}:{ro}")
print(json.dumps(out))
"""


@pytest.mark.skipif(not ROOT or shutil.which("unshare") is None, reason="a private bind mount needs root and unshare")
def test_a_read_only_bind_mount(tmp_path):
    """Root on a read-only filesystem (EROFS, which root cannot write either), in a mount namespace of its own."""
    cache, rw = tmp_path / "ro", tmp_path / "rw"
    put(cache, {"logs": 3})
    before = snapshot(cache)
    script = tmp_path / "child.py"
    script.write_text(textwrap.dedent(CHILD))
    mount = f'mount --bind "{cache}" "{cache}" && mount -o remount,bind,ro "{cache}" || exit 77; exec "$@"'
    res = subprocess.run(["unshare", "--mount", "--propagation", "private", "sh", "-c", mount, "sh", sys.executable,
                          str(script), str(cache), str(rw), ENTRY], capture_output=True, text=True, timeout=60)
    if res.returncode == 77 or "unshare failed" in res.stderr:
        pytest.skip(f"no private read-only bind mount here: {res.stderr.strip()}")
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout)
    assert out["loaded"] == {"logs": 3} and out["calls"] == []
    assert "\n" not in out["error"] and "FORSIM_CACHE=rw:ro" in out["error"] and str(cache) in out["error"]
    assert out["layered"] == {"built_at": str(rw / "demos/missing.pt")}
    assert snapshot(cache) == before


# --- layers ----------------------------------------------------------------------------------------------------


def test_layers_are_the_cache_dir_split_on_the_path_separator(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    assert cache_layers(a) == [a]
    assert cache_layers(f"{a}{os.pathsep}{b}{os.pathsep}") == [a, b]
    with pytest.raises(ValueError, match="names no folder"):
        cache_layers(os.pathsep)
    assert entry_path(a, ENTRY) == a / ENTRY  # one folder: the path it always was
    assert entry_path(f"{a}{os.pathsep}{b}", ENTRY) == a / ENTRY
    put(b, {"logs": 1})
    assert entry_path(f"{a}{os.pathsep}{b}", ENTRY) == b / ENTRY


def test_read_from_the_read_only_layer_build_into_the_writable_one(shared_tmp):
    ro, rw = shared_tmp / "ro", shared_tmp / "rw"
    put(ro, {"logs": "shared"})
    read_only(ro)
    rw.mkdir()
    os.chown(rw, NOBODY, NOBODY) if ROOT else None
    before = snapshot(ro)

    def child():
        layers = f"{rw}{os.pathsep}{ro}"
        builder = Builder()
        shared = get(layers, builder)
        built = get(layers, builder, entry="demos/mine.pt")
        again = get(layers, builder, entry="demos/mine.pt")
        first_writable = get(f"{ro}{os.pathsep}{rw}", builder, entry="demos/other.pt")  # ro first: rw is written
        return [shared, built, again, first_writable, [str(p) for p in builder.calls]]

    out = as_nobody(child)
    shared, built, again, first_writable, calls = out["value"]
    assert shared == {"logs": "shared"}
    assert built == again == {"built_at": str(rw / "demos/mine.pt")}
    assert first_writable == {"built_at": str(rw / "demos/other.pt")}
    assert calls == [str(rw / "demos/mine.pt"), str(rw / "demos/other.pt")]  # built once each, loaded after
    assert (rw / "demos/mine.pt").exists() and not (rw / ENTRY).exists()
    assert snapshot(ro) == before


def test_the_first_layer_with_a_complete_entry_wins_and_the_others_are_untouched(tmp_path, caplog):
    first, second = tmp_path / "first", tmp_path / "second"
    put(second, {"logs": "second"})
    before = snapshot(first.parent)
    assert get(f"{first}{os.pathsep}{second}") == {"logs": "second"}
    assert not first.exists()  # a read writes nothing into another layer
    assert set(snapshot(first.parent)) - set(before) == {f"second/{ENTRY}.lock"}  # the reader's shared lock
    put(first, {"logs": "first"})
    assert get(f"{first}{os.pathsep}{second}") == {"logs": "first"}
    (first / ENTRY).write_text("truncated")  # a bad entry in the writable first layer is rebuilt there
    with caplog.at_level(logging.WARNING, logger="forsim.cache"):
        value = get(f"{first}{os.pathsep}{second}")
    assert value == {"logs": "second"}  # ... unless a later layer holds a good one, which is read instead
    assert not caplog.records


def test_a_corrupt_entry_of_a_read_only_layer_is_passed_over_and_built_into_the_writable_one(shared_tmp):
    ro, rw = shared_tmp / "ro", shared_tmp / "rw"
    put(ro, {"logs": 1})
    (ro / ENTRY).write_text("[1, 2")  # truncated
    read_only(ro)
    rw.mkdir()
    os.chown(rw, NOBODY, NOBODY) if ROOT else None
    before = snapshot(ro)

    def child():
        records = []
        handler = logging.Handler()
        handler.emit = records.append
        logging.getLogger("forsim.cache").addHandler(handler)
        value = get(f"{rw}{os.pathsep}{ro}")
        return [value, [r.getMessage() for r in records if r.levelno >= logging.WARNING]]

    value, warnings = as_nobody(child)["value"]
    assert value == {"built_at": str(rw / ENTRY)}
    assert len(warnings) == 1 and "unreadable" in warnings[0] and f"passing it over for {rw / ENTRY}" in warnings[0]
    assert snapshot(ro) == before


def test_a_layered_cache_dir_changes_no_key_nor_run_identity(tmp_path):
    from forsim.checkpoint import run_key
    from forsim.config import compose
    from forsim.demos import demos_entry, demos_key, demos_path
    from forsim.pretrain import pretrain_entry, pretrain_path

    one = compose([f"cache_dir={tmp_path}/rw"])
    layered = compose([f"cache_dir={tmp_path}/rw{os.pathsep}{tmp_path}/ro"])
    assert layered.cache_dir == f"{tmp_path}/rw{os.pathsep}{tmp_path}/ro"  # the override parses as one string
    assert demos_entry(one) == demos_entry(layered) == f"demos/{config_hash(demos_key(one))}.pt"
    assert pretrain_entry(one) == pretrain_entry(layered)
    assert demos_path(one) == tmp_path / "rw" / demos_entry(one)  # as before the layers
    assert pretrain_path(layered) == tmp_path / "rw" / pretrain_entry(one)
    assert run_key(one) == run_key(layered)


# --- a writable cache: as before -------------------------------------------------------------------------------


def test_a_corrupt_entry_is_moved_aside_and_rebuilt_with_a_message(tmp_path, caplog):
    path = put(tmp_path, {"logs": 1})
    path.write_text("[1, 2")
    builder = Builder()
    with caplog.at_level(logging.WARNING, logger="forsim.cache"):
        assert get(tmp_path, builder) == {"built_at": str(path)}
    assert builder.calls == [path]
    assert path.with_name(path.name + ".corrupt").read_text() == "[1, 2"
    assert any("unreadable" in r.getMessage() and "rebuilding" in r.getMessage() for r in caplog.records)
    assert get(tmp_path, builder) == {"built_at": str(path)} and len(builder.calls) == 1


def test_parallel_askers_build_an_entry_once(tmp_path):
    builder, values = Builder(pause=0.3), []
    threads = [threading.Thread(target=lambda: values.append(get(tmp_path, builder))) for _ in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(builder.calls) == 1 and values == [{"built_at": str(tmp_path / ENTRY)}] * 3


def test_the_one_folder_form_is_the_entrys_whole_path(tmp_path):
    path = tmp_path / "feasibility" / "x.pt"
    builder = Builder()
    assert cached(path, builder, save, load) == {"built_at": str(path)}
    assert cached(path, builder, save, load) == {"built_at": str(path)} and builder.calls == [path]
