"""The table definitions, which tables a set of runs produces, the cells (mean ± std over seeds and a
bootstrap interval over the evaluation episodes within seeds, ``forsim.tables.stats``) and the paired
differences against a baseline row.

A table's rows are ``forsim.rows.rows_of(name)`` and its columns ``forsim.metrics.table_metrics(name)``;
the rule that chooses the tables is in the package docstring (``forsim.tables``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from forsim.metrics import Metric, table_metrics
from forsim.rows import Row, row_of, rows_of

from .runs import Run
from .stats import Estimate, cell_interval, paired_difference


@dataclass(frozen=True)
class Table:
    name: str  # "I", "II", "III": forsim.rows.TABLE_NAMES
    caption: str
    header: str  # the heading of the row-label column

    @property
    def rows(self) -> tuple[Row, ...]:
        return rows_of(self.name)

    @property
    def metrics(self) -> tuple[Metric, ...]:
        return table_metrics(self.name)

    @property
    def columns(self) -> tuple[str, ...]:
        return tuple(m.key for m in self.metrics)

    @property
    def has_kind(self) -> bool:
        """Whether the table shows the paper's "Type" column (its rows have a kind)."""
        return any(r.kind for r in self.rows)


TABLES = (
    Table("I", "Comparison in controllability and realism", "Method"),
    Table("II", "Ablation over centre rollout paradigms (* constant-action other agents)", "Paradigms"),
    Table("III", "Ablation over other-agent rollout paradigms (Trajectory-Aligned centre agent)", "Paradigms"),
)


# --- which tables ----------------------------------------------------------------------------------


def covered_rows(table: Table, runs: Sequence[Run]) -> set[str]:
    """The keys of the rows of ``table`` that at least one of ``runs`` belongs to."""
    return {row.key for r in runs if (row := row_of(table.name, r.identity())) is not None}


def choose_tables(runs: Sequence[Run], names: Sequence[str] | None = None
                  ) -> list[tuple[Table, str | None, str | None]]:
    """The ``(table, env, budget)`` to produce from ``runs`` (skipped runs aside), by the rule of the
    package docstring; ``names``: only these tables (``--tables``). In table order, then env, budget."""
    usable = [r for r in runs if r.status != "skipped"]
    chosen = []
    for env, budget in {(r.table_env, r.budget) for r in usable}:
        group = [r for r in usable if (r.table_env, r.budget) == (env, budget)]
        covered = {t.name: len(covered_rows(t, group)) for t in TABLES}
        candidates = [t for t in TABLES if covered[t.name] and (names is None or t.name in names)]
        if names is None:
            complete = [t for t in candidates if covered[t.name] == len(t.rows)]
            most = max((covered[t.name] for t in candidates), default=0)
            candidates = complete or [t for t in candidates if covered[t.name] == most]
        chosen += [(t, env, budget) for t in candidates]
    return sorted(chosen, key=lambda c: (TABLES.index(c[0]), str(c[1]), str(c[2])))


# --- cells -----------------------------------------------------------------------------------------


@dataclass
class Cell:
    mean: float = math.nan
    std: float = math.nan
    n: int = 0
    expected: int = 0
    mark: str = ""  # "best" | "second" | ""
    interval: Estimate = Estimate(math.nan)  # the bootstrap interval of the mean (NaN bounds: none)

    @property
    def empty(self) -> bool:
        return self.n == 0


@dataclass
class TableResult:
    table: Table
    env: str | None
    budget: str | None
    seeds: list[int]
    cells: dict[str, dict[str, Cell]]  # row key -> metric -> cell
    warnings: list[str]
    runs: dict[str, dict[int, Run]] = field(default_factory=dict)  # row key -> seed -> the ok run of the cells

    @property
    def title(self) -> str:
        where = ", ".join(x for x in (f"env={self.env}" if self.env else "", f"budget={self.budget}"
                                      if self.budget else "") if x)
        seeds = ", ".join(str(s) for s in self.seeds)
        return f"Table {self.table.name}: {self.table.caption} ({where}; seeds {seeds})"

    @property
    def slug(self) -> str:
        return f"table_{self.table.name}"

    def frame(self) -> pd.DataFrame:
        """Rows x (metric, mean / std / n): the numbers behind the table."""
        data = {(m, s): [getattr(self.cells[r.key][m], s) for r in self.table.rows]
                for m in self.table.columns for s in ("mean", "std", "n")}
        return pd.DataFrame(data, index=[r.label for r in self.table.rows])

    def tidy(self) -> pd.DataFrame:
        """One row per (table row, metric): mean, std and n over seeds, the seeds expected, the 95 %
        bootstrap interval (``ci_low``, ``ci_high``; empty where none), its episodes and why it is missing."""
        return pd.DataFrame([
            {"table": self.table.name, "env": self.env, "budget": self.budget, "row": r.key, "label": r.label,
             "metric": m, "mean": c.mean, "std": c.std, "n": c.n, "expected": c.expected,
             "ci_low": c.interval.low, "ci_high": c.interval.high, "episodes": c.interval.episodes,
             "no_interval": "" if c.empty or c.interval.has_interval else c.interval.reason}
            for r in self.table.rows for m in self.table.columns for c in (self.cells[r.key][m],)])


def _mark_best(cells: dict[str, dict[str, Cell]], metrics: Sequence[Metric], rows: Sequence[Row]) -> None:
    """Best and second best per column by the metric's direction, compared at the printed precision
    so that ties share the mark. Reference rows (not in the paper) are shown but never ranked."""
    ranked = [r.key for r in rows if not r.reference]
    for m in metrics:
        present = [c for key in ranked if not (c := cells[key][m.key]).empty]
        values = sorted({round(c.mean, m.decimals) for c in present}, reverse=m.direction == "up")
        for c in present:
            v = round(c.mean, m.decimals)
            c.mark = "best" if v == values[0] else "second" if len(values) > 1 and v == values[1] else ""


def one_per_seed(key: str, members: Sequence[Run], warnings: list[str]) -> dict[int, Run]:
    """The run of each seed: of several, the first (by path) with a result."""
    by_seed: dict[int, Run] = {}
    for r in members:
        if r.seed in by_seed:
            keep = by_seed[r.seed] if by_seed[r.seed].status == "ok" or r.status != "ok" else r
            other = r if keep is by_seed[r.seed] else by_seed[r.seed]
            warnings.append(f"{key} seed {r.seed}: several runs, using {keep.path} (not {other.path})")
            by_seed[r.seed] = keep
        else:
            by_seed[r.seed] = r
    return by_seed


def _cell(key: str, metric: str, ok: Sequence[Run], expected: int, warnings: list[str]) -> Cell:
    values = np.array([r.metrics.get(metric, math.nan) for r in ok], dtype=np.float64)
    undefined = [r.seed for r in ok if not np.isfinite(r.metrics.get(metric, math.nan))]
    if undefined:
        warnings.append(f"{key} seed {', '.join(map(str, undefined))}: {metric} undefined (NaN)")
    values = values[np.isfinite(values)]
    return Cell(mean=float(values.mean()) if len(values) else math.nan,
                std=float(values.std(ddof=1)) if len(values) > 1 else math.nan, n=len(values), expected=expected)


def _with_interval(cell: Cell, metric: Metric, ok: dict[int, Run]) -> Cell:
    """``cell`` with its bootstrap interval (none where it is empty)."""
    if not cell.empty:
        cell.interval = cell_interval(ok, metric)
    return cell


def _missing_intervals(key: str, row: dict[str, Cell], metrics: Sequence[Metric]) -> list[str]:
    """One warning per reason a ratio metric's cell of the row has no interval, naming the metrics (a
    metric without parts never has one: that is documented, not warned)."""
    missing: dict[str, list[str]] = {}
    for m in metrics:
        c = row[m.key]
        if m.parts is not None and not c.empty and not c.interval.has_interval:
            missing.setdefault(c.interval.reason, []).append(m.key)
    return [f"{key}: no bootstrap interval for {', '.join(keys)}: {why}" for why, keys in missing.items()]


def aggregate(table: Table, runs: Sequence[Run], env: str | None, budget: str | None) -> TableResult:
    """One table over the runs assigned to it (``run.tables``) with this env and budget. The seeds
    expected of every row are those that occur in the table."""
    seeds = sorted({r.seed for r in runs if r.seed is not None})
    warnings: list[str] = []
    cells: dict[str, dict[str, Cell]] = {}
    members_ok: dict[str, dict[int, Run]] = {}
    for row in table.rows:
        members = [r for r in runs if r.tables.get(table.name) == row.key]
        by_seed = one_per_seed(row.key, members, warnings)
        if not members:
            warnings.append(f"{row.key}: no run (row left empty)")
        else:
            for s in seeds:
                r = by_seed.get(s)
                if r is None:
                    warnings.append(f"{row.key} seed {s}: no run folder (not run)")
                elif r.status != "ok":
                    warnings.append(f"{row.key} seed {s}: {r.reason} [{r.path}]")
        ok = {s: by_seed[s] for s in seeds if s in by_seed and by_seed[s].status == "ok"}
        cells[row.key] = {m.key: _with_interval(_cell(row.key, m.key, list(ok.values()), len(seeds), warnings), m, ok)
                          for m in table.metrics}
        warnings += _missing_intervals(row.key, cells[row.key], table.metrics)
        members_ok[row.key] = ok
    _mark_best(cells, table.metrics, table.rows)
    prefix = f"Table {table.name} ({env}, {budget}): "
    return TableResult(table, env, budget, seeds, cells, [prefix + w for w in warnings], members_ok)


def build_tables(runs: Sequence[Run], names: Sequence[str] | None = None) -> list[TableResult]:
    """Every table the runs produce (``choose_tables``), each run in every row it belongs to
    (recorded in ``run.tables``)."""
    for r in runs:
        r.tables = {}
    results = []
    for table, env, budget in choose_tables(runs, names):
        members = []
        for r in runs:
            row = row_of(table.name, r.identity())
            if r.status != "skipped" and (r.table_env, r.budget) == (env, budget) and row is not None:
                r.tables[table.name] = row.key
                members.append(r)
        results.append(aggregate(table, members, env, budget))
    return results


# --- paired differences against a baseline row -----------------------------------------------------


@dataclass
class PairedView:
    """Every other row of a table minus its ``baseline`` row, per metric (``forsim.tables.stats.
    paired_difference``); ``note`` says why there is no view (the baseline is not a row of the table,
    or has no run), and then ``cells`` is empty."""

    result: TableResult
    baseline: str
    cells: dict[str, dict[str, Estimate]]  # row key -> metric -> row minus baseline
    note: str = ""

    @property
    def baseline_row(self) -> Row | None:
        return next((r for r in self.result.table.rows if r.key == self.baseline), None)

    COLUMNS = ("table", "env", "budget", "row", "baseline", "metric", "difference", "ci_low", "ci_high", "seeds",
               "pairs", "excludes_zero", "no_interval")

    @classmethod
    def tidy_columns(cls) -> pd.DataFrame:
        """An empty ``tidy`` frame (no paired view at all)."""
        return pd.DataFrame(columns=list(cls.COLUMNS))

    def tidy(self) -> pd.DataFrame:
        """One row per (row, metric): the difference, its interval, seeds, pairs, whether it excludes 0."""
        res = self.result
        return pd.DataFrame([
            {"table": res.table.name, "env": res.env, "budget": res.budget, "row": key, "baseline": self.baseline,
             "metric": m, "difference": e.value, "ci_low": e.low, "ci_high": e.high, "seeds": e.seeds,
             "pairs": e.episodes, "excludes_zero": e.excludes_zero, "no_interval": "" if e.has_interval else e.reason}
            for key, row in self.cells.items() for m, e in row.items()], columns=list(self.COLUMNS))


def paired_view(result: TableResult, baseline: str) -> PairedView:
    """The paired differences of every other row of ``result`` with runs against the row ``baseline``
    (a row key of ``forsim.rows``), per metric of the table."""
    if baseline not in {r.key for r in result.table.rows}:
        return PairedView(result, baseline, {}, f"{baseline} is not a row of Table {result.table.name}")
    base = result.runs.get(baseline, {})
    if not base:
        return PairedView(result, baseline, {}, f"the baseline row {baseline} has no run")
    cells = {r.key: {m.key: paired_difference(result.runs[r.key], base, m) for m in result.table.metrics}
             for r in result.table.rows if r.key != baseline and result.runs.get(r.key)}
    return PairedView(result, baseline, cells)
