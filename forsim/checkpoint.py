"""Training checkpoints in a run folder, one format for every trainer (``forsim.finetune.FineTuner``,
``forsim.frea.ppo.FREATrainer``).

A trainer subclasses :class:`Checkpointed` and declares once what it checkpoints: ``checkpointed()``, a
mapping name -> object with ``state_dict`` / ``load_state_dict`` (a module, an optimiser, a scheduler; None
where the run has no such part), and ``checkpoint_extras()``, plain entries saved beside them. After every
iteration ``save(iteration, metrics)`` writes, atomically, to ``<run_dir>/<checkpoint_name>`` the dict

    {"version", "key" (run_key of the config), "iteration", *extras, "metrics",
     *{name: its state_dict, or None}, "rng" (torch, numpy and python RNG states)}

and ``load()`` reads it back (refused when unreadable, or made by another config or checkpoint version),
calls ``load_state_dict`` on each declared part that the run has and the file holds, and restores the RNG
states, so that a resumed run continues bit-exactly where the last complete iteration ended.
"""

from __future__ import annotations

import random
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf

from forsim.cache import atomic_write, config_hash
from forsim.config import IGNORED_KEYS

# The entries every checkpoint has besides its trainer's own.
COMMON = ("version", "key", "iteration", "metrics", "rng")


class Stateful(Protocol):
    def state_dict(self) -> dict: ...

    def load_state_dict(self, state: dict) -> Any: ...


def run_key(cfg: DictConfig) -> str:
    """Hash of everything that determines the fine-tuning result (a resumed run must match it)."""
    plain = OmegaConf.to_container(cfg, resolve=True)
    for key in IGNORED_KEYS:  # the keys that change no result (forsim.config)
        plain.pop(key, None)
    return config_hash(plain)


def rng_state() -> dict:
    """The torch, numpy and python RNG states, for a checkpoint."""
    return {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()}


def restore_rng(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])


def _unreadable(path: Path, why: Any) -> RuntimeError:
    return RuntimeError(f"{path} is not a readable training checkpoint ({why}); move it away to start "
                        "this run afresh")


def read_checkpoint(path: Path, cfg: DictConfig, version: int) -> dict | None:
    """The checkpoint at ``path`` (None if there is none), refused when unreadable or made by a run of another
    config (its ``key`` is not :func:`run_key` of ``cfg``) or checkpoint ``version``."""
    if not path.exists():
        return None
    try:
        ckpt = torch.load(path, weights_only=False, map_location="cpu")  # load_state_dict places it
    except Exception as err:  # noqa: BLE001
        raise _unreadable(path, err) from err
    if not isinstance(ckpt, dict):
        raise _unreadable(path, f"it holds a {type(ckpt).__name__}, not a dict")
    if ckpt.get("version") != version or ckpt.get("key") != run_key(cfg):
        raise RuntimeError(f"{path} belongs to a run with another config: use a new run folder "
                           "(hydra.run.dir=...) or the overrides that made it")
    return ckpt


class Checkpointed:
    """A trainer in ``self.run_dir`` for ``self.cfg`` (see the module docstring): a subclass sets
    ``checkpoint_name`` and ``checkpoint_version`` and declares ``checkpointed()`` (and ``checkpoint_extras()``);
    ``save`` after every iteration, ``load`` to resume."""

    checkpoint_name: str
    checkpoint_version: int
    cfg: DictConfig
    run_dir: Path

    def checkpointed(self) -> Mapping[str, Stateful | None]:
        """What the checkpoint holds the state of: name -> object with ``state_dict`` / ``load_state_dict``
        (None: this run has no such part; saved as None)."""
        raise NotImplementedError

    def checkpoint_extras(self) -> dict[str, Any]:
        """Plain entries saved beside the states (not restored: ``load`` returns them)."""
        return {}

    @property
    def checkpoint_path(self) -> Path:
        return self.run_dir / self.checkpoint_name

    def state(self, iteration: int, metrics: dict) -> dict:
        """The checkpoint after ``iteration`` complete iterations whose last one measured ``metrics``."""
        return {"version": self.checkpoint_version, "key": run_key(self.cfg), "iteration": iteration,
                **self.checkpoint_extras(), "metrics": metrics,
                **{name: None if part is None else part.state_dict() for name, part in self.checkpointed().items()},
                "rng": rng_state()}

    def save(self, iteration: int, metrics: dict) -> None:
        state = self.state(iteration, metrics)
        atomic_write(self.checkpoint_path, lambda p: torch.save(state, p))

    def read(self) -> dict | None:
        """The run folder's checkpoint (:func:`read_checkpoint`), None if there is none."""
        return read_checkpoint(self.checkpoint_path, self.cfg, self.checkpoint_version)

    def load(self) -> dict | None:
        """Restore the last complete iteration from the run folder, if there is one; returns its checkpoint."""
        ckpt = self.read()
        if ckpt is None:
            return None
        parts = self.checkpointed()
        missing = [k for k in (*COMMON, *parts) if k not in ckpt]
        if missing:
            raise _unreadable(self.checkpoint_path, f"no {', '.join(missing)}")
        for name, part in parts.items():
            if part is not None and ckpt[name] is not None:
                part.load_state_dict(ckpt[name])
        restore_rng(ckpt["rng"])
        return ckpt
