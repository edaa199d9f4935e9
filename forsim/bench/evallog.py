"""``python -m forsim.bench evallog``: the per-tick evaluation log written both ways, side by side: the old
``eval_log.csv.gz`` (gzip level 1, as ``forsim.evaluate`` wrote it: ``forsim.evallog.write_eval_log_csv``) and the
``eval_log.parquet`` runs now write (``forsim.evallog.write_eval_log``), each read back by the one reader of run
folders (``forsim.evallog.read_eval_log``).

The log: a run folder's (``--run DIR``), or without one a synthetic log of ``--rows`` rows (default 1,680,000, the
size of ``budget=small``'s 200 evaluation episodes) with the real columns and dtypes: one tiny evaluation
(``budget=tiny``, an untrained planner on the default world, a few seconds) whose rows are repeated, each copy with
episodes of its own. In every copy but the first, the values that occur only once in the tiny log (the continuous
ones: positions, speeds, accelerations, rewards) get a relative jitter of 1e-4, so that the long log has about as
many distinct values as a real one (an exactly repeated block would flatter Parquet's dictionaries and zstd, whose
window reaches further back than gzip's 32 KiB); values the tiny log repeats (zeros, lane centres, vehicle sizes,
the NaN rewards) stay exact.

Each repeat writes the log both ways into a temporary folder and reads both back; up to ``--repeats`` repeats, fewer
once ``--max-time`` seconds are spent (at least one). Printed: the median write and read seconds and the file size
of each format, their ratios, and whether both formats read back equal to the frame written.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

HELP = "the evaluation log: Parquet against the old csv.gz (write, read, size)"
JITTER = 1e-4  # relative, on the values that occur once in the tiny log (the module docstring)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--run", dest="run_dir", default=None, metavar="DIR",
                   help="a run folder: its evaluation log (default: a synthetic one)")
    p.add_argument("--rows", type=int, default=1_680_000, help="rows of the synthetic log (without --run)")
    p.add_argument("--repeats", type=int, default=3, help="at most this many repeats (median reported)")
    p.add_argument("--max-time", type=float, default=40.0, help="no further repeat after this many seconds")
    p.add_argument("--seed", type=int, default=0)


def tiny_log(seed: int = 0):
    """The log of a ``budget=tiny`` evaluation (its episodes, the default world) by an untrained planner."""
    import torch

    from forsim.config import compose
    from forsim.demos import episode_seeds
    from forsim.evaluate import eval_episodes, play_evaluation
    from forsim.models.planner import Planner

    cfg = compose(["budget=tiny"])
    torch.manual_seed(seed)
    planner = Planner.from_cfg(cfg.model, dt=float(cfg.env.dt)).eval()
    return play_evaluation(cfg, planner, episode_seeds("eval", int(cfg.seed), eval_episodes(cfg)))


def synthetic_log(tiny, rows: int, seed: int = 0):
    """``rows`` rows of ``tiny`` repeated (each copy its own episodes), jittered as the module docstring says."""
    import numpy as np

    from forsim.evallog import FLOAT32_COLUMNS

    n = len(tiny)
    copies = -(-rows // n)
    index = np.tile(np.arange(n), copies)[:rows]
    copy = np.repeat(np.arange(copies), n)[:rows]
    out = tiny.iloc[index].reset_index(drop=True)
    out["episode"] = out["episode"].to_numpy() + copy * (int(tiny["episode"].max()) + 1)
    rng = np.random.default_rng(seed)
    for column in (*FLOAT32_COLUMNS, "reward"):
        once = (tiny[column].notna() & ~tiny[column].duplicated(keep=False)).to_numpy()[index] & (copy > 0)
        values = out[column].to_numpy().copy()
        values[once] = (values[once] * (1 + JITTER * rng.standard_normal(int(once.sum())))).astype(values.dtype)
        out[column] = values
    return out


def run(args: argparse.Namespace) -> None:
    import pandas as pd

    from forsim.evallog import (
        COMPRESSION,
        EVAL_LOG,
        LEGACY_EVAL_LOG,
        read_eval_log,
        write_eval_log,
        write_eval_log_csv,
    )

    if args.run_dir is not None:  # (args.run is the benchmark itself: forsim.bench.__main__)
        frame = read_eval_log(args.run_dir)
        source = str(args.run_dir)
    else:
        tiny = tiny_log(args.seed)
        frame = synthetic_log(tiny, args.rows, args.seed)
        source = f"synthetic, from a tiny evaluation's {len(tiny):,} rows"
    formats = {"csv.gz (gzip 1)": (LEGACY_EVAL_LOG, write_eval_log_csv),
               f"parquet ({COMPRESSION})": (EVAL_LOG, write_eval_log)}
    times: dict[str, dict[str, list[float]]] = {name: {"write": [], "read": []} for name in formats}
    sizes: dict[str, int] = {}
    equal: dict[str, bool] = {}
    start, done = time.perf_counter(), 0
    with tempfile.TemporaryDirectory(prefix="forsim_evallog_") as tmp:
        while True:
            for name, (file, write) in formats.items():
                folder = Path(tmp) / file.split(".", 1)[1]
                t0 = time.perf_counter()
                write(folder / file, frame)
                t1 = time.perf_counter()
                back = read_eval_log(folder)
                times[name]["write"].append(t1 - t0)
                times[name]["read"].append(time.perf_counter() - t1)
                sizes[name] = (folder / file).stat().st_size
                if name not in equal:  # once: the values read back
                    try:
                        pd.testing.assert_frame_equal(back, frame, check_exact=True)
                        equal[name] = True
                    except AssertionError:
                        equal[name] = False
                del back
            done += 1
            if done >= max(1, args.repeats) or time.perf_counter() - start >= args.max_time:
                break
    med = {name: {k: statistics.median(v) for k, v in t.items()} for name, t in times.items()}
    print(f"evaluation log: {len(frame):,} rows x {frame.shape[1]} columns ({source}); median of {done} repeat(s)")
    print(f"  {'format':<18} {'write s':>8} {'read s':>8} {'size MB':>9}  reads back equal")
    for name in formats:
        print(f"  {name:<18} {med[name]['write']:8.2f} {med[name]['read']:8.2f} {sizes[name] / 1e6:9.1f}  "
              f"{'yes' if equal[name] else 'no'}")
    old, new = formats
    print(f"parquet / csv.gz: write {med[new]['write'] / med[old]['write']:.3f}, "
          f"read {med[new]['read'] / med[old]['read']:.3f}, size {sizes[new] / sizes[old]:.3f}")
