"""The tables and the paired views as Markdown and booktabs LaTeX, the tidy CSVs, the bar charts; writing them.

Column headers, arrows, decimals and the LaTeX header groups come from the metric registry
(``forsim.metrics``), row labels, kinds and rule groups from ``forsim.rows``.

A table cell reads ``mean ± std [low, high] (n/N)``: the mean and sample std over seeds, the 95 %
bootstrap interval of the mean over the evaluation episodes within seeds (``forsim.tables.stats``;
absent for S-SW, A-SW, S-WD and where the runs lack episode data) and, where seeds are missing, how
many have a result. LaTeX prints the interval small (scriptsize). A paired-view cell reads
``+d [low, high]*``: row minus baseline, its interval, ``*`` where the interval excludes 0.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from forsim.cache import atomic_write
from forsim.metrics import REGISTRY, Metric, metric_keys
from forsim.rows import IDENTITY

from .aggregate import Cell, Line, PairedView, Table, TableResult
from .runs import Run, failed_runs
from .stats import CONFIDENCE, Estimate

DASH = "—"
TEX_ARROWS = {"up": r"$\uparrow$", "down": r"$\downarrow$"}
TEX_HEADER = ("% Written by python -m forsim.tables. Needs in the preamble:\n"
              "%   \\usepackage{booktabs}\n%   \\usepackage[table]{xcolor}\n"
              "%   \\definecolor{DarkBlue}{rgb}{0.0, 0.2, 0.6}\n")


def column_groups(table: Table) -> list[tuple[str, int]]:
    """The header groups over the metric columns: ``(name, number of consecutive columns)``."""
    groups: list[tuple[str, int]] = []
    for m in table.metrics:
        name = m.group_in(table.name)
        if groups and groups[-1][0] == name:
            groups[-1] = (name, groups[-1][1] + 1)
        else:
            groups.append((name, 1))
    return groups


def _label(line: Line) -> str:
    """The row's label, ``(ref.)`` for a row not in the paper, then the line's config (``[key=value, ...]``)."""
    return line.row.label + (" (ref.)" if line.row.reference else "") + line.suffix


def _cell_text(c: Cell, metric: Metric, tex: bool) -> str:
    if c.empty:
        return "---" if tex else DASH
    mean = f"{c.mean:.{metric.decimals}f}"
    if c.mark == "best":
        mean = rf"\textbf{{{mean}}}" if tex else f"**{mean}**"
    elif c.mark == "second":
        mean = rf"\textcolor{{DarkBlue}}{{\textbf{{{mean}}}}}" if tex else f"<u>{mean}</u>"
    pm = r" $\pm$ " if tex else " ± "
    text = mean + (pm + f"{c.std:.{metric.decimals}f}" if c.n > 1 else "")
    if c.interval.has_interval:
        text += " " + _bracket(c.interval, metric.decimals, "", tex)
    if c.n < c.expected:
        text += rf"\,({c.n}/{c.expected})" if tex else f" ({c.n}/{c.expected})"
    return text


def _bracket(e: Estimate, decimals: int, sign: str, tex: bool) -> str:
    """``[low, high]`` at ``decimals`` (``sign``: ``"+"`` to sign them), small in LaTeX."""
    text = f"[{e.low:{sign}.{decimals}f}, {e.high:{sign}.{decimals}f}]"
    return rf"{{\scriptsize {text}}}" if tex else text


def to_markdown(result: TableResult) -> str:
    t = result.table
    first = [t.header] + (["Type"] if t.has_kind else [])
    head = first + [f"{m.key} {m.arrow}" for m in t.metrics]
    lines = [f"### {result.title}", "", "| " + " | ".join(head) + " |",
             "|" + "|".join([":--"] * len(first) + ["--:"] * len(t.metrics)) + "|"]
    for line in result.lines:
        first_cells = [_label(line)] + ([line.row.kind] if t.has_kind else [])
        values = [_cell_text(result.cells[line.key][m.key], m, tex=False) for m in t.metrics]
        lines.append("| " + " | ".join(first_cells + values) + " |")
    lines += ["", f"Mean ± std over seeds [{CONFIDENCE:.0%} bootstrap interval over the evaluation episodes within "
              "seeds, where the metric is a ratio of per-episode parts and the runs have episode_metrics.csv]; "
              f"**best**, <u>second best</u> per column among the paper's rows ((ref.) rows are not ranked); "
              f"(n/N): seeds with a result; {DASH}: no result."]
    return "\n".join(lines)


def _tex_escape(text: str) -> str:
    for a, b in (("&", r"\&"), ("%", r"\%"), ("_", r"\_"), ("#", r"\#"), ("−", "$-$")):
        text = text.replace(a, b)
    return text.replace("*", r"\textsuperscript{*}")


def to_latex(result: TableResult) -> str:
    t = result.table
    lead = 2 if t.has_kind else 1
    spec = "l" * lead + "c" * len(t.metrics)
    groups, rules, start = [], [], lead + 1
    for name, width in column_groups(t):
        groups.append(rf"\multicolumn{{{width}}}{{c}}{{\textbf{{{name}}}}}")
        rules.append(rf"\cmidrule(lr){{{start}-{start + width - 1}}}")
        start += width
    first = [rf"\textbf{{{t.header}}}"] + ([r"\textbf{Type}"] if t.has_kind else [])
    metrics = [f"{_tex_escape(m.key)} {TEX_ARROWS[m.direction]}" for m in t.metrics]
    lines = [r"\begin{table}[t]", r"\centering",
             rf"\caption{{{_tex_escape(result.title)}. Mean $\pm$ std over seeds "
             rf"[{_tex_escape(f'{CONFIDENCE:.0%}')} bootstrap interval over the evaluation episodes within seeds], "
             r"\textbf{best} and \textcolor{DarkBlue}{\textbf{second best}} per column among the paper's rows "
             r"((ref.) rows are not ranked).}",
             rf"\begin{{tabular}}{{{spec}}}", r"\toprule",
             " & ".join(first + groups) + r" \\", " ".join(rules),
             " & ".join([""] * lead + metrics) + r" \\", r"\midrule"]
    group = t.rows[0].group
    for line in result.lines:
        if line.row.group != group:
            lines.append(r"\midrule")
            group = line.row.group
        cells = [_tex_escape(_label(line))] + ([_tex_escape(line.row.kind)] if t.has_kind else [])
        cells += [_cell_text(result.cells[line.key][m.key], m, tex=True) for m in t.metrics]
        lines.append(" & ".join(cells) + r" \\")
    lines += [r"\bottomrule", r"\end{tabular}", r"\end{table}"]
    return "\n".join(lines)


# --- the paired view ---------------------------------------------------------------------------------


def _paired_text(e: Estimate, metric: Metric, tex: bool) -> str:
    if not np.isfinite(e.value):
        return "---" if tex else DASH
    text = f"{e.value:+.{metric.decimals}f}"
    if e.has_interval:
        text += " " + _bracket(e, metric.decimals, "+", tex) + ("*" if e.excludes_zero else "")
    return text


def paired_title(view: PairedView) -> str:
    base = view.baseline_row
    return f"Paired differences vs {base.label if base else view.baseline}: {view.result.title}"


PAIRED_LEGEND = (f"Row − baseline: the mean over seeds of the per-seed difference over the paired evaluation episodes "
                 f"(same seed, same evaluation episode seed); [{CONFIDENCE:.0%} bootstrap interval, resampling the "
                 "pairs within seeds]; *: the interval excludes 0; no interval: "
                 f"{', '.join(m.key for m in REGISTRY if m.parts is None)} (not ratios of per-episode parts: the "
                 f"difference of the metrics.csv values) or no episode data; {DASH}: no run.")


def paired_markdown(view: PairedView) -> str:
    lines = [f"### {paired_title(view)}", ""]
    if view.note:
        return "\n".join(lines + [f"No paired view: {view.note}."])
    t = view.result.table
    lines += ["| " + " | ".join([t.header] + [f"{m.key} {m.arrow}" for m in t.metrics]) + " |",
              "|" + "|".join([":--"] + ["--:"] * len(t.metrics)) + "|"]
    for label, cells in _paired_lines(view):
        values = [_paired_text(cells[m.key], m, tex=False) if cells else DASH for m in t.metrics]
        lines.append("| " + " | ".join([label] + values) + " |")
    return "\n".join(lines + ["", PAIRED_LEGEND] + _unpaired_note(view))


def paired_latex(view: PairedView) -> str:
    if view.note:
        return f"% {paired_title(view)}: no paired view: {view.note}."
    t = view.result.table
    lines = [r"\begin{table}[t]", r"\centering",
             rf"\caption{{{_tex_escape(paired_title(view) + '. ' + PAIRED_LEGEND).replace(DASH, '---')}}}",
             rf"\begin{{tabular}}{{l{'c' * len(t.metrics)}}}", r"\toprule",
             " & ".join([rf"\textbf{{{t.header}}}"] + [f"{_tex_escape(m.key)} {TEX_ARROWS[m.direction]}"
                                                       for m in t.metrics]) + r" \\", r"\midrule"]
    for label, cells in _paired_lines(view):
        values = [_paired_text(cells[m.key], m, tex=True) if cells else "---" for m in t.metrics]
        lines.append(" & ".join([_tex_escape(label)] + values) + r" \\")
    lines += [r"\bottomrule", r"\end{tabular}", r"\end{table}"]
    return "\n".join(lines + [f"% {x}" for x in _unpaired_note(view)])


def _paired_lines(view: PairedView) -> list[tuple[str, dict[str, Estimate] | None]]:
    """``(label, cells)`` of each line of the table but the baseline row's, in table order: one per comparable
    baseline line (``Pair``), or one without cells (a dash) where it has no run or none is comparable."""
    out = []
    for line in view.result.lines:
        if line.row.key == view.baseline:
            continue
        pairs = [p for p in view.pairs if p.line == line]
        out += [(_label(line) + (f" vs {_label(p.base)}" if p.base.config else ""), p.cells) for p in pairs] \
            or [(_label(line), None)]
    return out


def _unpaired_note(view: PairedView) -> list[str]:
    if not view.unpaired:
        return []
    return [f"No baseline line of the same config for: {'; '.join(_label(x) for x in view.unpaired)} (the keys "
            "both lines name differ)."]


# --- the failed jobs ---------------------------------------------------------------------------------------


def _failed_lines(failed: Sequence[Run]) -> list[str]:
    return [f"{r.path}: {r.failure}" for r in failed]


def failed_markdown(failed: Sequence[Run]) -> str:
    """The failed jobs (``runs.failed_runs``): each folder and the gist of its ``FAILED``."""
    return "\n".join([f"### Failed runs ({len(failed)})", "", *(f"- {x}" for x in _failed_lines(failed))])


# --- the tidy CSVs and writing -------------------------------------------------------------------------


def results_frame(runs: Sequence[Run]) -> pd.DataFrame:
    """The tidy per-run table: identity, status, reason, the gist of its ``FAILED`` (if any), folder, the table
    lines it fed (``table:line key``) and the metrics."""
    keys = metric_keys()
    rows = [{**r.identity(), "status": r.status, "reason": r.reason, "failed": r.failure or "", "path": str(r.path),
             "tables": ";".join(f"{k}:{v}" for k, v in sorted(r.tables.items())),
             **{m: r.metrics.get(m, math.nan) for m in keys}} for r in runs]
    return pd.DataFrame(rows, columns=[*IDENTITY, "status", "reason", "failed", "path", "tables", *keys])


def bars_frame(result: TableResult) -> pd.DataFrame:
    """``forsim.viz.plot_metric_bars``'s input: ``TableResult.frame`` (mean, std, n per metric) and each cell's 95 %
    bootstrap interval (``low``, ``high``: NaN where it has none) and mark (``best`` / ``second`` / ``""``)."""
    frame = result.frame()
    frame.index = [_label(line) for line in result.lines]  # as the table prints them: "(ref.)" marks a reference row
    for m in result.table.columns:
        cells = [result.cells[line.key][m] for line in result.lines]
        frame[(m, "low")] = [c.interval.low for c in cells]
        frame[(m, "high")] = [c.interval.high for c in cells]
        frame[(m, "mark")] = [c.mark for c in cells]
    return frame


def _write_text(path: Path, text: str) -> Path:
    atomic_write(path, lambda tmp: Path(tmp).write_text(text))
    return path


def write_outputs(markdown: str, results: Sequence[TableResult], runs: Sequence[Run], out: Path,
                  figures: bool = True, curves: bool = True, views: Sequence[PairedView] = ()) -> list[Path]:
    """Write ``tables.md`` (``markdown``: the tables' ``to_markdown`` and the paired views'
    ``paired_markdown``), ``tables.tex`` (the tables, then the paired views), ``results.csv``,
    ``tables.csv`` (every cell: ``TableResult.tidy``), ``paired.csv`` (every paired difference:
    ``PairedView.tidy``), a bar chart per table (``figures``) and every run's training curves (``curves``);
    returns the paths, these five first."""
    out.mkdir(parents=True, exist_ok=True)
    failed = failed_runs(runs)
    tex = "\n\n".join([to_latex(r) for r in results] + [paired_latex(v) for v in views]
                       + ([f"% Failed runs ({len(failed)}):\n" + "\n".join(f"%   {x}" for x in _failed_lines(failed))]
                          if failed else []))
    files = [_write_text(out / "tables.md", markdown + "\n"),
             _write_text(out / "tables.tex", TEX_HEADER + "\n" + tex + "\n")]
    frames = {"results.csv": results_frame(runs),
              "tables.csv": pd.concat([r.tidy() for r in results], ignore_index=True),
              "paired.csv": pd.concat([v.tidy() for v in views] or [PairedView.tidy_columns()], ignore_index=True)}
    for name, frame in frames.items():
        atomic_write(out / name, lambda p, frame=frame: frame.to_csv(p, index=False))
        files.append(out / name)
    if figures or curves:
        from forsim import viz

        if figures:
            for r in results:
                suffix = "" if sum(x.table.name == r.table.name for x in results) == 1 else f"_{r.env}_{r.budget}"
                files.append(viz.plot_metric_bars(bars_frame(r), r.table.columns,
                                                  out / f"bars_{r.slug}{suffix.replace('/', '_')}.png", title=r.title))
        if curves:
            files += [viz.plot_training_curves(run.path) for run in runs
                      if run.scenario is None and viz.scalar_files(run.path)]
    return files
