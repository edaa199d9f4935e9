"""The table definitions, which tables a set of runs produces, the cells (mean ± std over seeds and a
bootstrap interval over the evaluation episodes within seeds, ``forsim.tables.stats``) and the paired
differences against a baseline row.

A table's rows are ``forsim.rows.rows_of(name)`` and its columns ``forsim.metrics.table_metrics(name)``;
the rule that chooses the tables is in the package docstring (``forsim.tables``).

A row's runs are split into *lines* by their config (``Run.config``: every key but ``runs.NOT_RESULTS``), so
that runs of different configs never share a cell: a line is a row and the values of the keys that tell its
runs apart (``lines_of``), shown in its label (``RIFT-Pluto [algo.optimizer.lr=0.0003]``). The keys a line
names are those that vary among its row's runs and those outside the row's own config groups
(``ROW_GROUPS``: ``algo``, ``demos``, ``rollout``, ``others``) that vary among the table's runs
(``context_keys``: ``model.horizon``, ``env.cbv_slots``, ...). Two lines are *comparable* where they agree on
every key both name (``comparable``): the paired view takes each line against every comparable line of the
baseline row, and ``forsim.claims`` judges a claim on each comparable choice of one line per row.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from forsim.metrics import Metric, table_metrics
from forsim.rows import IDENTITY_KEYS, ROWS, Row, row_of, rows_of

from .runs import ABSENT, Run, label_keys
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


# --- lines: a row's runs split by their config ------------------------------------------------------

# The config groups that rows choose by name (``Row.choices`` of a ``<group>.name``), and the single keys they choose
# (``reward.v_max``): these vary from row to row by definition.
ROW_GROUPS = frozenset(IDENTITY_KEYS[k].split(".")[0] for r in ROWS for k in r.choices
                       if IDENTITY_KEYS[k].endswith(".name") or "." not in IDENTITY_KEYS[k])
ROW_KEYS = frozenset(IDENTITY_KEYS[k] for r in ROWS for k in r.choices
                     if IDENTITY_KEYS[k].split(".")[0] not in ROW_GROUPS)
UNKNOWN = (("config", "unknown (no readable .hydra/config.yaml)"),)


@dataclass(frozen=True)
class Line:
    """One line of a table: ``row`` and the values of the config keys that tell its runs apart from other
    runs (``config``: ``(key, value)`` pairs; empty where nothing does)."""

    row: Row
    config: tuple[tuple[str, str], ...] = ()

    @property
    def config_text(self) -> str:
        return ", ".join(f"{k}={v}" for k, v in self.config)

    @property
    def suffix(self) -> str:
        return f" [{self.config_text}]" if self.config else ""

    @property
    def key(self) -> str:
        """The row key, and the config where there is one (``rift [algo.optimizer.lr=0.0003]``)."""
        return self.row.key + self.suffix

    @property
    def label(self) -> str:
        return self.row.label + self.suffix


def context_keys(runs: Sequence[Run]) -> list[str]:
    """The keys outside ``ROW_GROUPS`` that tell the configs of ``runs`` apart (see the module docstring)."""
    return label_keys([r.config for r in runs if r.config is not None],
                      keep=lambda key: key.split(".")[0] not in ROW_GROUPS and key not in ROW_KEYS)


def lines_of(row: Row, members: Sequence[Run], context: Sequence[str] = ()) -> list[tuple[Line, list[Run]]]:
    """``members`` (runs of ``row``) split by config: ``(line, its runs)``, ordered by the config's values.
    A line names the keys that vary among ``members`` and the ``context`` keys; a run without a readable
    config joins its row's runs where they all agree, else is a line of its own (``UNKNOWN``)."""
    known = [r.config for r in members if r.config is not None]
    own = label_keys(known)
    keys = sorted({*own, *context}, key=lambda k: (not k.endswith(".name"), k))
    lines: dict[tuple, tuple[Line, list[Run]]] = {}
    for r in members:
        if r.config is None:
            config = UNKNOWN if own else None  # None: the row's (only) config, once a run names it
        else:
            config = tuple((k, r.config.get(k, ABSENT)) for k in keys)
        lines.setdefault(config, (None, []))[1].append(r)
    if None in lines and len(lines) > 1:  # the runs without a config join the one config of their row
        lone = lines.pop(None)[1]
        next(iter(lines.values()))[1].extend(lone)
    out = [(Line(row, config if config is not None else UNKNOWN if keys else ()),
            sorted(runs, key=lambda r: str(r.path))) for config, (_, runs) in lines.items()]
    return sorted(out, key=lambda line: (line[0].config == UNKNOWN, [_number_first(v) for _, v in line[0].config]))


def _number_first(value: str) -> tuple[int, float, str]:
    """Sort numbers by value (``8`` before ``10``), then text."""
    try:
        return 0, float(value), ""
    except ValueError:
        return 1, 0.0, value


def comparable(a: Line, b: Line) -> bool:
    """Whether two lines agree on every config key both name (see the module docstring)."""
    theirs = dict(b.config)
    return all(theirs[k] == v for k, v in a.config if k in theirs)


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
    return sorted(chosen, key=lambda c: (TABLES.index(c[0]), env_order(c[1]), str(c[2])))


def env_order(env: str | None) -> tuple[str, str, str]:
    """The sort key of a table's env (``Run.table_env``): the env, then the world, a mix before its scenarios
    (``mix@torch``, then ``mix/highway@torch``, ...: the package docstring's "each table of the mix is followed by
    one per scenario"). A plain sort of the text would put ``mix/highway@torch`` before ``mix@torch`` (``/`` sorts
    before ``@``), so that on ``world=torch`` a scenario's table and paired view came first and read as the mix's."""
    name, _, world = str(env).partition("@")
    base, _, scenario = name.partition("/")
    return base, world, scenario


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
    cells: dict[str, dict[str, Cell]]  # line key -> metric -> cell
    warnings: list[str]
    runs: dict[str, dict[int, Run]] = field(default_factory=dict)  # line key -> seed -> the ok run of the cells
    lines: list[Line] = field(default_factory=list)  # the table's lines, in row order (``lines_of``)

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
        data = {(m, s): [getattr(self.cells[line.key][m], s) for line in self.lines]
                for m in self.table.columns for s in ("mean", "std", "n")}
        return pd.DataFrame(data, index=[line.label for line in self.lines])

    def tidy(self) -> pd.DataFrame:
        """One row per (table line, metric): its row key, config (``Line.config_text``) and label, mean, std and n
        over seeds, the seeds expected, the 95 % bootstrap interval (``ci_low``, ``ci_high``; empty where none),
        its episodes and why it is missing."""
        return pd.DataFrame([
            {"table": self.table.name, "env": self.env, "budget": self.budget, "row": line.row.key,
             "config": line.config_text, "label": line.label, "metric": m, "mean": c.mean, "std": c.std, "n": c.n,
             "expected": c.expected, "ci_low": c.interval.low, "ci_high": c.interval.high,
             "episodes": c.interval.episodes, "no_interval": "" if c.empty or c.interval.has_interval
             else c.interval.reason}
            for line in self.lines for m in self.table.columns for c in (self.cells[line.key][m],)])


def _mark_best(cells: dict[str, dict[str, Cell]], metrics: Sequence[Metric], lines: Sequence[Line]) -> None:
    """Best and second best per column by the metric's direction, compared at the printed precision
    so that ties share the mark. Reference rows (not in the paper) are shown but never ranked."""
    ranked = [line.key for line in lines if not line.row.reference]
    for m in metrics:
        present = [c for key in ranked if not (c := cells[key][m.key]).empty]
        values = sorted({round(c.mean, m.decimals) for c in present}, reverse=m.direction == "up")
        for c in present:
            v = round(c.mean, m.decimals)
            c.mark = "best" if v == values[0] else "second" if len(values) > 1 and v == values[1] else ""


def one_per_seed(key: str, members: Sequence[Run], warnings: list[str]) -> dict[int, Run]:
    """The run of each seed: of several (of one config: ``lines_of`` has split the others off), the first (by
    path) with a result."""
    by_seed: dict[int, Run] = {}
    for r in members:
        if r.seed in by_seed:
            keep = by_seed[r.seed] if by_seed[r.seed].status == "ok" or r.status != "ok" else r
            other = r if keep is by_seed[r.seed] else by_seed[r.seed]
            warnings.append(f"{key} seed {r.seed}: several runs of the same config, using {keep.path} "
                            f"(not {other.path})")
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
    """One table over the runs assigned to it (``run.tables``: the row key, made the line key here) with this
    env and budget, a line per config of a row (``lines_of``). The seeds expected of every line are those that
    occur in the table."""
    seeds = sorted({r.seed for r in runs if r.seed is not None})
    warnings: list[str] = []
    cells: dict[str, dict[str, Cell]] = {}
    members_ok: dict[str, dict[int, Run]] = {}
    lines: list[Line] = []
    context = context_keys(runs)
    for row in table.rows:
        members = [r for r in runs if r.tables.get(table.name) == row.key]
        if not members:
            warnings.append(f"{row.key}: no run (row left empty)")
        for line, line_runs in lines_of(row, members, context) if members else [(Line(row), [])]:
            key = line.key
            lines.append(line)
            for r in line_runs:
                r.tables[table.name] = key
            by_seed = one_per_seed(key, line_runs, warnings)
            for s in seeds if line_runs else ():
                r = by_seed.get(s)
                if r is None:
                    warnings.append(f"{key} seed {s}: no run folder (not run)")
                elif r.status != "ok":
                    warnings.append(f"{key} seed {s}: {r.reason} [{r.path}]")
            ok = {s: by_seed[s] for s in seeds if s in by_seed and by_seed[s].status == "ok"}
            cells[key] = {m.key: _with_interval(_cell(key, m.key, list(ok.values()), len(seeds), warnings), m, ok)
                          for m in table.metrics}
            warnings += _missing_intervals(key, cells[key], table.metrics)
            members_ok[key] = ok
    _mark_best(cells, table.metrics, lines)
    prefix = f"Table {table.name} ({env}, {budget}): "
    return TableResult(table, env, budget, seeds, cells, [prefix + w for w in warnings], members_ok, lines)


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
class Pair:
    """A line of a paired view: ``line`` minus ``base`` (a comparable line of the baseline row), per metric."""

    line: Line
    base: Line
    cells: dict[str, Estimate]

    @property
    def key(self) -> str:
        """The line's key, and the baseline line's where the baseline row has a config."""
        return self.line.key + (f" vs {self.base.key}" if self.base.config else "")


@dataclass
class PairedView:
    """Every other line of a table minus each comparable line of its ``baseline`` row (``comparable``), per
    metric (``forsim.tables.stats.paired_difference``); ``note`` says why there is no view (the baseline is not
    a row of the table, or has no run), and then ``pairs`` is empty; ``unpaired``: the lines with runs that no
    baseline line is comparable with."""

    result: TableResult
    baseline: str
    pairs: list[Pair]
    note: str = ""
    unpaired: list[Line] = field(default_factory=list)

    @property
    def cells(self) -> dict[str, dict[str, Estimate]]:
        """Pair key -> metric -> row minus baseline."""
        return {p.key: p.cells for p in self.pairs}

    @property
    def baseline_row(self) -> Row | None:
        return next((r for r in self.result.table.rows if r.key == self.baseline), None)

    COLUMNS = ("table", "env", "budget", "row", "config", "baseline", "baseline_config", "metric", "difference",
               "ci_low", "ci_high", "seeds", "pairs", "excludes_zero", "no_interval")

    @classmethod
    def tidy_columns(cls) -> pd.DataFrame:
        """An empty ``tidy`` frame (no paired view at all)."""
        return pd.DataFrame(columns=list(cls.COLUMNS))

    def tidy(self) -> pd.DataFrame:
        """One row per (pair, metric): the difference, its interval, seeds, pairs, whether it excludes 0."""
        res = self.result
        return pd.DataFrame([
            {"table": res.table.name, "env": res.env, "budget": res.budget, "row": p.line.row.key,
             "config": p.line.config_text, "baseline": self.baseline, "baseline_config": p.base.config_text,
             "metric": m, "difference": e.value, "ci_low": e.low, "ci_high": e.high, "seeds": e.seeds,
             "pairs": e.episodes, "excludes_zero": e.excludes_zero, "no_interval": "" if e.has_interval else e.reason}
            for p in self.pairs for m, e in p.cells.items()], columns=list(self.COLUMNS))


def paired_view(result: TableResult, baseline: str) -> PairedView:
    """The paired differences of every other line of ``result`` with runs against each comparable line of the
    row ``baseline`` (a row key of ``forsim.rows``) with runs, per metric of the table."""
    if baseline not in {r.key for r in result.table.rows}:
        return PairedView(result, baseline, [], f"{baseline} is not a row of Table {result.table.name}")
    bases = [line for line in result.lines if line.row.key == baseline and result.runs.get(line.key)]
    if not bases:
        return PairedView(result, baseline, [], f"the baseline row {baseline} has no run")
    pairs, unpaired = [], []
    for line in result.lines:
        if line.row.key == baseline or not result.runs.get(line.key):
            continue
        against = [b for b in bases if comparable(line, b)]
        unpaired += [] if against else [line]
        pairs += [Pair(line, b, {m.key: paired_difference(result.runs[line.key], result.runs[b.key], m)
                                 for m in result.table.metrics}) for b in against]
    return PairedView(result, baseline, pairs, unpaired=unpaired)
