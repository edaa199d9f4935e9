"""The paper's Tables I-III from run folders: ``python -m forsim.tables <folder> [<folder> ...] [--out DIR]
[--tables I,II] [--baseline ROW]``.

Every *run folder* below the given folders is found (``runs``): a folder with ``metrics.csv`` (one row:
the metric columns of the registry ``forsim.metrics.REGISTRY`` plus the identity columns
``forsim.rows.IDENTITY``: ``experiment, algo, rollout, others, demos, env, world, budget, seed``) or, for a run that
failed or has not finished, with only ``.hydra/config.yaml`` (its identity is read from the config).
A run folder that gives no identity is skipped, with the reason: ``metrics.csv``'s parse error or
missing columns, and a missing or unreadable ``.hydra/config.yaml``. A folder with ``FAILED`` (a sweep job's
traceback or config error) is a run folder too, even alone: every failed job is named, with the gist of its
``FAILED``, in a warning and in a "Failed runs" list at the end of ``tables.md`` (a comment in ``tables.tex``;
``results.csv``'s ``failed`` column).

Lines: runs of different configs never share a cell. A row's runs are split by their ``.hydra/config.yaml``
(every key but the seed, the preset's name, ``cache_dir``, ``threads``, ``workers`` and ``hydra``:
``runs.NOT_RESULTS``) into one *line* each (``aggregate.lines_of``), labelled with the keys that tell them
apart (``RIFT-Pluto [algo.optimizer.lr=0.0003]``), so a sweep over a hyperparameter gives a line per value,
each pooling its seeds; a key outside the rows' own groups (``model.horizon``, ...) that varies in the table
names every line's value. The Markdown and LaTeX show the label, ``tables.csv`` and ``paired.csv`` a ``config``
column beside ``row``.

Which tables (``aggregate``). A run belongs to every row whose choices it matches
(``forsim.rows.row_of``: by what ran, not by the preset's name), so the one ForSim run (rift + aligned +
stepwise) is Table I's ForSim row, Table II's Trajectory-Aligned row and Table III's Stepwise row.
Runs of different ``env`` / ``budget`` make separate tables, and so do runs of another real domain
(``world=torch``: ``env=highway@torch``). For each (env, budget):

- a table is produced when every one of its rows has a run (ok or failed);
- if no table is complete, the table(s) with the most rows covered are, with dashes for the rest (so
  ``python -m forsim.run -m algo=il,rift budget=tiny seed=0,1`` gives Table I with its IL and RIFT rows);
- ``--tables I,II`` produces exactly those of the named tables that at least one run belongs to.

So the ``main`` sweep makes Table I, the ``center`` sweep Table II, the ``others`` sweep Table III and
the ``all`` sweep all three; several folders can be given at once.

The cells (``aggregate``): each is the mean ± sample standard deviation (ddof 1) over the seeds
present, and the 95 % bootstrap interval of that mean resampling the evaluation episodes within seeds
(``forsim.tables.stats``: from each run's ``episode_metrics.csv``, ratio metrics as ratios of summed
parts; none for S-SW, A-SW and S-WD, or where a run lacks episode data, which a warning names); the
seeds expected are every seed that occurs in that table. A cell with fewer seeds than
expected shows their count, ``(2/3)``; a row or cell without any result is an em dash (—), and every
missing or failed run is named in a warning (``rift seed 2: no metrics.csv (failed or not run)``). Of
several runs of one line and seed (the same config in two folders) the first by path with a
result is used, and a warning names both. Per column the best value is bold and the second best
underlined (Markdown ``<u>``) or dark blue (LaTeX), by the metric's direction, compared at its printed
precision (``Metric.decimals``) so that ties share the mark.

The paired view (``aggregate.paired_view``): per table that has the row ``--baseline`` (a row key of
``forsim.rows``, default ``rift``), every other line minus each baseline line of a config it agrees with
(``aggregate.comparable``: the same value of every key both name) per metric, paired by seed and
evaluation episode seed (the same scenarios driven by both rows), with its 95 % bootstrap interval
(the pairs resampled within seeds) and ``*`` where the interval excludes 0: the statistic ``forsim.claims``
judges, by the same function (``stats.paired_difference``). Where the baseline row has no run (or is not a row of
the table) the view says so and is skipped.

Runs of ``env=mix`` are also broken down by scenario (``runs.scenario_runs``, unless ``--no-scenarios``):
each table of the mix (and its paired view) is followed by one per scenario (``env=mix/roundabout``, ...; on
``world=torch``, ``env=mix/roundabout@torch`` after ``env=mix@torch``: ``aggregate.env_order``), its cells computed on
that scenario's evaluation episodes alone (``scenario_metrics.csv``), and its paired view on the pairs of
those episodes.

Writes (``render``) to ``--out`` (default: the first folder; never a run folder or a folder inside one, which
is refused with exit 2, so a run folder given alone needs ``--out``: its parent, the default one might expect,
is usually a sweep folder whose own tables it would overwrite) ``tables.md`` (the tables, then the
paired views), ``tables.tex`` (booktabs; needs ``\\usepackage{booktabs,xcolor}`` and the ``DarkBlue``
colour, see the file's header), ``results.csv`` (one row per run: identity, status, reason, folder, the
table rows it fed, metrics), ``tables.csv`` (one row per cell: mean, std, n, the interval and its
episodes, or why there is none), ``paired.csv`` (one row per paired difference: value, interval, seeds,
pairs, whether it excludes 0), a bar chart per table (``bars_table_<T>.png``, one panel per metric,
the rows with a result, error bars = the cell's 95 % interval, else the std over seeds) and, unless
``--no-curves``, ``training_curves.png`` in every run folder that has fine-tuning scalars; the Markdown is
printed. Where no table can be made (no run folder, none
with an identity, none in a row of a table) it writes nothing and exits 1 with a message naming the
folders.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from .aggregate import TABLES, PairedView, Table, TableResult, build_tables, paired_view
from .render import failed_markdown, paired_markdown, to_markdown, write_outputs
from .runs import OutputInRunFolder, Run, failed_runs, find_runs, output_folder, read_run, scenario_runs

__all__ = ["DEFAULT_BASELINE", "TABLES", "NoTables", "OutputInRunFolder", "PairedView", "Report", "Run", "Table",
           "TableResult", "build_tables", "find_runs", "make_tables", "paired_view", "read_run"]

DEFAULT_BASELINE = "rift"

log = logging.getLogger(__name__)


class NoTables(RuntimeError):
    """No table can be made from the folders; the message says why (nothing has been written)."""


@dataclass
class Report:
    markdown: str
    results: list[TableResult]
    runs: list[Run]
    warnings: list[str]
    files: list[Path]
    views: list[PairedView]


def _no_tables_reason(folders: Sequence[str | Path], runs: Sequence[Run]) -> str:
    where = ", ".join(str(f) for f in folders)
    missing = [str(f) for f in folders if not Path(f).exists()]
    if not runs:
        gone = f" ({', '.join(missing)}: does not exist)" if missing else ""
        return f"no run folder (a folder with metrics.csv or .hydra/config.yaml) below {where}{gone}"
    usable = [r for r in runs if r.status != "skipped"]
    if not usable:
        return f"none of the {len(runs)} run folder(s) below {where} could be read (the reasons are above)"
    return f"none of the {len(usable)} run(s) below {where} belongs to a row of the tables asked for"


def make_tables(folders: Sequence[str | Path], out: str | Path | None = None, figures: bool = True,
                curves: bool = True, tables: Sequence[str] | None = None, baseline: str = DEFAULT_BASELINE,
                by_scenario: bool = True) -> Report:
    """Find the runs below ``folders``, build the tables (``tables``: only these, e.g. ``["I", "II"]``)
    and their paired views against the row ``baseline`` (a row key of ``forsim.rows``), with the
    breakdown of ``env=mix`` runs by scenario unless ``by_scenario`` is False, and write every
    output file into ``out`` (default: the first folder). Warnings are logged and returned. Raises
    ``NoTables`` (having written nothing) where no table can be made, and ``OutputInRunFolder`` where ``out``
    (or the default) is a run folder or inside one."""
    runs = find_runs(folders)
    where = output_folder(out, folders, runs)
    failed = failed_runs(runs)
    if by_scenario:
        runs += [sub for r in runs for sub in scenario_runs(r)]
    warnings = [f"{r.path}: skipped: {r.reason}" for r in runs if r.status == "skipped"]
    if failed:
        warnings.append(f"{len(failed)} failed job(s) (FAILED in the folder): "
                        + "; ".join(f"{r.path}: {r.failure}" for r in failed))
    results = build_tables(runs, tables)
    warnings += [w for res in results for w in res.warnings]
    if results:
        produced = ", ".join(sorted({r.table.name for r in results}))
        warnings += [f"{r.path}: in no row of the table(s) produced ({produced}): not in any table"
                     for r in runs if r.status != "skipped" and not r.tables]
    for w in warnings:
        log.warning("%s", w)
    if not results:
        raise NoTables(_no_tables_reason(folders, runs))
    views = [paired_view(r, baseline) for r in results]
    markdown = "\n\n".join([to_markdown(r) for r in results] + [paired_markdown(v) for v in views]
                            + ([failed_markdown(failed)] if failed else []))
    files = write_outputs(markdown, results, runs, where, figures, curves, views)
    return Report(markdown, results, runs, warnings, files, views)
