"""The results page: ``python -m forsim.report <sweep folder> [<sweep folder> ...] [--out docs]
[--fidelity <folder or csv>] [--setting <sweep folder>] [--gif-run <run folder>]``.

Writes ``<out>/results.md`` and its figures ``<out>/figures/*.png`` from the run folders alone: nothing is trained
or evaluated again, and every number on the page is read from the folders given (``metrics.csv``,
``episode_metrics.csv``, ``scenario_metrics.csv``, ``finetune/scalars/``, ``run.log``, ``.hydra/``, the sweep's
``multirun.yaml``; the fidelity CSVs of ``--fidelity``), through the functions that make the tables and the claims
(``forsim.tables.make_tables``, ``forsim.tables.render``, ``forsim.claims.judge_all``): one implementation of each
statistic, so that the page shows what ``python -m forsim.tables`` and ``python -m forsim.claims`` show.

The page, in order:

1. **The tables** (I, II, III: every table with a result from a run that no table before it holds, so that
   ``sweep=main`` shows Table I alone, its RIFT and ForSim runs being Table II's rows too, while ``sweep=all`` shows
   all three, complete or not), each table of the whole env (``env=mix``) with its 95 % bootstrap intervals, its
   interval figure (``forsim.viz.plot_metric_bars``: the rows with a result only) and its paired view against RIFT's
   row (Table II: Trajectory Tracking*, RIFT's choices; Table III, which has no RIFT row: ForSim's), then the same per
   scenario of the mix.
2. **The claims** C1-C3 and "R above IL's" (C4): a verdict per claim per env (the whole mix, then each scenario),
   then ``forsim.claims``' own table with each part's paired difference and interval; a claim whose rows have no
   run is "not testable", and the page names the sweep that runs them.
3. **The fidelity** of the virtual worlds, from ``python -m forsim.bench fidelity``'s ``fidelity.csv`` (and
   ``fidelity_differences.csv`` beside it) where ``--fidelity`` gives one, with its chart
   (``forsim.bench.fidelity.plot``); else the command that makes it.
4. **What differs from the paper's setting**: CARLA -> highway-env's scenarios, 0.1 s ticks -> 0.5 s decisions,
   nuPlan logs -> ``demos=human``, each with the runs' own settings (read from their configs), its measured effect
   where these folders measure one (each row at another value of a swept key against the same row at the sweep's,
   e.g. the runs of ``--setting`` folders: runs that change a setting of the main folders' runs, kept out of the
   tables and claims; IL on matched logs against IL; RIFT's velocity bound against RIFT), and the section of
   ``docs/reference.md`` that discusses it. No number is printed that the folders do not hold.
5. **Training curves**: RIFT's and ForSim's fine-tuning scalars side by side, every seed (``finetune/scalars``).
6. **A junction episode** (``--gif-run``): frames of ``forsim.viz.save_episode_gif``'s rendering of a roundabout or
   intersection episode of that run, tiled in one PNG; it needs the run's pre-trained model in the cache, and is
   skipped with a note where there is none (nothing is pre-trained here).
7. **How it was made**: each sweep's command (its ``multirun.yaml``; runs made by another launch, e.g. copied from
   another sweep folder, with their own command from ``.hydra/hydra.yaml``), the code's commit (the runs record
   none: ``git rev-parse HEAD`` at report time, labelled so), the machine (of the report; the runs' threads line from
   ``run.log``), each sweep's wall time (from the runs' ``run.log`` time stamps, else their files' times: the
   earliest start to the latest end, the sum of the runs' own times, and whether it ran in parts, was resumed or
   holds copied or unfinished runs) and how to run it on a cluster (the README's SLURM line).

Bad input fails early, exit 2, writing nothing: a folder that does not exist, is a file or a run folder, or holds
no run folder; an ``--out`` whose parent does not exist or that lies inside a run folder; a ``--fidelity`` without
a readable ``fidelity.csv``; a ``--gif-run`` that is not a run folder; folders whose runs make no table.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import logging
import math
import os
import platform
import re
import shlex
import sys
import tempfile
import textwrap
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path

import pandas as pd

from forsim.cache import atomic_write
from forsim.provenance import CODE_PREFIX, MACHINE_PREFIX, code_version

log = logging.getLogger("forsim.report")

REPO = Path(__file__).resolve().parents[1]
REFERENCE = REPO / "docs" / "reference.md"
FIDELITY_COLUMNS = ("pair", "stage", "measure", "value", "low", "high")
GAP_S = 120.0  # [s] a pause longer than this between runs of a sweep (no run going) splits it into parts
FRAMES = 6  # the junction strip's frames
STRIP_S = 20.0  # [s] of the junction episode rendered (at most; the evaluation's duration where shorter)


class BadInput(ValueError):
    """The command's input cannot make a page; the message says what and how to fix it. Nothing is written."""


# --- checking the input ---------------------------------------------------------------------------


def _has_run_folder(folder: Path) -> bool:
    """Whether a run folder (``metrics.csv``, ``.hydra/config.yaml`` or ``FAILED``) lies below ``folder``."""
    for dirpath, dirnames, filenames in os.walk(folder):
        if "metrics.csv" in filenames or "FAILED" in filenames or (Path(dirpath) / ".hydra" / "config.yaml").exists():
            return True
        dirnames[:] = [d for d in dirnames if d != ".hydra"]
    return False


def _is_run_folder(folder: Path) -> bool:
    return any((folder / name).exists() for name in ("metrics.csv", ".hydra/config.yaml", "FAILED"))


def check_folders(folders: Sequence[str | Path]) -> list[Path]:
    """The sweep folders, or ``BadInput`` naming the first that is not one and the fix."""
    if not folders:
        raise BadInput("no sweep folder given: python -m forsim.report outputs/sweeps/main [more sweeps] --out docs")
    out = []
    for f in folders:
        p = Path(f)
        if not p.exists():
            raise BadInput(f"{f}: no such folder. Give a sweep folder (hydra.sweep.dir of `python -m forsim.run -m "
                           "sweep=main`, e.g. outputs/sweeps/main)")
        if not p.is_dir():
            raise BadInput(f"{f}: a file, not a sweep folder. Give the folder a sweep wrote (e.g. outputs/sweeps/main)")
        if _is_run_folder(p):
            raise BadInput(f"{f}: a run folder, not a sweep folder. Give the sweep folder that holds it ({p.parent}), "
                           f"or make its tables with python -m forsim.tables {f} --out DIR")
        if not _has_run_folder(p):
            raise BadInput(f"{f}: no run folder below it (a folder with metrics.csv or .hydra/config.yaml), so it is "
                           "not a sweep folder. Give the folder a sweep wrote (hydra.sweep.dir, e.g. "
                           "outputs/sweeps/main), or run the sweep first: python -m forsim.run -m sweep=main")
        out.append(p)
    return out


def check_out(out: str | Path) -> Path:
    where = Path(out)
    if where.exists() and not where.is_dir():
        raise BadInput(f"--out {out}: a file, not a folder")
    parent = where.resolve().parent
    if not parent.is_dir():
        raise BadInput(f"--out {out}: its parent folder {parent} does not exist: create it, or give another --out")
    return where


def check_fidelity(source: str | Path) -> Path:
    """The ``fidelity.csv`` of ``source`` (the file, or the folder ``python -m forsim.bench fidelity --out`` wrote)."""
    p = Path(source)
    how = "python -m forsim.bench fidelity --out DIR writes DIR/fidelity.csv"
    if not p.exists():
        raise BadInput(f"--fidelity {source}: no such file or folder ({how})")
    csv = p / "fidelity.csv" if p.is_dir() else p
    if not csv.is_file():
        raise BadInput(f"--fidelity {source}: no fidelity.csv in it ({how})")
    try:
        frame = pd.read_csv(csv)
    except Exception as err:  # noqa: BLE001 - whatever the parser says, the file is unusable
        raise BadInput(f"--fidelity {source}: unreadable {csv.name} ({type(err).__name__}: {err})") from err
    missing = [c for c in FIDELITY_COLUMNS if c not in frame.columns]
    if missing:
        raise BadInput(f"--fidelity {source}: {csv.name} lacks the column(s) {', '.join(missing)}: not a fidelity "
                       f"result ({how})")
    return csv


def check_gif_run(run: str | Path) -> Path:
    p = Path(run)
    if not (p / ".hydra" / "overrides.yaml").is_file():
        what = "no such folder" if not p.is_dir() else "not a forsim run folder (no .hydra/overrides.yaml)"
        raise BadInput(f"--gif-run {run}: {what}")
    return p


# --- markdown helpers -----------------------------------------------------------------------------


def slug(heading: str) -> str:
    """GitHub's anchor of a Markdown heading."""
    text = re.sub(r"[^\w\- ]", "", heading.strip().lower())
    return text.replace(" ", "-")


def _demote(markdown: str, levels: int = 1) -> str:
    return "\n".join("#" * levels + line if line.startswith("#") else line for line in markdown.splitlines())


def _rel(target: Path, out: Path) -> str:
    return Path(os.path.relpath(target.resolve(), out.resolve())).as_posix()


def reference_link(prefix: str, out: Path) -> str:
    """A link to the section of ``docs/reference.md`` whose heading starts with ``prefix`` (the file alone where
    there is no such heading)."""
    name = "docs/reference.md"
    if not REFERENCE.exists():
        return f"`{name}`"
    heading = next((line.lstrip("#").strip() for line in REFERENCE.read_text().splitlines()
                    if line.startswith("#") and line.lstrip("#").strip().startswith(prefix)), None)
    target = _rel(REFERENCE, out)
    if heading is None:
        return f"[{name}]({target})"
    title = re.sub(r"\s*\(.*\)$", "", heading)
    return f"[{name}, \"{title}\"]({target}#{slug(heading)})"


def _md(text: str) -> str:
    """Row labels' ``*`` (Table II's constant-action rows) as literal asterisks, not emphasis."""
    return text.replace("*", r"\*")


def _file_name(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", text).strip("_")


def _where(result) -> str:
    return ", ".join(x for x in (f"env={result.env}" if result.env else "",
                                 f"budget={result.budget}" if result.budget else "") if x)


# --- the tables -----------------------------------------------------------------------------------


@dataclass
class Page:
    markdown: str
    path: Path
    figures: list[Path]
    warnings: list[str]
    notes: list[str] = field(default_factory=list)  # what was skipped and why


def _scenario_of(env: str | None) -> str | None:
    name = str(env).partition("@")[0]
    return name.partition("/")[2] or None


def baseline_of(table) -> tuple[str, str]:
    """The row a table's paired view is taken against, and why: RIFT's (the row with RIFT's choices: Table I's
    ``rift``, Table II's Trajectory Tracking*), else ForSim's (Table III has no RIFT row; its claim C3 is
    Stepwise Prediction against the others)."""
    from forsim.rows import rows_of

    rift, forsim = (next(r for r in rows_of("I") if r.key == key) for key in ("rift", "forsim"))
    row = next((r for r in table.rows if r.choices == rift.choices), None)
    if row is not None:
        return row.key, ""
    row = next(r for r in table.rows if r.choices == forsim.choices)
    return row.key, f"Table {table.name} has no row with RIFT's choices: against {row.label}, ForSim's row"


def shown_tables(report) -> tuple[list, list[str]]:
    """The tables the page shows, in order I, II, III: those with a result from a run that no table shown before
    holds (so ``sweep=main`` shows Table I alone: Table II's RIFT and ForSim rows are Table I's runs); and a note
    per table left out."""
    kept, seen, notes = [], set(), []
    for name in dict.fromkeys(r.table.name for r in report.results):
        results = [r for r in report.results if r.table.name == name]
        whole = [r for r in results if _scenario_of(r.env) is None]
        paths = {run.path.resolve() for r in whole for seeds in r.runs.values() for run in seeds.values()}
        rows = list(dict.fromkeys(line.label for r in whole for line in r.lines if r.runs.get(line.key)))
        if paths - seen:
            kept += results
            seen |= paths
        elif rows:
            notes.append(f"Table {name} is not shown: its rows with a result ({', '.join(rows)}) are runs of the "
                         "tables above")
    return kept, notes


def tables_section(results_shown, figures: Path, out: Path, made: list[Path], left_out: list[str]) -> str:
    """Each table, whole env first, then its scenarios: the table, its interval figure, its paired view (against
    ``baseline_of`` the table)."""
    from forsim import viz
    from forsim.tables import paired_view
    from forsim.tables.render import bars_frame, paired_markdown, to_markdown

    parts = []
    for name in dict.fromkeys(r.table.name for r in results_shown):
        results = [r for r in results_shown if r.table.name == name]
        table = results[0].table
        baseline, why = baseline_of(table)
        parts.append(f"## Table {name}: {table.caption}")
        wholes = [r for r in results if _scenario_of(r.env) is None]
        scen = [r for r in results if _scenario_of(r.env) is not None]
        parts.append(
            f"{len(results)} table(s): {', '.join(_where(r) for r in wholes)}"
            + (f", then per scenario ({', '.join(sorted({_scenario_of(r.env) for r in scen}))}): the same rows on "
               "that scenario's evaluation episodes alone" if scen else "") + "."
            + (f" The paired views: {why}." if why else ""))
        for r in results:
            scenario = _scenario_of(r.env)
            parts.append(f"### {_where(r)}" + (f" (scenario {scenario})" if scenario else
                                                (" (the whole mix)" if str(r.env).startswith("mix") else "")))
            parts.append(_demote(to_markdown(r)))
            png = figures / f"bars_table_{name}_{_file_name(f'{r.env}_{r.budget}')}.png"
            frame = bars_frame(r)
            made.append(viz.plot_metric_bars(frame, r.table.columns, png, title=r.title))
            has = frame[[(m, "mean") for m in r.table.columns]].notna().any(axis=1)
            drawn, hidden = list(frame.index[has.to_numpy()]), list(frame.index[~has.to_numpy()])
            parts.append(f"![Table {name}, {_where(r)}: each metric per row with its 95 % interval]({_rel(png, out)})")
            parts.append("*" + _md(f"Figure: Table {name}, {_where(r)}: the mean over seeds of each row with a result "
                                   f"({', '.join(drawn)}), the 95 % bootstrap interval as error bar (± the std over "
                                   "seeds where the metric has no interval)"
                                   + (f"; not drawn, no result: {', '.join(hidden)}" if hidden else "")) + ".*")
            parts.append(_demote(paired_markdown(paired_view(r, baseline))))
    return "\n\n".join(parts + [f"*{_md(note)}.*" for note in left_out])


# --- the claims -----------------------------------------------------------------------------------


def _sweep_for(row) -> str:
    """The sweep (``sweeps/<name>.yaml``) that runs ``row``: its table's, or the ablations'."""
    from importlib import resources

    from forsim.config import SWEEPS_MODULE, sweep_names

    want = "${forsim.ablations:" if row.ablation else "${forsim.presets:" + row.table + "}"
    for name in sweep_names():
        text = resources.files(SWEEPS_MODULE).joinpath(f"{name}.yaml").read_text()
        if want in text and (not row.ablation or "${forsim.presets:" not in text):
            return name
    return "all"


def _verdict_cell(res) -> str:
    """A claim's verdict and each part's estimate with its interval (``forsim.claims``' numbers, compactly)."""
    from forsim.claims import CONTRADICTED, SUPPORTED
    from forsim.metrics import get_metric

    verdict = (f"**{res.verdict}**" if res.verdict in (SUPPORTED, CONTRADICTED) else res.verdict) \
        + res.verdict_text[len(res.verdict):].replace("*", r"\*")
    if res.missing:
        return "not testable (rows missing)"
    parts = []
    for part, e, v in res.parts:
        d, sign = get_metric(part.metric).decimals, "" if part.baseline is None else "+"
        value = f"{e.value:{sign}.{d}f}" if math.isfinite(e.value) else "no value"
        bounds = f" [{e.low:{sign}.{d}f}, {e.high:{sign}.{d}f}]" if e.has_interval else " (no interval)"
        parts.append(f"{part.metric} {value}{bounds}" + ("" if len(res.parts) == 1 else f": {v}"))
    return "<br>".join([verdict, *parts])


def claims_section(groups) -> str:
    from forsim.claims import to_markdown

    if not groups:
        return "## Claims\n\nNo run with a result: no claim can be judged."
    envs = [g.env for g in groups]
    results = {(g.env, res.key): res for g in groups for res in g.results}
    keys = list(dict.fromkeys(res.key for g in groups for res in g.results))
    testable = [k for k in keys if any(not results[(e, k)].missing for e in envs if (e, k) in results)]
    texts = {res.key: res.claim.text for g in groups for res in g.results}
    head = ["Claim", *[f"env={e}" for e in envs]]
    lines = ["## Claims", "",
             "Each claim of the paper judged on paired differences over the same evaluation episodes "
             "(`forsim.claims`), on the whole mix and on each scenario's episodes alone: the verdict, then each part's "
             "paired difference (row − baseline; for C1's RP part, ForSim − 0.95 x RIFT) with its 95 % bootstrap "
             "interval. A part is supported where the interval lies on the claimed side of 0, contradicted where it "
             "lies on the other side (0 included), else inconclusive.", "",
             "| " + " | ".join(head) + " |", "|" + "|".join([":--"] * len(head)) + "|"]
    for key in testable:
        cells = [_verdict_cell(results[(e, key)]) if (e, key) in results else "—" for e in envs]
        lines.append("| " + " | ".join([f"{key}: {texts[key]}".replace("*", r"\*"), *cells]) + " |")
    missing = list({res.key: res for g in groups if _scenario_of(g.env) is None for res in g.results
                    if res.missing}.values())
    if missing:
        lines += ["", "**Not testable with these sweeps**: a row they compare has no run with a result.", ""]
        for res in missing:
            sweeps = sorted({_sweep_for(row) for row in res.missing})
            lines.append(f"- {res.key} ({res.claim.text}): no results for {', '.join(r.label for r in res.missing)}; "
                         f"`python -m forsim.run -m {' / '.join('sweep=' + s for s in sweeps)}` runs them "
                         "(or `sweep=all`).".replace("*", r"\*"))
    detail = to_markdown(groups).split("\n", 2)[2]  # its "# Claims" heading dropped
    lines += ["", "<details><summary>Each claim's parts in words, per env (<code>python -m forsim.claims</code>'s "
              "claims.md)</summary>", "", _demote(detail, 2), "", "</details>"]
    return "\n".join(lines)


# --- the fidelity ---------------------------------------------------------------------------------


def _pair_label(pair: str) -> str:
    from forsim.rows import FORSIM_SIM, RIFT_SIM

    return pair + {"+".join(RIFT_SIM): " (RIFT)", "+".join(FORSIM_SIM): " (ForSim)"}.get(pair, "")


def _value(value: float, low: float, high: float, digits: int = 2, sign: str = "") -> str:
    if not math.isfinite(value):
        return "n/a"
    text = f"{value:{sign}.{digits}f}"
    if math.isfinite(low) and math.isfinite(high):
        text += f" [{low:{sign}.{digits}f}, {high:{sign}.{digits}f}]"
    return text


def _fidelity_config(csv: Path):
    """``key -> value`` ("?" where absent) of the ``config.yaml`` the bench writes beside ``fidelity.csv``; None
    where there is none."""
    config = csv.parent / "config.yaml"
    if not config.is_file():
        return None
    from omegaconf import OmegaConf

    cfg = OmegaConf.load(config)
    return lambda key: OmegaConf.select(cfg, key, default="?")


def _fidelity_setting(csv: Path) -> str:
    """What the bench measured on, from its ``config.yaml`` ("" where none)."""
    get = _fidelity_config(csv)
    if get is None:
        return ""
    return (f"Measured on `env={get('env.name')} world={get('world.name')} budget={get('budget.name')} "
            f"seed={get('seed')}`, decisions every {get('env.decision_period')} s, re-plans every "
            f"{get('rollout.replan_period')} s (`{csv.parent / 'config.yaml'}`), with that config's cached "
            "pre-trained models: the sweeps' own where they share its config.")


def _fidelity_rows(summary, measures, label=_pair_label) -> list[str]:
    rows = []
    for pair, part in summary.groupby("pair", sort=False):
        by = part.set_index(["stage", "measure"])
        rows.append("| " + " | ".join([label(pair)] + [
            _value(*by.loc[(s, m), ["value", "low", "high"]]) if (s, m) in by.index else "—"
            for s, m in measures]) + " |")
    return rows


def fidelity_section(sources: Sequence[Path], figures: Path, out: Path, made: list[Path]) -> str:
    lines = ["## Fidelity of the virtual worlds", ""]
    if not sources:
        return "\n".join(lines + [
            "No fidelity result given. `python -m forsim.bench fidelity --out outputs/fidelity/<name> [budget=small "
            "env=mix world=torch ...]` measures every (rollout, others) pair's virtual futures against the real ones "
            "and writes `fidelity.csv`; pass its folder with `--fidelity outputs/fidelity/<name>`."])
    from forsim.bench.fidelity import FIGURE, HEADLINE, per_scenario_labels, plot
    from forsim.fidelity import WHOLE

    for k, csv in enumerate(sources):
        every = pd.read_csv(csv)
        if "scenario" not in every:  # a CSV of the bench before it measured each scenario
            every = every.assign(scenario=WHOLE)
        summary, scenarios = every[every.scenario == WHOLE], every[every.scenario != WHOLE]
        name = csv.parent.name if csv.name == "fidelity.csv" else csv.stem
        lines += [f"### {name} (`{csv}`)", ""]
        setting = _fidelity_setting(csv)
        if setting:
            lines += [setting, ""]
        measures = [(s, m) for s, m in HEADLINE if not summary[(summary.stage == s) & (summary.measure == m)].empty]
        units = {s: int(summary[summary.stage == s].units.iloc[0]) for s in ("A", "B") if (summary.stage == s).any()
                 and "units" in summary}
        head = ["pair", *[f"{s}: {m}" for s, m in measures]]
        lines += ["| " + " | ".join(head) + " |", "|:--|" + "--:|" * len(measures)]
        lines += _fidelity_rows(summary, measures)
        lines += ["", "Value [95 % bootstrap interval]; Stage A: the executed candidate's virtual rollout against the "
                  "real future" + (f" ({units['A']} (state, CBV) rows)" if "A" in units else "")
                  + "; Stage B: every candidate's virtual return against its real Q^pi"
                  + (f" ({units['B']} states)" if "B" in units else "") + " (`forsim.fidelity`)."
                  + ("" if setting else " No `config.yaml` beside the CSV: what it was measured on (env, world, "
                     "budget, decision period) is only as its folder's name and the command that made it say.")]
        labelled = per_scenario_labels(scenarios) if len(scenarios) else scenarios
        if len(scenarios):
            lines += ["", "Each scenario's units alone (the same states and models; `scenario` in `fidelity.csv`):",
                      "", "| scenario: pair | " + " | ".join(head[1:]) + " |", "|:--|" + "--:|" * len(measures)]
            lines += _fidelity_rows(labelled, measures, label=str)
        diffs = csv.parent / "fidelity_differences.csv"
        if diffs.is_file():
            d = pd.read_csv(diffs)
            if "scenario" not in d:
                d = d.assign(scenario=WHOLE)
            if len(d):
                units = list(dict.fromkeys(d.scenario))  # all first, then each scenario, as the bench wrote them
                lines += ["", "| a − b | measure | " + " | ".join(units) + " |", "|:--|:--|" + "--:|" * len(units)]
                cell = {(r.a, r.b, r.stage, r.measure, r.scenario): r for r in d.itertuples()}
                for a, b, stage, measure in dict.fromkeys(zip(d.a, d.b, d.stage, d.measure, strict=True)):
                    cells = []
                    for u in units:
                        r = cell.get((a, b, stage, measure, u))
                        star = "*" if r is not None and str(r.excludes_zero) == "True" else ""
                        cells.append("—" if r is None else _value(r.value, r.low, r.high, 3, "+") + star)
                    lines.append(f"| {_pair_label(a)} − {_pair_label(b)} | {stage}: {measure} | "
                                 + " | ".join(cells) + " |")
                lines += ["", "Paired differences [95 % interval] over the same units (`fidelity_differences.csv`; "
                          "`all`: every unit, else one scenario's); *: the interval excludes 0."]
        for table, tag in ((summary, ""), (labelled, "_scenarios")):
            if any(not table[(table.stage == s) & (table.measure == m)].empty for s, m, _ in FIGURE):
                png = figures / f"fidelity{'' if k == 0 else f'_{k}'}_{_file_name(name)}{tag}.png"
                made.append(plot(table, png))
                lines += ["", f"![fidelity per {'scenario and ' if tag else ''}pair: {name}]({_rel(png, out)})"]
        lines.append("")
    return "\n".join(lines)


# --- what differs from the paper's setting --------------------------------------------------------


def _config_values(runs, key: str) -> list[str]:
    return sorted({r.config[key] for r in runs if r.config is not None and key in r.config}, key=_number_first)


def _number_first(value: str):
    try:
        return 0, float(value), ""
    except ValueError:
        return 1, 0.0, value


def _values_text(runs, key: str, unit: str = "") -> str:
    values = _config_values(runs, key)
    if not values:
        return f"`{key}` not recorded"
    if len(values) == 1:
        return f"`{key}` = {values[0]}{unit}"
    return f"`{key}` varies: {', '.join(v + unit for v in values)}"


def _varied_lines(shown, keys: Sequence[str]) -> list[str]:
    """``Table <T> (<where>): <line labels>`` of the tables whose lines name a key of ``keys`` (the tables split runs
    by it)."""
    out = []
    for r in shown:
        if _scenario_of(r.env) is None:
            labels = [line.label for line in r.lines if any(k in keys for k, _ in line.config)]
            if labels:
                out.append(f"Table {r.table.name} ({_where(r)}): {'; '.join(labels)}")
    return out


def _cells(r, estimates) -> str:
    """``metric difference [interval]`` of each metric of ``r``'s table with episode parts."""
    from forsim.tables.render import _paired_text

    return ", ".join(f"{m.key} {_paired_text(estimates[m.key], m, tex=False)}" for m in r.table.metrics
                     if m.parts is not None)


def _has_own_run(result, moved: set[Path], line) -> bool:
    """Whether ``line`` of ``result`` has a run that is not one of ``moved`` (paths)."""
    return any(run.path.resolve() not in moved for run in result.runs[line.key].values())


def setting_effects(shown, keys: Sequence[str], changed: Sequence = ()) -> list[str]:
    """``Table T (where), <line> − <line>: <paired cells>``: for each row of a whole table whose lines differ in a
    config key of ``keys`` (runs at two settings), each other line minus the sweep's own setting, paired by seed and
    evaluation episode (:func:`forsim.tables.stats.paired_difference`). The sweep's setting: the line with the most
    seeds among those with a run outside ``changed`` (the ``--setting`` folders' runs), or among all where none is."""
    from forsim.tables import paired_view
    from forsim.tables.stats import paired_difference

    out = []
    for r in shown:
        if _scenario_of(r.env) is not None:
            continue
        by_row: dict[str, list] = {}
        for line in r.lines:
            if r.runs.get(line.key) and any(k in keys for k, _ in line.config):
                by_row.setdefault(line.row.key, []).append(line)
        own = functools.partial(_has_own_run, r, {run.path.resolve() for run in changed})
        bases = {row: max([x for x in lines if own(x)] or lines, key=lambda line: len(r.runs[line.key]))
                 for row, lines in by_row.items()}
        for row, lines in by_row.items():
            base = bases[row]
            for line in lines:
                if line is not base:
                    cells = _cells(r, {m.key: paired_difference(r.runs[line.key], r.runs[base.key], m)
                                       for m in r.table.metrics})
                    seeds = sorted(set(r.runs[line.key]) & set(r.runs[base.key]))
                    out.append(f"Table {r.table.name} ({_where(r)}), {line.label} − {base.label} (seeds "
                               f"{', '.join(map(str, seeds))}): {cells}")
        if r.table.name == "I" and {"rift", "forsim"} <= set(by_row):  # C1's comparison at each setting
            for pair in paired_view(r, "rift").pairs:
                if pair.line.row.key == "forsim" and bases["forsim"].key != pair.line.key:
                    out.append(f"Table I ({_where(r)}), {pair.line.label} − {pair.base.label}: "
                               + _cells(r, pair.cells))
    return out


def ablation_effects(shown, pairs: Sequence[tuple[str, str]]) -> list[str]:
    """``Table T (where), <ablation line> − <its row's line>: <paired cells>`` for each ``(ablation row, row)`` of
    ``pairs`` that a whole table has runs of (:func:`forsim.tables.paired_view`)."""
    from forsim.tables import paired_view

    out = []
    for r in shown:
        if _scenario_of(r.env) is not None:
            continue
        keys = {line.row.key for line in r.lines if r.runs.get(line.key)}
        for ablation, base in pairs:
            if ablation not in keys or base not in keys:
                continue
            for pair in paired_view(r, base).pairs:
                if pair.line.row.key == ablation:
                    out.append(f"Table {r.table.name} ({_where(r)}), {pair.line.label} − {pair.base.label}: "
                               + _cells(r, pair.cells))
    return out


def _fidelity_periods(fidelity: Sequence[Path]) -> list[str]:
    """``<folder>: decisions every d s, re-plans every r s`` of each fidelity source with a ``config.yaml``."""
    return [f"`{csv.parent}`: decisions every {get('env.decision_period')} s, re-plans every "
            f"{get('rollout.replan_period')} s" for csv in fidelity if (get := _fidelity_config(csv)) is not None]


def setting_tables(main_runs: Sequence, settings: Sequence[Path]) -> tuple[list, list]:
    """The whole-env tables of the ``settings`` folders' runs together with the main folders' runs (``main_runs``,
    the page's, read once) of the same (env, world, budget), and the settings' runs: what :func:`setting_effects`
    pairs, apart from the page's tables (the main runs are copied: building tables records their rows in them)."""
    from forsim.rows import TABLE_NAMES
    from forsim.tables.aggregate import build_tables
    from forsim.tables.runs import find_runs

    extra = [r for r in find_runs(settings) if r.scenario is None]
    where = {(r.table_env, r.budget) for r in extra}
    main = [dataclasses.replace(r, tables={}) for r in main_runs
            if r.scenario is None and (r.table_env, r.budget) in where]
    return build_tables(main + extra, TABLE_NAMES), extra


def differences_section(report, shown, out: Path, fidelity: Sequence[Path] = (), setting: tuple = ([], [])) -> str:
    """``setting``: :func:`setting_tables`' tables and runs (none: the main folders' own tables measure any setting
    they vary)."""
    set_shown, set_runs = setting
    whole = [r for r in [*report.runs, *set_runs] if r.scenario is None and r.status != "skipped"]
    lines = ["## What differs from the paper's setting", "",
             "The paper fine-tunes Pluto in CARLA; forsim reproduces the method on highway-env. The three largest "
             "changes, the runs' own settings (read from their `.hydra/config.yaml`) and what these folders measure "
             "of each. Every difference from the sources is listed in "
             f"{reference_link('Differences from the sources', out)}.", ""]

    # 1. CARLA -> highway-env
    worlds = sorted({str(r.world) for r in whole})
    mix = [k.split(".")[-1] + " " + v for k in sorted({k for r in whole if r.config for k in r.config
                                                      if k.startswith("env.mix.")})
           for v in _config_values(whole, k)]
    envs = sorted({str(r.env) for r in whole})
    text = (f"**CARLA towns -> highway-env's scenarios.** The paper drives CARLA's towns (junctions, turns, merges, "
            f"straight roads along the AV's routes); these runs drive `env` = {', '.join(envs)}"
            + (f" (each episode draws one scenario; weights {', '.join(mix)})" if mix else "")
            + f", with `world` = {', '.join(worlds)} as the real domain (torch: forsim's batched replica of "
            "highway-env's roads and drivers; highway_env: highway-env itself). Measured effect: none: no CARLA run "
            "exists here to compare with. What these sweeps do show is how much each result depends on the scenario: "
            "the per-scenario tables above.")
    vmax = ablation_effects(shown, (("rift_vmax20", "rift"), ("forsim_vmax20", "forsim")))
    text += (" One part of CARLA is measured: RIFT bounds the velocity reward at 20 m/s, CARLA's town speeds, where "
             "these runs use the lane's speed limit (`reward.v_max`); "
             + ("the ablation rows with RIFT's bound, paired with their own rows over the same evaluation episodes "
                "([95 % interval], * excludes 0): " + "; ".join(vmax) + "." if vmax else
                "not by these sweeps (no run of the rows \"..., v_max 20 m/s\"): `python -m forsim.run -m "
                "sweep=ablations` runs them."))
    if len(worlds) > 1:
        text += (" Both real domains are in these sweeps: their tables are separate (`env=...@torch` beside "
                 "`env=...`), the same rows on each.")
    lines += [f"1. {text} See {reference_link('Time and scenario', out)} and "
              f"{reference_link('The batched world at junctions', out)}.", ""]

    # 2. 0.1 s ticks -> 0.5 s decisions
    keys = ("env.dt", "env.decision_period", "rollout.replan_period")
    varied = [k for k in keys if len(_config_values(whole, k)) > 1]
    text = ("**0.1 s ticks -> 0.5 s decisions.** RIFT's policy acts at every 0.1 s CARLA tick; here "
            + "; ".join(_values_text(whole, k, " s") for k in keys) + ".")
    if varied:
        effects = setting_effects(set_shown or shown, varied, set_runs)
        found = [] if effects else _varied_lines(shown, varied)
        text += (f" Measured: these sweeps vary {', '.join(f'`{k}`' for k in varied)}; the tables give each value "
                 "a line of its own, and the paired views compare each line with RIFT's line of the same value"
                 + (": " + "; ".join(found) if found else "") + ".")
        if effects:
            text += (" Each row at the other setting minus the same row at the sweep's, paired over the seeds both "
                     "ran and the same evaluation episodes ([95 % interval], * excludes 0): " + "; ".join(effects)
                     + ".")
        if "env.decision_period" in varied:
            text += (" R (reward per CBV decision step) sums a fifth of the time per step at 0.1 s, so it does not "
                     "compare across periods; UC (the share of uncomfortable CBV steps) samples five times as often.")
    else:
        text += (" Measured effect: not by these sweeps (every run uses the one setting above); "
                 "`env.decision_period=0.1 rollout.replan_period=0.1` added to a sweep's command measures it.")
    periods = _fidelity_periods(fidelity)
    if periods:
        text += " The fidelity results above were measured at: " + "; ".join(periods) + "."
    lines += [f"2. {text} See {reference_link('The 0.1 s cadence', out)}.", ""]

    # 3. nuPlan logs -> demos=human
    demos = sorted({str(r.demos) for r in whole})
    text = ("**nuPlan logs -> `demos=human`.** Pluto is pre-trained on nuPlan's logged human driving and fine-tuned "
            "in CARLA, another domain; here the driving logs come from `demos` = " + ", ".join(demos)
            + " (`human`: human-like drivers drawn per episode on other roads, unlike the closed-loop world's own "
            "drivers, `conf/demos/human.yaml`; `matched`: the closed-loop world's own drivers, no domain shift).")
    measured = ablation_effects(shown, (("il_matched", "il"),))
    if measured:
        text += (" Measured (IL pre-trained on matched logs minus IL on the paper's logs, paired over the same "
                 "evaluation episodes, [95 % interval], * excludes 0): " + "; ".join(measured) + ".")
    else:
        text += (" Measured effect: not by these sweeps (no run of the row \"Pluto, matched logs\"); "
                 "`python -m forsim.run -m sweep=ablations` runs it, and the tables then show it beside IL.")
    lines += [f"3. {text} See {reference_link('Differences from the sources', out)} and `conf/demos/human.yaml`."]
    return "\n".join(lines)


# --- training curves ------------------------------------------------------------------------------

CURVES = ("return_mean", "loss_objective", "probe/kl_to_il", "probe/greedy_changed", "closed_loop/reward_*",
          "closed_loop/collisions", "fidelity/recall", "fidelity/cbv_ade")
CURVE_COLORS = ("#7f8c8d", "#8e44ad")


def rift_and_forsim(shown) -> list[tuple[str, dict[int, Path]]]:
    """RIFT's and ForSim's run folders per seed (their Table I rows' line with the most seeds, the first of those;
    or the rows of another table with the same choices), of the first whole-env table that has both."""
    from forsim.rows import rows_of

    wanted = [next(r for r in rows_of("I") if r.key == key) for key in ("rift", "forsim")]
    for res in shown:
        if _scenario_of(res.env) is not None:
            continue
        found = []
        for row in wanted:
            lines = [x for x in res.lines if x.row.choices == row.choices and res.runs.get(x.key)]
            line = max(lines, key=lambda x: len(res.runs[x.key]), default=None)  # max keeps the first of a tie
            if line is not None:
                found.append((line.label, {s: run.path for s, run in sorted(res.runs[line.key].items())}))
        if len(found) == 2:
            return found
    return []


def plot_curves(lines: Sequence[tuple[str, dict[int, Path]]], path: Path) -> tuple[Path | None, list[str]]:
    """The fine-tuning scalars of ``CURVES`` that the runs have, a panel each: every seed of each label a thin line,
    their mean over the seeds' common iterations a thick one. Returns the figure (None where no run has any) and the
    scalars left out because no run has a finite value of them."""
    from fnmatch import fnmatchcase

    import matplotlib.pyplot as plt

    from forsim import viz

    data: dict[str, dict[tuple[str, int], pd.DataFrame]] = {}
    for label, seeds in lines:
        for seed, run in seeds.items():
            root = Path(run) / "finetune" / "scalars"
            for f in viz.scalar_files(run):
                name = f.relative_to(root).with_suffix("").as_posix()
                if any(fnmatchcase(name, pattern) for pattern in CURVES):
                    data.setdefault(name, {})[(label, seed)] = viz.read_scalar(f)  # NaN rows dropped
    named = [n for pattern in CURVES for n in sorted(data) if fnmatchcase(n, pattern)]
    named = list(dict.fromkeys(named))
    empty = [n for n in named if not any(len(df) for df in data[n].values())]
    order = [n for n in named if n not in empty]
    if not order:
        return None, empty
    units = {n: u for _, entries in viz.curve_groups(order) for n, u in entries}
    ncols = min(4, len(order))
    nrows = math.ceil(len(order) / ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(3.6 * ncols, 2.7 * nrows + 0.6), squeeze=False,
                             layout="constrained")
    for ax, name in zip(axes.flat, order, strict=False):
        for (label, seeds), color in zip(lines, CURVE_COLORS, strict=False):
            curves = []
            for seed in seeds:
                df = data[name].get((label, seed))
                if df is not None and len(df):
                    ax.plot(df.step, df.value, color=color, lw=0.8, alpha=0.45)
                    curves.append(df.set_index("step").value)
            if curves:
                joined = pd.concat(curves, axis=1).dropna()
                if len(joined):
                    ax.plot(joined.index, joined.mean(axis=1), color=color, lw=2.2,
                            marker="o" if len(joined) < 30 else None, ms=3,
                            label=f"{label} (mean of {len(curves)} seed{'s' if len(curves) > 1 else ''})")
        unit = units.get(name, "")
        ax.set_title(f"{name} [{unit}]" if unit else name, fontsize=9)
        ax.set_xlabel("iteration", fontsize=8)
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
        ax.xaxis.set_major_locator(plt.MaxNLocator(integer=True))
    for ax in list(axes.flat)[len(order):]:
        ax.axis("off")
    handles, labels = axes.flat[0].get_legend_handles_labels()
    if handles:
        fig.legend(handles, labels, loc="outside lower center", ncols=len(handles), fontsize=8)
    fig.suptitle("Fine-tuning: " + " vs ".join(label for label, _ in lines)
                 + " (thin: each seed; thick: their mean)", fontsize=11)
    return viz._save(fig, path), empty


def curves_section(shown, figures: Path, out: Path, made: list[Path]) -> str:
    lines = ["## Training curves: RIFT and ForSim", ""]
    found = rift_and_forsim(shown)
    if not found:
        return "\n".join(lines + ["Not drawn: these sweeps have no finished runs of both RIFT's and ForSim's rows."])
    png, empty = plot_curves(found, figures / "training_curves_rift_forsim.png")
    if png is None:
        return "\n".join(lines + ["Not drawn: their run folders hold no fine-tuning scalars (`finetune/scalars/`)"
                                  + (f" with a value ({', '.join(empty)}: NaN throughout)" if empty else "") + "."])
    made.append(png)
    runs = "; ".join(f"{label}: " + ", ".join(f"seed {s} `{p}`" for s, p in seeds.items()) for label, seeds in found)
    return "\n".join(lines + [f"![training curves]({_rel(png, out)})", "",
                              f"From the runs' `finetune/scalars/*.csv` (torchrl's CSVLogger): {runs}."
                              + (f" Not drawn: {', '.join(f'`{n}`' for n in empty)}, NaN at every iteration of "
                                 "every run." if empty else "")])


# --- a junction episode ---------------------------------------------------------------------------


def junction_strip(run: Path, path: Path, frames: int = FRAMES) -> tuple[Path | None, str]:
    """``frames`` frames of a roundabout (else intersection) evaluation episode of ``run``'s planner, rendered by
    ``forsim.viz.save_episode_gif`` and tiled in one PNG; ``(None, why not)`` where it cannot be made without
    training (no pre-trained model in the cache) or the run's env has no junction."""
    from forsim import viz
    from forsim.cache import cache_layers
    from forsim.config import run_overrides
    from forsim.demos import episode_seeds
    from forsim.envs.mix import is_mix, weights_of
    from forsim.pretrain import pretrain_entry

    cfg = viz._compose([], str(run))
    if not cfg.get("pretrain_checkpoint"):
        entry = pretrain_entry(cfg)
        if not any((layer / entry).exists() for layer in cache_layers(cfg.cache_dir)):
            overrides = " ".join(shlex.quote(o) for o in run_overrides(run))
            return None, (f"skipped: the run's pre-trained model ({entry}) is not in the cache {cfg.cache_dir}; "
                          f"`python -m forsim.pretrain {overrides}` builds it")
    junctions = ("roundabout", "intersection")
    if is_mix(cfg.env):
        scenario = next((s for s in junctions if s in weights_of(cfg.env)), None)
        if scenario is None:
            return None, "skipped: the run's env=mix draws no roundabout or intersection"
        seed = viz.first_seed_of(cfg, scenario)
    elif cfg.env.name in junctions:
        scenario, seed = cfg.env.name, episode_seeds("eval", int(cfg.seed), 1)[0]
    else:
        return None, f"skipped: the run's env={cfg.env.name} has no junction"
    from PIL import Image, ImageSequence

    planner = viz._planner_of_run(cfg, str(run))
    with tempfile.TemporaryDirectory() as tmp:
        duration = min(float(cfg.budget.eval.duration), STRIP_S)
        gif = viz.save_episode_gif(cfg, planner, Path(tmp) / "episode.gif", seed, duration=duration, every=5)
        with Image.open(gif) as im:
            every = [frame.convert("RGB") for frame in ImageSequence.Iterator(im)]
    pick = [every[round(i * (len(every) - 1) / max(frames - 1, 1))] for i in range(min(frames, len(every)))]
    cols = 3 if len(pick) > 3 else len(pick)
    rows = math.ceil(len(pick) / cols)
    w, h = pick[0].size
    sheet = Image.new("RGB", (cols * w + (cols - 1) * 6, rows * h + (rows - 1) * 6), (255, 255, 255))
    for i, frame in enumerate(pick):
        sheet.paste(frame, ((i % cols) * (w + 6), (i // cols) * (h + 6)))
    atomic_write(path, lambda p: sheet.save(p, format="PNG"))
    return path, (f"{scenario}, highway-env seed {seed}, its first {duration:g} s: {len(pick)} of its {len(every)} "
                  "frames of 0.5 s")


def junction_section(gif_run: Path | None, figures: Path, out: Path, made: list[Path], notes: list[str]) -> str:
    lines = ["## A junction episode", ""]
    if gif_run is None:
        return "\n".join(lines + ["Not drawn (no `--gif-run`): `--gif-run <run folder>` tiles frames of one of its "
                                  "roundabout or intersection evaluation episodes (`python -m forsim.viz gif`'s "
                                  "rendering); it needs the run's pre-trained model in the cache."])
    try:
        png, what = junction_strip(gif_run, figures / "junction_strip.png")
    except Exception as err:  # noqa: BLE001 - an optional figure: the page is made without it, saying why
        png, what = None, f"failed: {type(err).__name__}: {err}"
    if png is None:
        notes.append(f"junction strip of {gif_run}: {what}")
        return "\n".join(lines + [f"Not drawn ({gif_run}): {what}."])
    made.append(png)
    return "\n".join(lines + [f"![junction episode]({_rel(png, out)})", "",
                              f"`{gif_run}`'s fine-tuned planner on the CBVs (purple), the AV red: {what}."])


# --- how it was made ------------------------------------------------------------------------------

STAMP = re.compile(r"^\[(\d{4}-\d\d-\d\d \d\d:\d\d:\d\d),(\d{3})\]")


@dataclass
class RunTime:
    path: Path
    attempts: list[tuple[datetime, datetime]]
    source: str  # "run.log" | "file times"
    origin: Path | None = None  # the folder its run.log says it ran in, where that is another one
    threads: str = ""
    code: str = ""  # its run.log's code line (forsim.provenance), the last attempt's
    machine: str = ""

    @property
    def seconds(self) -> float:
        return sum((b - a).total_seconds() for a, b in self.attempts)


def run_time(path: Path) -> RunTime | None:
    """A run's attempts (start, end) from its ``run.log`` (one per "forsim run:" line), else from its files' times."""
    log_file = path / "run.log"
    attempts: list[list[datetime]] = []
    origin, threads, code, host = None, "", "", ""
    if log_file.is_file():
        for line in log_file.read_text(errors="replace").splitlines():
            m = STAMP.match(line)
            if not m:
                continue
            t = datetime.strptime(m.group(1), "%Y-%m-%d %H:%M:%S").replace(microsecond=int(m.group(2)) * 1000)
            if "] - forsim run:" in line or not attempts:
                attempts.append([t, t])
            attempts[-1][1] = t
            if "] - run folder: " in line:
                named = Path(line.split("] - run folder: ", 1)[1].strip())
                if named.resolve() != path.resolve():
                    origin = named
            if "] - threads: " in line and not threads:
                threads = line.split("] - threads: ", 1)[1].strip()
            for prefix in (CODE_PREFIX, MACHINE_PREFIX):
                if f"] - {prefix}" in line:
                    value = line.split(f"] - {prefix}", 1)[1].strip()
                    code, host = (value, host) if prefix == CODE_PREFIX else (code, value)
    if attempts:
        return RunTime(path, [(a, b) for a, b in attempts], "run.log", origin, threads, code, host)
    files = [p for p in (path / ".hydra" / "config.yaml", path / "metrics.csv", path / "episode_metrics.csv",
                         path / "finetune.pt") if p.exists()]
    if not files:
        return None
    times = [datetime.fromtimestamp(p.stat().st_mtime) for p in files]
    return RunTime(path, [(min(times), max(times))], "file times")


def _span(seconds: float) -> str:
    seconds = int(round(seconds))
    h, rest = divmod(seconds, 3600)
    m, s = divmod(rest, 60)
    return f"{h} h {m:02d} min" if h else f"{m} min {s:02d} s"


def timing_text(times: Sequence[RunTime], unfinished: int) -> tuple[list[str], list[str]]:
    """The cells (first start, last end, span, sum of runs, parts) and the notes of one sweep's runs."""
    attempts = sorted(a for t in times for a in t.attempts)
    start, end = attempts[0][0], max(b for _, b in attempts)
    parts: list[list] = []
    for a, b in attempts:
        if parts and (a - parts[-1][1]).total_seconds() <= GAP_S:
            parts[-1][1] = max(parts[-1][1], b)
            parts[-1][2] += 1
        else:
            parts.append([a, b, 1])
    notes = []
    if len(parts) > 1:
        notes.append(f"ran in {len(parts)} parts: " + "; ".join(
            f"{a:%Y-%m-%d %H:%M:%S} to {b:%H:%M:%S} ({n} run attempt{'s' if n > 1 else ''})" for a, b, n in parts))
    resumed = [t for t in times if len(t.attempts) > 1]
    if resumed:
        notes.append(f"{len(resumed)} run(s) resumed (their run.log holds several attempts; their time sums the "
                     "attempts): " + ", ".join(t.path.name for t in resumed))
    by_origin: dict[str, int] = {}
    for t in times:
        if t.origin is not None:
            by_origin[str(t.origin.parent)] = by_origin.get(str(t.origin.parent), 0) + 1
    for where, n in by_origin.items():
        notes.append(f"{n} run(s) ran in {where} (their run.log names it) and were copied here: their times are "
                     "that sweep's")
    if any(t.source != "run.log" for t in times):
        notes.append(f"{sum(t.source != 'run.log' for t in times)} run(s) without a run.log time stamp: their files' "
                     "modification times")
    if unfinished:
        notes.append(f"{unfinished} run(s) unfinished (no metrics.csv): the span ends at their latest log line")
    cells = [f"{start:%Y-%m-%d %H:%M:%S}", f"{end:%Y-%m-%d %H:%M:%S}", _span((end - start).total_seconds()),
             _span(sum(t.seconds for t in times)), str(len(parts))]
    return cells, notes


def _load_yaml(path: Path):
    from omegaconf import OmegaConf

    try:
        return OmegaConf.load(path)
    except Exception:  # noqa: BLE001 - a damaged record: the command is then unknown
        return None


def _command(task: Iterable[str], hydra: Iterable[str]) -> str:
    args = [*task, *(h for h in hydra if h != "hydra.mode=MULTIRUN")]
    return "python -m forsim.run -m " + " ".join(shlex.quote(str(a)) for a in args)


def sweep_commands(folder: Path, runs) -> tuple[list[str], list[str]]:
    """The sweep's command (``multirun.yaml``: its last launch) and, for runs launched otherwise (their
    ``.hydra/hydra.yaml``: another sweep folder, other overrides), theirs with their count; and notes."""
    from omegaconf import OmegaConf

    commands, notes = [], []
    mine = None
    multirun = _load_yaml(folder / "multirun.yaml")
    if multirun is not None:
        task = list(OmegaConf.select(multirun, "hydra.overrides.task", default=[]) or [])
        hydra = list(OmegaConf.select(multirun, "hydra.overrides.hydra", default=[]) or [])
        mine = _command(task, hydra)
        params = OmegaConf.select(multirun, "hydra.sweeper.params", default=None)
        jobs = ", ".join(f"{k}={v}" for k, v in OmegaConf.to_container(params, resolve=False).items()) if params else ""
        commands.append(f"`{mine}`" + (f" (its jobs: {jobs})" if jobs else "") + " — the sweep's `multirun.yaml`")
    else:
        notes.append(f"{folder} has no multirun.yaml: the commands below are the runs' own")
    others: dict[str, list[str]] = {}
    for r in runs:
        rec = _load_yaml(r.path / ".hydra" / "hydra.yaml")
        if rec is None:
            over = _load_yaml(r.path / ".hydra" / "overrides.yaml")
            cmd = ("python -m forsim.run " + " ".join(shlex.quote(str(x)) for x in over)) if over is not None else None
        else:
            params = OmegaConf.select(rec, "hydra.sweeper.params", default=None) or {}
            swept = set(params.keys()) if params else set()
            task = [t for t in (OmegaConf.select(rec, "hydra.overrides.task", default=[]) or [])
                    if str(t).split("=", 1)[0].lstrip("+~") not in swept]
            cmd = _command(task, OmegaConf.select(rec, "hydra.overrides.hydra", default=[]) or [])
        if cmd is not None and cmd != mine:
            others.setdefault(cmd, []).append(r.path.name)
    for cmd, names in others.items():
        commands.append(f"`{cmd}` — {len(names)} run(s) launched by it (their `.hydra/hydra.yaml`), e.g. {names[0]}")
    return commands, notes


def _code_md(version: str) -> str:
    """A :func:`forsim.provenance.code_version` line with its commit as Markdown code."""
    commit, _, rest = version.partition(" ")
    return version if commit == "unknown" else f"`{commit}` {rest}".rstrip()


def git_commit() -> str:
    """The code at report time, as Markdown."""
    return _code_md(code_version(REPO))


def _code_lines(codes: dict[str, list[str]], runs: int) -> list[str]:
    """The runs' commits from their ``run.log`` code lines, and the code at report time for the others."""
    lines = [f"- {_code_md(code)}: {len(names)} run(s), e.g. {names[0]}"
             for code, names in sorted(codes.items(), key=lambda kv: -len(kv[1]))]
    recorded = sum(len(v) for v in codes.values())
    if recorded < runs:
        lines.append(f"- {runs - recorded} run(s) record no commit (they predate the `code:` line of `run.log`). "
                     f"The code at report time: {git_commit()} (not necessarily theirs).")
    return lines


def cluster_line() -> str:
    readme = REPO / "README.md"
    if readme.exists():
        for line in readme.read_text().splitlines():
            if "submitit_slurm" in line and line.startswith("python -m"):
                return line.split("#")[0].strip()
    return "python -m forsim.run -m sweep=main hydra/launcher=submitit_slurm hydra.launcher.partition=..."


def provenance_section(folders: Sequence[Path], runs, argv: Sequence[str], out: Path,
                       tabled: Sequence[Path] | None = None) -> str:
    """``folders``: every sweep folder the page reads, ``runs`` their runs; ``tabled``: those of the tables and
    claims (default all)."""
    import torch

    whole = [r for r in runs if r.scenario is None]
    lines = ["## How these results were made", "", "### Commands", ""]
    rows, all_notes, threads, codes, hosts = [], [], set(), {}, set()
    for folder in folders:
        root = folder.resolve()
        runs = [r for r in whole if root == r.path.resolve() or root in r.path.resolve().parents]
        commands, notes = sweep_commands(folder, runs)
        lines.append(f"- `{folder}` ({len(runs)} run folders):")
        lines += [f"  - {c}" for c in commands] or ["  - unknown (no multirun.yaml, no .hydra records)"]
        times = [t for t in (run_time(r.path) for r in runs) if t is not None]
        threads |= {t.threads for t in times if t.threads}
        for t in times:
            if t.code:
                codes.setdefault(t.code, []).append(t.path.name)
        hosts |= {t.machine for t in times if t.machine}
        unfinished = sum(r.status != "ok" for r in runs)
        if times:
            cells, timing_notes = timing_text(times, unfinished)
            rows.append([f"`{folder}`", f"{len(runs) - unfinished} / {len(runs)}", *cells])
            notes += timing_notes
        else:
            rows.append([f"`{folder}`", f"{len(runs) - unfinished} / {len(runs)}", *["—"] * 5])
        all_notes += [f"`{folder}`: {n}" for n in notes]
    names = " ".join(shlex.quote(str(f)) for f in (folders if tabled is None else tabled))
    lines += ["", "The tables and the claims of the same folders, as files of their own: "
              f"`python -m forsim.tables {names} --out DIR`, `python -m forsim.claims {names} --out DIR`. This page: "
              f"`python -m forsim.report {' '.join(shlex.quote(a) for a in argv)}`.", "",
              "### Code", "", *_code_lines(codes, len(whole)), "",
              "### Machine", "", *(f"- the runs' (`run.log`): {h}" for h in sorted(hosts)),
              f"This page was made on {platform.platform()} ({platform.machine()}), {os.cpu_count()} CPU cores, "
              f"Python {platform.python_version()}, torch {torch.__version__}"
              + ("" if hosts else "; the runs record no machine")
              + (f"; their run.log threads line: {'; '.join(sorted(threads))}" if threads else "") + ".", "",
              "### Wall time", "",
              "From the runs' `run.log` time stamps (first to last line of each attempt): the sweep's earliest start "
              "to its latest end, and the sum of its runs' own times (parallel jobs overlap, so the sum exceeds the "
              f"span); a pause of more than {GAP_S:.0f} s with no run going starts a new part.", "",
              "| sweep | runs finished / found | first start | last end | span | sum of run times | parts |",
              "|:--|--:|:--|:--|--:|--:|--:|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    if all_notes:
        lines += [""] + [f"- {n}" for n in all_notes]
    lines += ["", "### On a cluster", "",
              "With the `cluster` extra (`pip install -e \".[cluster]\"`: Hydra's submitit launcher), each sweep's "
              "command with `hydra/launcher=submitit_slurm` runs its jobs on SLURM (the README):", "",
              f"    {cluster_line()}", "",
              "At the paper's scale (`budget=paper`: the paper's model size, 400 log episodes, 100 iterations of 2,048 "
              "steps, 1,000 evaluation episodes) a run does not fit this machine: its stages were measured one by one "
              "and extrapolated, with the table's command and its expected cost, in "
              f"{reference_link('Cluster scale', out)}."]
    return "\n".join(lines)


# --- the page -------------------------------------------------------------------------------------


def make_report(folders: Sequence[str | Path], out: str | Path = "docs", fidelity: Sequence[str | Path] = (),
                gif_run: str | Path | None = None, argv: Sequence[str] | None = None,
                setting: Sequence[str | Path] = ()) -> Page:
    """Check the input (``BadInput``, nothing written), then write ``<out>/results.md`` and ``<out>/figures/``."""
    from forsim.claims import judge_all
    from forsim.rows import TABLE_NAMES
    from forsim.tables import NoTables, OutputInRunFolder, make_tables
    from forsim.tables.runs import output_folder

    sweeps = check_folders(folders)
    where = check_out(out)
    sources = [check_fidelity(f) for f in fidelity]
    run = check_gif_run(gif_run) if gif_run is not None else None
    settings = check_folders(setting) if setting else []
    quiet = [logging.getLogger(n) for n in ("forsim.tables", "forsim.claims", "forsim.tables.runs")]
    levels = [q.level for q in quiet]
    for q in quiet:
        q.setLevel(logging.ERROR)  # their warnings go on the page, not once per run on the console
    try:
        with tempfile.TemporaryDirectory() as tmp:  # make_tables' own files: not part of the page
            report = make_tables(sweeps, out=tmp, figures=False, curves=False, tables=TABLE_NAMES)
        output_folder(where, sweeps, [r for r in report.runs if r.scenario is None])
        changed = setting_tables(report.runs, settings) if settings else ([], [])
    except NoTables as err:
        raise BadInput(f"no table can be made: {err}") from err
    except OutputInRunFolder as err:
        raise BadInput(str(err)) from err
    finally:
        for q, level in zip(quiet, levels, strict=True):
            q.setLevel(level)
    shown, left_out = shown_tables(report)
    if not shown:
        raise BadInput(f"no run with a result (metrics.csv) below {', '.join(map(str, sweeps))} yet: nothing to show")
    groups, claim_warnings = judge_all(report.runs)
    figures = where / "figures"
    figures.mkdir(parents=True, exist_ok=True)
    made: list[Path] = []
    notes: list[str] = []
    argv = list(argv) if argv is not None else [*map(str, folders), "--out", str(out)]
    names = ", ".join(f"`{f}`" for f in sweeps)
    head = [f"# Results of {names}", "",
            f"Made by `python -m forsim.report {' '.join(shlex.quote(a) for a in argv)}` on "
            f"{datetime.now():%Y-%m-%d %H:%M}. Every number on this page is read from these run folders "
            "(`metrics.csv`, `episode_metrics.csv`, `scenario_metrics.csv`, `finetune/scalars/`, `run.log`, "
            "`.hydra/`)" + (" and the fidelity result given" if sources else "")
            + " through `forsim.tables` and `forsim.claims`: nothing is trained or evaluated again. "
            f"{sum(r.scenario is None for r in report.runs)} run folders; "
            f"{sum(r.scenario is None and r.status == 'ok' for r in report.runs)} with a result.", ""]
    body = [tables_section(shown, figures, where, made, left_out), claims_section(groups),
            fidelity_section(sources, figures, where, made),
            differences_section(report, shown, where, sources, changed),
            curves_section(shown, figures, where, made), junction_section(run, figures, where, made, notes),
            provenance_section([*sweeps, *settings], [*report.runs, *changed[1]], argv, where, sweeps)]
    toc = ["Contents: " + " · ".join(f"[{h[3:]}](#{slug(h[3:])})" for part in body for h in part.splitlines()
                                      if h.startswith("## ")), ""]
    prefixes = tuple(f"Table {name} (" for name in dict.fromkeys(r.table.name for r in shown))
    own = [w for w in report.warnings if not w.startswith("Table ") or w.startswith(prefixes)]  # of the tables shown
    warnings = list(dict.fromkeys([*own, *claim_warnings]))
    tail = []
    if warnings:
        tail = ["## Warnings", "", f"<details><summary>{len(warnings)} warning(s) of the tables and the claims "
                "(missing runs and seeds, empty rows, cells without an interval)</summary>", "",
                *(f"- {w}".replace("*", r"\*") for w in warnings), "", "</details>"]
    markdown = "\n".join(head + toc) + "\n" + "\n\n".join(body + (["\n".join(tail)] if tail else [])) + "\n"
    path = where / "results.md"
    atomic_write(path, lambda p: Path(p).write_text(markdown))
    return Page(markdown, path, made, warnings, notes)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m forsim.report", formatter_class=argparse.RawDescriptionHelpFormatter,
        description="The results page (results.md and figures/) from sweep folders (see forsim.report).",
        epilog=textwrap.dedent("""\
            example: python -m forsim.report outputs/sweeps/main outputs/sweeps/center outputs/sweeps/others \\
                         --out docs --fidelity outputs/fidelity/mix_small_s0"""))
    parser.add_argument("folders", nargs="+",
                        help="sweep folder(s): the hydra.sweep.dir of python -m forsim.run -m ...")
    parser.add_argument("--out", default="docs", help="folder of results.md and figures/ (default: docs; its parent "
                                                      "must exist)")
    parser.add_argument("--fidelity", action="append", default=[], metavar="FOLDER_OR_CSV",
                        help="python -m forsim.bench fidelity's output folder (or its fidelity.csv); repeatable")
    parser.add_argument("--setting", action="append", default=[], metavar="FOLDER",
                        help="a sweep folder whose runs change a setting of the main folders' runs (e.g. "
                             "env.decision_period=0.1): shown as each row's paired effect in 'What differs from the "
                             "paper's setting', not in the tables and claims; repeatable")
    parser.add_argument("--gif-run", default=None, metavar="RUN",
                        help="a run folder: tile frames of one of its junction evaluation episodes (needs its "
                             "pre-trained model in the cache)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    raw = list(sys.argv[1:] if argv is None else argv)
    try:
        page = make_report(args.folders, args.out, args.fidelity, args.gif_run, argv=raw, setting=args.setting)
    except BadInput as err:
        print(f"python -m forsim.report: nothing written: {err}", file=sys.stderr)
        return 2
    for note in page.notes:
        log.warning("%s", note)
    log.info("wrote %s and %d figure(s) in %s; %d warning(s) listed on the page", page.path, len(page.figures),
             page.path.parent / "figures", len(page.warnings))
    return 0


if __name__ == "__main__":
    sys.exit(main())
