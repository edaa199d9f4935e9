"""Evaluation metrics of the paper's Tables I-III over a per-tick evaluation log.

``compute_metrics(log, cfg.metrics)`` takes the log ``forsim.evaluate`` writes (``eval_log.parquet``:
10 Hz, one row per agent present in the Scene per frame) and returns one float per metric of
``REGISTRY``, in its order (``metric_keys()``: Table I's order, then BR); ``episode_metrics`` the same
per evaluation episode, with the ratio metrics' per-episode parts. Every threshold is in
``conf/metrics/default.yaml``.

``REGISTRY`` is the one list of metrics. ``compute_metrics``, the columns of ``metrics.csv``
(``forsim.evaluate.write_metrics``) and of ``episode_metrics.csv`` (``episode_metrics``), the columns,
arrows, decimals and header groups of the tables (``forsim.tables``) and the bar charts
(``forsim.viz.plot_metric_bars``) all come from it.

- ``definitions``: the ``Metric`` and ``Parts`` types, each metric's definition (the text of every one)
  and ``REGISTRY``; to add a metric, one function and one entry there.
- ``context``: ``MetricContext``, one log and the intermediates the metrics share (per-vehicle kinematics,
  the AV's conflict times, blocked episodes), and ``Undefined``.
- ``geometry``: the batched numpy box geometry of 2D-TTC and ACT.
- ``schema``: the columns of ``metrics.csv`` and ``episode_metrics.csv``, ``compute_metrics`` and
  ``episode_metrics``.

A metric that is undefined is NaN and a warning (logger ``forsim.metrics``) says why (per episode: NaN,
logged at debug level).
"""

from .context import MetricContext, Undefined, vehicle_kinematics
from .definitions import REGISTRY, Metric, Parts, get_metric, metric_keys, shapiro_w, table_metrics
from .geometry import act, box_corners, box_distance, ttc_2d, velocity
from .schema import compute_metrics, episode_columns, episode_metrics, load_metrics_config, metrics_csv_columns

__all__ = [
    "REGISTRY", "Metric", "MetricContext", "Parts", "Undefined", "act", "box_corners", "box_distance",
    "compute_metrics", "episode_columns", "episode_metrics", "get_metric", "load_metrics_config",
    "metric_keys", "metrics_csv_columns", "shapiro_w", "table_metrics", "ttc_2d", "vehicle_kinematics", "velocity",
]
