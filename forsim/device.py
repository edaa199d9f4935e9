"""Where a run's tensors live: ``device=cpu | cuda | cuda:N`` (the run config's top-level key).

The models (planner, predictor, value nets, FREA's policy and feasibility nets), the forward simulation
that scores candidates, and the batched world (``world=torch``) all run on :func:`run_device`. The host
keeps what only it can do: highway-env (``world=highway_env``: its scenes are copied to the device for the
policy and its actions back, one copy per decision step), the per-tick evaluation log (pandas), the
driving logs on disk and the RNG of episode seeds.

:func:`device_problems` is the config check (no torch import for ``device=cpu``: a refused run answers at
once). :class:`strict_placement` is how the CPU path is tested without a GPU: inside it, a tensor that
forsim code creates without saying where (``torch.zeros(n)`` instead of ``torch.zeros(n, device=d)``)
raises :class:`UnplacedTensorError` naming the line. On ``device=cuda`` such a tensor would land on the
host and fail (or copy silently) where it meets the device's tensors; here it fails on the CPU, with the
file and line to fix. A module's constructor is exempt: it builds its parameters and buffers on the host,
as ``torch.nn`` does, and ``.to(device)`` places them.
"""

from __future__ import annotations

import sys
from typing import Any

DEVICE_TYPES = ("cpu", "cuda")


class UnplacedTensorError(RuntimeError):
    """forsim code created a tensor without a device inside :class:`strict_placement`."""


def device_problems(value: Any) -> list[str]:
    """What is wrong with ``device=value`` (empty if it names a device this machine has)."""
    text = str(value)
    kind, _, index = text.partition(":")
    if kind not in DEVICE_TYPES or (index and not index.isdigit()):
        return [f"device={value!r}: one of {', '.join(DEVICE_TYPES)} (or cuda:N)"]
    if kind == "cpu":
        return [] if not index or index == "0" else [f"device={value!r}: the CPU has no index (device=cpu)"]
    import torch

    if not torch.cuda.is_available():
        return [f"device={value!r}: torch sees no CUDA device on this machine (torch.cuda.is_available() is "
                f"False, torch {torch.__version__}); run with device=cpu, or install a CUDA build of torch"]
    if index and int(index) >= torch.cuda.device_count():
        return [f"device={value!r}: this machine has {torch.cuda.device_count()} CUDA device(s), "
                f"cuda:0 .. cuda:{torch.cuda.device_count() - 1}"]
    return []


def run_device(cfg) -> torch.device:  # noqa: F821 - torch is imported lazily
    """``cfg.device`` as a ``torch.device`` (``cpu`` where the config has no such key)."""
    import torch

    return torch.device(str(cfg.get("device", "cpu") if hasattr(cfg, "get") else cfg))


def _creation_site(frame) -> str | None:
    """``file:line`` of the forsim frame that created a tensor, None when the creation is exempt (library
    code, or a module's constructor: see the module docstring)."""
    import torch

    if frame is None or not frame.f_globals.get("__name__", "").startswith("forsim."):
        return None
    site, outer = f"{frame.f_code.co_filename}:{frame.f_lineno}", frame
    for _ in range(4):  # a helper a constructor calls (a default buffer's values) is the constructor's
        if outer is None:
            break
        if outer.f_code.co_name == "__init__" and isinstance(outer.f_locals.get("self"), torch.nn.Module):
            return None
        outer = outer.f_back
    return site


def strict_placement():
    """A context manager (a ``TorchFunctionMode``) in which forsim code's tensor factories (``torch.zeros``,
    ``arange``, ``tensor``, ``as_tensor``, ...; ``torch.utils._device``'s list) must be given ``device=``."""
    from torch.overrides import TorchFunctionMode
    from torch.utils._device import _device_constructors

    factories = _device_constructors()

    class StrictPlacement(TorchFunctionMode):
        def __torch_function__(self, func, types, args=(), kwargs=None):
            kwargs = kwargs or {}
            if func in factories and kwargs.get("device") is None:
                site = _creation_site(sys._getframe(1))
                if site is not None:
                    raise UnplacedTensorError(f"{site}: torch.{func.__name__}(...) without device=: on device=cuda "
                                              "this tensor would be created on the host; pass device=")
            return func(*args, **kwargs)

    return StrictPlacement()


def module_device(module) -> torch.device:  # noqa: F821
    """The device of ``module``'s first parameter or buffer (the CPU for a module with neither)."""
    import itertools

    import torch

    first = next(itertools.chain(module.parameters(), module.buffers()), None)
    return torch.device("cpu") if first is None else first.device


def policy_call(module, td, group: str, act) -> None:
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


def _host_reads():
    import torch

    return {torch.Tensor.item, torch.Tensor.tolist, torch.Tensor.numpy, torch.Tensor.__bool__, torch.Tensor.__int__,
            torch.Tensor.__float__, torch.Tensor.__index__, torch.Tensor.nonzero, torch.nonzero, torch.Tensor.cpu,
            torch.Tensor.unique, torch.unique, torch.Tensor.masked_select, torch.masked_select}


def _forsim_site(frame, depth: int = 8) -> str | None:
    """``file:line`` of the nearest forsim frame within ``depth`` callers (library code reports its forsim caller)."""
    for _ in range(depth):
        if frame is None:
            return None
        if frame.f_globals.get("__name__", "").startswith("forsim."):
            return f"{frame.f_code.co_filename.rsplit('forsim/', 1)[-1]}:{frame.f_lineno}"
        frame = frame.f_back
    return None


class HostSyncs:
    """What a loop reads back from its tensors' device: ``counts`` per forsim ``file:line`` of the calls that make
    the host wait for the device on a GPU (``item``, ``tolist``, ``numpy``, ``bool(t)``, ``int(t)``, ``nonzero``,
    ``unique``, ``cpu()``, and indexing by a bool mask, whose result size is data). A context manager; on the
    CPU they cost nothing, so the count is what the GPU path would stall on. ``python -m forsim.bench world``
    prints it per decision step."""

    def __init__(self):
        self.counts: dict[str, int] = {}

    def __enter__(self) -> HostSyncs:
        import torch
        from torch.overrides import TorchFunctionMode

        reads, counts = _host_reads(), self.counts
        indexing = {torch.Tensor.__getitem__, torch.Tensor.__setitem__}

        def masked(args) -> bool:
            index = args[1] if len(args) > 1 else None
            items = index if isinstance(index, tuple) else (index,)
            return any(isinstance(i, torch.Tensor) and i.dtype == torch.bool for i in items)

        class Count(TorchFunctionMode):
            def __torch_function__(self, func, types, args=(), kwargs=None):
                if func in reads or (func in indexing and masked(args)):
                    site = _forsim_site(sys._getframe(1))
                    if site is not None:
                        counts[site] = counts.get(site, 0) + 1
                return func(*args, **(kwargs or {}))

        self._mode = Count()
        self._mode.__enter__()
        return self

    def __exit__(self, *exc) -> None:
        self._mode.__exit__(*exc)

    @property
    def total(self) -> int:
        return sum(self.counts.values())
