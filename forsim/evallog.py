"""A run's per-tick evaluation log on disk (the columns: :mod:`forsim.evaluate`).

``evaluate_stage`` writes it as ``eval_log.parquet`` (:func:`write_eval_log`): Apache Parquet through pyarrow,
zstd-compressed, the frame's own dtypes kept (``x ... steer`` float32 as the Scene holds them, ``time`` and
``reward`` float64, the ids int64, ``on_road`` and ``crashed`` bool, ``scenario`` and ``role`` strings,
dictionary-encoded by Parquet), so that it reads back equal to the frame written, NaNs included. Runs made
before wrote ``eval_log.csv.gz`` (:func:`write_eval_log_csv`, gzip level 1; ``python -m forsim.bench evallog``
compares the two). :func:`read_eval_log` is the one reader of a run folder's log: the Parquet file where there
is one, else the old CSV, its float columns given the dtypes the Parquet file keeps (the CSV holds each
float32 value's shortest decimal, which reads back to the same float32), so both read the same.

Only pandas (and pyarrow) here: a reader of run folders (tables, figures) need not import the simulator.
"""

from __future__ import annotations

import os
from pathlib import Path

import pandas as pd

from forsim.cache import atomic_write

EVAL_LOG = "eval_log.parquet"
LEGACY_EVAL_LOG = "eval_log.csv.gz"  # runs made before the Parquet log
# The log's float32 columns (the Scene's agent features), which a CSV reads as float64.
FLOAT32_COLUMNS = ("x", "y", "yaw", "speed", "length", "width", "acc", "steer")
COMPRESSION = "zstd"  # pyarrow's level 1: a 1.68 M-row log about the write time of snappy's, 10 % smaller, reads faster


def write_eval_log(path: str | os.PathLike, frame: pd.DataFrame) -> Path:
    """Write ``frame`` to ``path`` (``<run>/eval_log.parquet``) atomically as Parquet; returns the path."""
    return atomic_write(path, lambda p: frame.to_parquet(p, engine="pyarrow", index=False, compression=COMPRESSION))


def write_eval_log_csv(path: str | os.PathLike, frame: pd.DataFrame) -> Path:
    """The format of runs made before: ``frame`` as a gzip-compressed CSV (level 1: half the time of the default 9
    for a quarter more bytes), atomically; kept for ``python -m forsim.bench evallog`` and tests of old runs."""
    return atomic_write(path, lambda p: frame.to_csv(p, index=False,
                                                     compression={"method": "gzip", "compresslevel": 1}))


def read_eval_log(run_dir: str | os.PathLike) -> pd.DataFrame:
    """The evaluation log of the run folder ``run_dir``: its ``eval_log.parquet``, or in a run made before that,
    its ``eval_log.csv.gz`` (the float32 columns as written). Raises ``FileNotFoundError`` when it has neither."""
    run_dir = Path(run_dir)
    path = run_dir / EVAL_LOG
    if path.exists():
        return pd.read_parquet(path, engine="pyarrow")
    legacy = run_dir / LEGACY_EVAL_LOG
    if legacy.exists():
        frame = pd.read_csv(legacy)
        return frame.astype({c: "float32" for c in FLOAT32_COLUMNS if c in frame.columns})
    raise FileNotFoundError(f"{run_dir} holds no evaluation log ({EVAL_LOG}, or {LEGACY_EVAL_LOG} from a run made "
                            "before): the run's evaluation has not been written")
