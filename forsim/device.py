"""Where a run's tensors live: ``device=cpu | cuda | cuda:N`` (the run config's top-level key).

The models (planner, predictor, value nets, FREA's policy and feasibility nets), the forward simulation
that scores candidates, and the batched world (``world=torch``) all run on :func:`run_device`. The host
keeps what only it can do: highway-env (``world=highway_env``: its scenes are copied to the device for the
policy and its actions back, :func:`policy_call`), the per-tick evaluation log (pandas), the driving logs on
disk and the RNG of episode seeds. The config check is ``forsim.config.device_problems`` (no torch import).

:class:`StrictPlacement` is how the CPU path is tested without a GPU: inside it, a tensor that forsim code
creates without saying where (``torch.zeros(n)`` instead of ``torch.zeros(n, device=d)``) raises
:class:`UnplacedTensorError` naming the line. On ``device=cuda`` such a tensor would land on the host and fail
(or copy silently) where it meets the device's tensors; here it fails on the CPU, with the file and line to
fix. A module's constructor is exempt: it builds its parameters and buffers on the host, as ``torch.nn`` does,
and ``.to(device)`` places them. :class:`HostSyncs` counts what a loop reads back from the device.
"""

from __future__ import annotations

import itertools
import sys

import torch
from torch.overrides import TorchFunctionMode
from torch.utils._device import _device_constructors

# Tensor factories that take device= (torch.zeros, arange, tensor, as_tensor, randperm, ...)
FACTORIES = _device_constructors()
# Calls that make the host wait for a GPU (bool-mask indexing too: HostSyncs)
HOST_READS = {torch.Tensor.item, torch.Tensor.tolist, torch.Tensor.numpy, torch.Tensor.__bool__,
              torch.Tensor.__int__, torch.Tensor.__float__, torch.Tensor.__index__, torch.Tensor.nonzero,
              torch.nonzero, torch.Tensor.cpu, torch.Tensor.unique, torch.unique, torch.Tensor.masked_select,
              torch.masked_select}
INDEXING = {torch.Tensor.__getitem__, torch.Tensor.__setitem__}


class UnplacedTensorError(RuntimeError):
    """forsim code created a tensor without a device inside :class:`StrictPlacement`."""


def run_device(cfg) -> torch.device:
    """``cfg.device`` as a ``torch.device`` (``cpu`` where the config has no such key)."""
    return torch.device(str(cfg.get("device", "cpu")))


def module_device(module: torch.nn.Module) -> torch.device:
    """The device of ``module``'s first parameter or buffer (the CPU for a module with neither)."""
    first = next(itertools.chain(module.parameters(), module.buffers()), None)
    return torch.device("cpu") if first is None else first.device


def policy_call(module: torch.nn.Module, td, group: str, act) -> None:
    """``act(view)`` writes a CBV policy's outputs under ``group`` into ``view``: ``td`` itself (an env observation:
    ``scene`` and the ``group`` slots) when it is on ``module``'s device, else a copy of its ``scene`` and ``group``
    there (highway-env's observations are the host's), whose ``group`` entries, now with the outputs, go back into
    ``td`` on the host: one copy each way per decision step."""
    device, source = module_device(module), td.get((group, "mask")).device
    if source == device:
        act(td)
        return
    view = td.select("scene", group).to(device)
    act(view)
    td.update(view.select(group).to(source))


def _forsim_frame(frame, depth: int = 1):
    """The nearest frame of forsim code among ``frame`` and its next ``depth - 1`` callers, or None."""
    for _ in range(depth):
        if frame is None:
            return None
        if frame.f_globals.get("__name__", "").startswith("forsim."):
            return frame
        frame = frame.f_back
    return None


def _site(frame) -> str:
    return f"{frame.f_code.co_filename.rsplit('forsim/', 1)[-1]}:{frame.f_lineno}"


def _in_constructor(frame, depth: int = 4) -> bool:
    """Whether ``frame`` or one of its next callers is an ``nn.Module.__init__`` (a helper a constructor calls for a
    default buffer's values is the constructor's)."""
    for _ in range(depth):
        if frame is None:
            return False
        if frame.f_code.co_name == "__init__" and isinstance(frame.f_locals.get("self"), torch.nn.Module):
            return True
        frame = frame.f_back
    return False


class StrictPlacement(TorchFunctionMode):
    """A context manager in which forsim code's tensor factories (:data:`FACTORIES`) must be given ``device=``."""

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        if func in FACTORIES and kwargs.get("device") is None:
            frame = _forsim_frame(sys._getframe(1))
            if frame is not None and not _in_constructor(frame):
                raise UnplacedTensorError(f"{_site(frame)}: torch.{func.__name__}(...) without device=: on "
                                          "device=cuda this tensor would be created on the host; pass device=")
        return func(*args, **kwargs)


def _bool_indexed(args) -> bool:
    index = args[1] if len(args) > 1 else None
    items = index if isinstance(index, tuple) else (index,)
    return any(isinstance(i, torch.Tensor) and i.dtype == torch.bool for i in items)


class HostSyncs(TorchFunctionMode):
    """What a loop reads back from its tensors' device: ``counts`` per forsim ``file:line`` of the calls that make
    the host wait for the device on a GPU (:data:`HOST_READS`: ``item``, ``tolist``, ``numpy``, ``bool(t)``,
    ``nonzero``, ``unique``, ``cpu()``, ..., and indexing by a bool mask, whose result size is data); library code
    counts at its forsim caller. A context manager; on the CPU they cost nothing, so the count is what the GPU path
    would stall on. ``python -m forsim.bench world`` prints it per decision step."""

    def __init__(self):
        super().__init__()
        self.counts: dict[str, int] = {}

    def __torch_function__(self, func, types, args=(), kwargs=None):
        if func in HOST_READS or (func in INDEXING and _bool_indexed(args)):
            frame = _forsim_frame(sys._getframe(1), depth=8)
            if frame is not None:
                site = _site(frame)
                self.counts[site] = self.counts.get(site, 0) + 1
        return func(*args, **(kwargs or {}))

    @property
    def total(self) -> int:
        return sum(self.counts.values())
