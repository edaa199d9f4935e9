"""Shared on-disk caches: keyed by a hash of the config that made them, written atomically, guarded
by file locks so parallel sweep jobs never build the same entry twice or read half a file.

    logs = cached(f"demos/{config_hash(key_cfg)}.pt", build=lambda target: make_logs(),
                  save=lambda v, p: torch.save(v, p), load=torch.load, cache_dir=cfg.cache_dir)

**Layers.** ``cache_dir`` (the config key; ``$FORSIM_CACHE``, default ``outputs/cache``) is one folder or
an ``os.pathsep``-separated list of folders (``rw:ro`` on Unix), read in order: an entry is loaded from the
first layer that holds it complete, and a missing one is built into the first writable layer (normally
the first). A lab keeps one read-only cache for everyone and each user puts a writable folder in front
of it: ``FORSIM_CACHE=$HOME/forsim_cache:/shared/forsim_cache``. The layers only say where entries are
kept: an entry's name (its key's hash) and every run's results and identity are the same for any
``cache_dir`` (the key is excluded from run keys and sweep folder names).

**Locks.** ``<entry>.lock`` beside each entry (``fcntl.flock``, the lock ``filelock`` takes too): building
holds it exclusively (one process builds, the others wait and then load); loading holds it shared where
it can, and reads without it where no lock file can be opened (a read-only folder, another user's
cache): entries are only ever written by an atomic rename, so a reader never sees a part of one. A
complete entry is thus loaded with no write at all from a read-only cache; a missing one there fails
with :class:`ReadOnlyCacheError`, one line naming the cache and the fix.
"""

from __future__ import annotations

import errno
import hashlib
import json
import logging
import os
import shutil
import tempfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

try:
    import fcntl
except ImportError:  # pragma: no cover - Windows: filelock's exclusive lock only
    fcntl = None

log = logging.getLogger(__name__)


def config_hash(cfg: Any, length: int = 12) -> str:
    """A stable short hash of a JSON-able config (an OmegaConf node is converted first)."""
    try:
        from omegaconf import DictConfig, ListConfig, OmegaConf

        if isinstance(cfg, DictConfig | ListConfig):
            cfg = OmegaConf.to_container(cfg, resolve=True)
    except ImportError:  # pragma: no cover - omegaconf is a dependency
        pass
    blob = json.dumps(cfg, sort_keys=True, default=str).encode()
    return hashlib.sha256(blob).hexdigest()[:length]


class OutOfSpaceError(OSError):
    """Writing a file failed for lack of disk space (or quota); the message names the path."""


# Below this much free space, a failed write is taken to be a full disk: torch.save reports one as a
# RuntimeError ("[enforce fail at inline_container.cc] . unexpected pos"), without an errno.
LOW_SPACE = 16 * 2**20  # [bytes]
_UMASK = os.umask(0o022)
os.umask(_UMASK)


def _disk_full(err: BaseException, folder: Path) -> bool:
    if isinstance(err, OSError) and err.errno in (errno.ENOSPC, errno.EDQUOT):
        return True
    try:
        return shutil.disk_usage(folder).free < LOW_SPACE
    except OSError:
        return False


def atomic_write(path: str | os.PathLike, write: Callable[[Path], None]) -> Path:
    """Call ``write(tmp_path)`` then rename the temporary file onto ``path`` (same folder, so the
    rename is atomic): a reader sees either the old file, or the whole new one, never a part.

    A full disk raises :class:`OutOfSpaceError` and a denied permission ``PermissionError``, each naming
    ``path``; the temporary file is removed and ``path`` keeps its previous content."""
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except PermissionError as err:
        raise PermissionError(err.errno, f"permission denied writing {path} ({err.strerror}); nothing was "
                              "written") from err
    os.close(fd)
    try:
        write(Path(tmp))
        os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp's 0600 would hide results from the user's group
        os.replace(tmp, path)
    except BaseException as err:
        Path(tmp).unlink(missing_ok=True)
        if isinstance(err, Exception) and _disk_full(err, path.parent):
            raise OutOfSpaceError(errno.ENOSPC, f"disk full while writing {path}; nothing complete was lost "
                                  f"(the partial file was removed, {path.name} keeps its previous content). "
                                  "Free some space and run the same command again to continue") from err
        if isinstance(err, PermissionError):
            raise PermissionError(err.errno, f"permission denied writing {path} ({err.strerror}); nothing "
                                  "complete was lost") from err
        raise
    return path


class CorruptCacheError(RuntimeError):
    """A cache file exists but cannot be read back (partial, truncated or from another version)."""


class ReadOnlyCacheError(PermissionError):
    """An entry is in no layer of the cache and no layer can be written: the message (one line) names
    the cache and the fix."""


def cache_layers(cache_dir: str | os.PathLike) -> list[Path]:
    """The folders of ``cache_dir`` in reading order: one folder, or several joined by ``os.pathsep``
    (empty parts are ignored)."""
    layers = [Path(part) for part in os.fspath(cache_dir).split(os.pathsep) if part.strip()]
    if not layers:
        raise ValueError(f"cache_dir={os.fspath(cache_dir)!r} names no folder: set FORSIM_CACHE or cache_dir "
                         f"to a folder, or to folders joined by {os.pathsep!r}")
    return layers


def entry_path(cache_dir: str | os.PathLike, entry: str | os.PathLike) -> Path:
    """Where ``entry`` (a path relative to the cache) is: in the first layer of ``cache_dir`` that has a
    file of that name, else in the first layer (the one a single-folder cache is). No write."""
    paths = [layer / entry for layer in cache_layers(cache_dir)]
    return next((p for p in paths if os.path.exists(p)), paths[0])


# errno values that mean "this process may not write here": permissions, a read-only filesystem
_NO_WRITE = (errno.EACCES, errno.EPERM, errno.EROFS)
# ... and that mean "this filesystem takes no flock" (some network filesystems, read-only descriptors there)
_NO_LOCKS = (errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOTSUP, errno.EBADF, errno.EINVAL)


def _lock_path(path: Path) -> Path:
    return path.with_name(path.name + ".lock")


def _open_lock(lock: Path, create: bool) -> int | None:
    """A descriptor of ``lock`` (created if ``create`` and the folder lets this process), read-only where
    it may not be written (another user's lock file, a read-only filesystem); None where it neither
    exists nor can be created."""
    if create:
        try:
            return os.open(lock, os.O_RDWR | os.O_CREAT, 0o666)  # the umask applies
        except OSError as err:
            if err.errno not in _NO_WRITE:
                raise
    try:
        return os.open(lock, os.O_RDONLY)
    except OSError as err:
        if err.errno in (*_NO_WRITE, errno.ENOENT):
            return None
        raise


@contextmanager
def _locked(path: Path, shared: bool, what: str) -> Iterator[bool]:
    """Hold ``<path>.lock``, shared (for a load) or exclusive (to build; ``path``'s folder must be
    writable). Yields whether a lock is held: a shared one is skipped (False) where no lock file can
    be opened or the filesystem has no locks, since entries are written atomically."""
    if fcntl is None:  # pragma: no cover - Windows
        from filelock import FileLock

        lock = FileLock(str(_lock_path(path)))
        try:
            lock.acquire()
        except PermissionError:
            if not shared:
                raise
            yield False
            return
        try:
            yield True
        finally:
            lock.release()
        return
    fd = _open_lock(_lock_path(path), create=True)
    if fd is None:
        if not shared:
            raise PermissionError(errno.EACCES, f"cannot create the lock file {_lock_path(path)}")
        yield False
        return
    try:
        mode = fcntl.LOCK_SH if shared else fcntl.LOCK_EX
        held = True
        try:
            fcntl.flock(fd, mode | fcntl.LOCK_NB)
        except BlockingIOError:
            log.info("%s: waiting for another process %s %s", what, "writing" if shared else "using", path)
            fcntl.flock(fd, mode)
        except OSError as err:
            if not shared or err.errno not in _NO_LOCKS:
                raise
            held = False
        yield held
    finally:
        os.close(fd)  # releases the lock


def _writable_folder(folder: Path) -> bool:
    """Make ``folder`` (and its parents) if missing; whether this process may create files in it."""
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        if err.errno in _NO_WRITE:
            return False
        raise
    effective = os.access in os.supports_effective_ids
    return os.access(folder, os.W_OK | os.X_OK, effective_ids=effective)


def _one_line(err: BaseException) -> str:
    return " ".join(str(err).split()) or type(err).__name__


def cached(
    entry: str | os.PathLike,
    build: Callable[[Path], Any],
    save: Callable[[Any, Path], None],
    load: Callable[[Path], Any],
    what: str = "cache entry",
    cache_dir: str | os.PathLike | None = None,
) -> Any:
    """The cache entry ``entry``: loaded if a layer holds a good one, else ``build(target)``, saved
    atomically at ``target`` with ``save`` and returned.

    ``entry`` is relative to each layer of ``cache_dir`` (module docstring); without ``cache_dir`` it is
    the entry's whole path (a one-folder cache). The layers are read in order, each under a shared lock
    on ``<file>.lock`` where one can be had, lock-free where not; the first good entry is returned. If
    none, the entry is built into the first writable layer under an exclusive lock: of several processes
    asking for the same entry, one builds and the others wait and then load. ``build`` receives the path
    the entry will have (its folder exists), for files it keeps beside it. A file of a writable layer that
    fails to ``load`` (raises any exception) is reported, moved aside as ``<name>.corrupt`` and rebuilt,
    never silently used; one of a read-only layer is reported and passed over. With no writable layer,
    :class:`ReadOnlyCacheError`.
    """
    layers = cache_layers(cache_dir) if cache_dir is not None else [Path(entry).parent]
    paths = [layer / entry for layer in layers] if cache_dir is not None else [Path(entry)]
    unreadable: dict[Path, str] = {}
    for path in paths:  # 1. load: no write needed for a complete entry
        if not os.path.exists(path):
            continue
        with _locked(path, shared=True, what=what) as held:
            try:
                value = load(path)
            except Exception as err:  # noqa: BLE001 - any failure to read means "not a good entry"
                unreadable[path] = _one_line(err)
                continue
        log.info("%s: loaded from cache %s%s", what, path, "" if held else " (read-only, without a lock)")
        return value
    for path in paths:  # 2. build, into the first writable layer
        if not _writable_folder(path.parent):
            continue
        for bad, err in unreadable.items():
            if bad != path:  # another layer's (read-only, or behind this one): left as it is
                log.warning("%s: cache file %s is unreadable (%s); passing it over for %s", what, bad, err, path)
        with _locked(path, shared=False, what=what):
            if os.path.exists(path):  # built by another process meanwhile, or a bad file of this layer
                try:
                    value = load(path)
                    log.info("%s: loaded from cache %s", what, path)
                    return value
                except Exception as err:  # noqa: BLE001 - any failure to read means "not a good entry"
                    bad = path.with_name(path.name + ".corrupt")
                    os.replace(path, bad)
                    log.warning("%s: cache file %s is unreadable (%s); moved to %s and rebuilding",
                                what, path, err, bad)
            value = build(path)
            atomic_write(path, lambda tmp, value=value: save(value, tmp))
        log.info("%s: built and cached at %s", what, path)
        return value
    cache = os.pathsep.join(map(str, layers))
    found = f" (unreadable there: {'; '.join(unreadable.values())})" if unreadable else ""
    raise ReadOnlyCacheError(
        f"{what}: {entry} is not in the cache {cache} and it is read-only{found}: set FORSIM_CACHE (or "
        f"cache_dir=) to a writable folder, or add a writable layer in front of it, "
        f"FORSIM_CACHE=rw{os.pathsep}ro (e.g. FORSIM_CACHE=$HOME/forsim_cache{os.pathsep}{cache})")
