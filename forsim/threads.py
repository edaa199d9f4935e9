"""forsim's thread policy: how torch's CPU threads wait, and how many there are.

torch's intra-op pool on Linux is OpenMP (GNU libgomp: ``torch.__config__.parallel_info()`` says "ATen
parallel backend: OpenMP"; torch's MKL uses the same pool). After each parallel region libgomp's idle
threads busy-wait: with ``OMP_WAIT_POLICY`` and ``GOMP_SPINCOUNT`` unset, for 300,000 spins before they
sleep, 100 only where the process has more threads than *its* CPUs, which other processes' load does
not change (libgomp manual, GOMP_SPINCOUNT: https://gcc.gnu.org/onlinedocs/libgomp/GOMP_005fSPINCOUNT.html).
forsim's models are small, so its work is many short parallel regions between Python code. Beside
another CPU-bound process, a region waits for whichever of our threads is descheduled while the others
spin on their cores: sharing 2 cores cost 2.4x to 70x and more (``python -m forsim.bench threads``).

The policy, two parts:

1. :func:`apply_env_policy`: ``OMP_WAIT_POLICY=PASSIVE``, idle threads sleep at once (libgomp manual,
   OMP_WAIT_POLICY: waiting threads "should not consume CPU power"; the spin count is then 0).
   libgomp reads it once, when ``import torch`` loads it, so ``forsim/__init__.py`` applies it: importing
   anything of forsim before torch is enough. A user's ``OMP_WAIT_POLICY`` or ``GOMP_SPINCOUNT`` wins,
   and ``FORSIM_THREAD_POLICY=off`` leaves the environment as it is (libgomp's defaults).
2. :func:`set_threads` (``threads: null`` in the config): ``OMP_NUM_THREADS`` where the user set it,
   else half of the cores this process may use, at least 1, at most 4 (:func:`default_threads`);
   torch's own default is every core.

On the 2-core VM it was measured on, sleeping has a price of its own when the process is alone (a
sleeping thread is slow to wake: 2 passive threads ran 1.2x to 3x slower than 2 spinning ones), which the
default of 1 thread there does not pay; the wait policy still bounds a run given more threads than the
cores left to it (``threads=N``, or a neighbour with many threads). Measured (ms per step, alone /
beside a busy loop / beside a second copy): the pre-training step 115 / 452 / 528 by libgomp's and
torch's defaults, 188 / 189 / 189 under the policy; a fine-tuning step 41 / 98 / over 2000, and 38 / 39 / 41.
"""

from __future__ import annotations

import logging
import math
import os
import sys
from pathlib import Path

log = logging.getLogger("forsim")

# What apply_env_policy puts in the environment (see the module docstring for why) ...
ENV_POLICY = {"OMP_WAIT_POLICY": "PASSIVE"}
# ... unless one of these is set: the user chose how libgomp waits.
USER_WAIT_VARIABLES = ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT")
# Set to "off" (or 0, false, no) to leave the environment as it is.
OPT_OUT = "FORSIM_THREAD_POLICY"
# The default number of intra-op threads is at most this: forsim's models are small (d_model 64-256), so
# more threads mostly add synchronisation (a judgement, not measured past 2 cores).
MAX_DEFAULT_THREADS = 4

_state = {"late": False, "told": False}  # torch came before forsim; said so already


def policy_enabled(environ: dict[str, str] | None = None) -> bool:
    """Whether the policy is on: ``FORSIM_THREAD_POLICY`` is not ``off``/``0``/``false``/``no``."""
    environ = os.environ if environ is None else environ
    return environ.get(OPT_OUT, "").strip().lower() not in ("off", "0", "false", "no")


def apply_env_policy(environ: dict[str, str] | None = None) -> dict[str, str]:
    """Put :data:`ENV_POLICY` into ``environ`` (``os.environ`` by default) unless it sets one of
    :data:`USER_WAIT_VARIABLES` already (then the user's choice stands); returns what it set.

    Effective only before ``import torch`` loads libgomp: if torch is already imported (``"torch" in
    sys.modules``, e.g. a notebook that imported torch before forsim), the variables are still set, so
    processes this one starts (spawned workers) get them, and the first :func:`set_threads` (or this
    call, if logging is configured) says once, at info level, that this process keeps libgomp's spinning.
    Nothing is set where ``FORSIM_THREAD_POLICY=off``.
    """
    target = os.environ if environ is None else environ
    if not policy_enabled(target) or any(k in target for k in USER_WAIT_VARIABLES):
        return {}
    added = {k: v for k, v in ENV_POLICY.items() if k not in target}
    target.update(added)
    if environ is None and "torch" in sys.modules:
        _state["late"] = True
        _tell_late()
    return added


def _tell_late() -> None:
    if _state["late"] and not _state["told"] and log.isEnabledFor(logging.INFO) and log.hasHandlers():
        _state["told"] = True
        log.info("torch was imported before forsim: its OpenMP threads keep libgomp's busy-waiting in this "
                 "process (%s apply only to the processes it starts); on shared cores import forsim first "
                 "or set them in the environment", ", ".join(f"{k}={v}" for k, v in ENV_POLICY.items()))


def available_cores() -> int:
    """Cores this process may use: its CPU affinity, lowered by a cgroup v2 CPU quota (a container's
    ``--cpus``) where there is one; at least 1."""
    try:
        cores = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # not Linux
        cores = os.cpu_count() or 1
    try:
        quota, period = Path("/sys/fs/cgroup/cpu.max").read_text().split()[:2]
        if quota != "max":
            cores = min(cores, math.ceil(int(quota) / int(period)))
    except (OSError, ValueError):
        pass
    return max(1, cores)


def default_threads() -> int:
    """The policy's number of torch intra-op threads: ``OMP_NUM_THREADS`` where the user set it (its first
    value), else half of :func:`available_cores` (at least 1, at most :data:`MAX_DEFAULT_THREADS`).

    Half, so that beside one other process of as many threads (a second run) no core is oversubscribed:
    a thread waiting at a barrier for a descheduled one is what made sharing so costly. On 2 cores
    (``python -m forsim.bench threads``), alone, 1 thread was 1.6x slower than 2 spinning ones on the
    batch-256 pre-training step (1.1-1.2x slower than 2 passive ones) and as fast on a fine-tuning step;
    beside a busy loop or a second copy it kept its speed alone."""
    user = os.environ.get("OMP_NUM_THREADS", "").split(",")[0].strip()
    if user.isdigit() and int(user) >= 1:
        return int(user)
    return max(1, min(available_cores() // 2, MAX_DEFAULT_THREADS))


def check_threads(n: object) -> int | None:
    """``n`` if it is None or a whole number >= 1; otherwise a ValueError that names the fix."""
    if n is None:
        return None
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"threads={n!r} must be a whole number >= 1 of torch intra-op threads, or None "
                         f"(null in the config) for the policy's default ({default_threads()} here)")
    return n


def set_threads(n: int | None = None) -> int:
    """Set torch's intra-op threads to ``n`` (``None``: :func:`default_threads`); returns the number set.

    Inter-op threads are left alone: forsim runs no inter-op parallel work (no ``torch.jit.fork``), and
    torch allows setting them only once, before any such work. Imports torch.
    """
    n = check_threads(n)
    import torch

    n = default_threads() if n is None else n
    torch.set_num_threads(n)
    _tell_late()
    return n


def describe() -> str:
    """One line for a run's log: the threads and the wait policy in effect (e.g. ``2 intra-op threads,
    OMP_WAIT_POLICY=PASSIVE``)."""
    import torch

    keys = dict.fromkeys((*ENV_POLICY, "OMP_WAIT_POLICY", "GOMP_SPINCOUNT", "OMP_NUM_THREADS"))
    env = ", ".join(f"{k}={os.environ[k]}" for k in keys if k in os.environ)
    late = " (torch was imported before forsim: the wait policy is not in effect here)" if _state["late"] else ""
    return f"{torch.get_num_threads()} intra-op threads, {env or 'libgomp defaults'}{late}"
