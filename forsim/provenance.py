"""Where a result came from: the code (``git`` commit of the source tree) and the machine, as one line each.

A run logs both at its start (``run.log``: ``code: ...``, ``machine: ...``), and ``python -m forsim.report`` reads
them back, so a results page names the code and the machine of each run rather than its own.
"""

from __future__ import annotations

import os
import platform
import subprocess
from pathlib import Path

SOURCE = Path(__file__).resolve().parents[1]  # the checkout forsim is imported from (an editable install's)
CODE_PREFIX, MACHINE_PREFIX = "code: ", "machine: "  # the run.log lines' text after the logger's prefix


def code_version(root: Path = SOURCE) -> str:
    """``<commit>`` of the git checkout ``root``, with ``+ N uncommitted change(s)`` to tracked files; or ``unknown
    (not a git checkout)`` (a wheel install)."""
    try:
        head = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True,
                              timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=10, check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown (not a git checkout)"
    changed = len(dirty.splitlines())
    return head + (f" + {changed} uncommitted change(s)" if changed else "")


def machine() -> str:
    """The platform, CPU cores, Python and torch versions of this process."""
    import torch

    return (f"{platform.platform()} ({platform.machine()}), {os.cpu_count()} CPU cores, Python "
            f"{platform.python_version()}, torch {torch.__version__}")
