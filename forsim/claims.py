"""The paper's claims tested on paired differences: ``python -m forsim.claims <folder> [<folder> ...] [--out DIR]``.

The runs are found as ``forsim.tables`` finds them (``forsim.tables.runs.find_runs``), a run belongs to
every row of ``forsim.rows`` whose choices it matches, and runs of different ``env`` / ``budget`` are
judged separately. Runs of different configs are never pooled: a row's runs are split into lines by their
config as the tables split them (``forsim.tables.aggregate.lines_of``; every config key but the seed, the
preset's name and ``forsim.tables.runs.NOT_RESULTS``; the context keys over the runs of the env and budget),
and a claim is judged once per comparable choice of one line per row it names (lines that agree on every
key both name, ``aggregate.comparable``), its key then followed by that config (``C1
[algo.optimizer.lr=0.0003]``); where no choice is comparable it is not testable, naming the keys. Of several
runs of one line and seed (the same config twice) the first by path with a result is used.

The claims (``CLAIMS``), each a list of *parts*, a part one comparison of a metric of a row:

- **C1** ForSim vs RIFT (Table I): CPK lower; RP not lower by more than 5 % (``RP_ForSim - 0.95 x
  RP_RIFT > 0``); UC lower.
- **C2** Among the centre paradigms of Table II, Trajectory-Aligned has the lowest CPK (lower than each
  other row's, pairwise) and a BR of 0.
- **C3** Among the other-agent paradigms of Table III, Stepwise Prediction has the lowest ORR (lower
  than each other row's, pairwise).
- **C4** For each row (every distinct configuration of Tables I-III but IL and the reference rows): its
  R (the mean reward per CBV decision step, the reward it fine-tunes on) above IL's.

The statistic of a comparison part is the paired difference ``row - factor x baseline``
(``forsim.tables.stats.paired_difference``: the mean over seeds of the per-seed difference over the
evaluation episodes both rows drove, same seed and evaluation episode seed) with its 95 % bootstrap
interval ``[low, high]`` (the pairs resampled within seeds). A part's verdict:

- claimed *lower* (difference < 0): **supported** if ``high < 0``; **contradicted** if ``low >= 0``
  (the whole interval on the side where the claim fails, equality included); else inconclusive;
- claimed *higher* (difference > 0): supported if ``low > 0``; contradicted if ``high <= 0``; else
  inconclusive;
- claimed *zero* ("a BR of 0"; the statistic is the row's own value, ``forsim.tables.stats.cell_interval``):
  supported if the observed value is 0 and its interval is ``[0, 0]`` (no blocked evaluation episode
  in any seed); contradicted if ``low > 0``; else inconclusive;
- without an interval (no episode data, a seed with fewer than 2 paired episodes, no common episode):
  inconclusive, with the reason;
- a comparison whose metric is constant over every episode of both rows (``forsim.tables.stats.
  constant_episodes``: e.g. an ORR of 0 everywhere on the highway): **not testable here (the metric is
  constant)**, whatever its interval ([0, 0] would otherwise read as "contradicted").

A claim is judged on its testable parts: **contradicted** if any of them is, **supported** if all of them
are, else **inconclusive**, and its verdict names the parts that are not testable here; where no part is
testable it is **not testable here (the metric is constant)**. It is **not testable (missing rows: ...)**
where a row it names has no run with a result. "Lowest among" claims are tested pairwise against every
other row of their table, so all of them must have runs.

Writes ``claims.md`` (one section per env and budget: claim, verdict, each part's estimate, interval
and verdict) to ``--out`` (default: the first folder; refused, exit 2, where that is a run folder or
inside one: a run folder is its run's record, so a run folder given alone needs ``--out``) and prints it.
Exits 1, writing nothing, where no run with a result is found.
"""

from __future__ import annotations

import argparse
import itertools
import logging
import math
import sys
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from forsim.cache import atomic_write
from forsim.metrics import get_metric
from forsim.rows import ROWS, Row, rows_of
from forsim.tables.aggregate import Line, comparable, context_keys, env_order, lines_of, one_per_seed
from forsim.tables.runs import OutputInRunFolder, Run, find_runs, output_folder
from forsim.tables.stats import CONFIDENCE, Estimate, cell_interval, constant_episodes, paired_difference

log = logging.getLogger("forsim.claims")

SUPPORTED, CONTRADICTED, INCONCLUSIVE = "supported", "contradicted", "inconclusive"
CONSTANT = "not testable here (the metric is constant)"
MAX_CHOICES = 4096  # choices of one line per row a claim is judged on, at most


@dataclass(frozen=True)
class Part:
    """One comparison: ``metric`` of ``row`` claimed ``side`` (``"lower"`` / ``"higher"``: of
    ``row - factor x baseline``; ``"zero"``: of the row's own value, no baseline)."""

    metric: str
    row: Row
    side: str
    baseline: Row | None = None
    factor: float = 1.0

    def describe(self, label: Callable[[Row], str] = lambda row: row.label) -> str:
        """The statistic in words, each row named by ``label`` (a line's label where the rows have configs)."""
        if self.baseline is None:
            return f"{self.metric} of {label(self.row)}"
        factor = "" if self.factor == 1.0 else f"{self.factor:g} x "
        return f"{self.metric}: {label(self.row)} - {factor}{label(self.baseline)}"

    @property
    def rows(self) -> tuple[Row, ...]:
        return (self.row,) if self.baseline is None else (self.row, self.baseline)


@dataclass(frozen=True)
class Claim:
    key: str
    text: str
    parts: tuple[Part, ...]

    @property
    def rows(self) -> tuple[Row, ...]:
        """The rows its parts name, each once."""
        out: list[Row] = []
        for r in (r for p in self.parts for r in p.rows):
            out += [r] if r not in out else []
        return tuple(out)


def _row(table: str, key: str) -> Row:
    return next(r for r in rows_of(table) if r.key == key)


def _lowest(table: str, key: str, metric: str) -> tuple[Part, ...]:
    """``key``'s ``metric`` lower than every other paper row's of ``table``, pairwise (a reference row, one the
    paper does not have, is not part of the paper's claim)."""
    best = _row(table, key)
    return tuple(Part(metric, best, "lower", other) for other in rows_of(table)
                 if other.key != key and not other.reference)


def _reward_claims() -> tuple[Claim, ...]:
    """C4: one claim per distinct configuration (rows with the same choices are one) but IL's and the
    rows not in the paper (reference and ablation rows fine-tune nothing)."""
    il = _row("I", "il")
    seen, out = [il.choices], []
    for row in ROWS:
        if row.choices in seen or row.reference:
            continue
        seen.append(row.choices)
        where = "" if row.table == "I" else f" (Table {row.table})"
        out.append(Claim(f"C4 {row.key}", f"{row.label}{where}: R above IL's", (Part("R", row, "higher", il),)))
    return tuple(out)


def paper_claims() -> tuple[Claim, ...]:
    forsim, rift = _row("I", "forsim"), _row("I", "rift")
    return (
        Claim("C1", "ForSim vs RIFT: CPK lower, RP not lower by more than 5 %, UC lower",
              (Part("CPK", forsim, "lower", rift), Part("RP", forsim, "higher", rift, factor=0.95),
               Part("UC", forsim, "lower", rift))),
        Claim("C2", "Among the centre paradigms (Table II), Trajectory-Aligned has the lowest CPK and a BR of 0",
              (*_lowest("II", "aligned+stepwise", "CPK"), Part("BR", _row("II", "aligned+stepwise"), "zero"))),
        Claim("C3", "Among the other-agent paradigms (Table III), Stepwise Prediction has the lowest ORR",
              _lowest("III", "stepwise", "ORR")),
        *_reward_claims(),
    )


CLAIMS = paper_claims()


# --- verdicts --------------------------------------------------------------------------------------


def part_verdict(side: str, e: Estimate) -> str:
    """A part's verdict from its estimate (see the module docstring)."""
    if not e.has_interval:
        return INCONCLUSIVE
    if side == "lower":
        return SUPPORTED if e.high < 0 else CONTRADICTED if e.low >= 0 else INCONCLUSIVE
    if side == "higher":
        return SUPPORTED if e.low > 0 else CONTRADICTED if e.high <= 0 else INCONCLUSIVE
    if side == "zero":
        return SUPPORTED if e.value == 0 and e.low == 0 and e.high == 0 else CONTRADICTED if e.low > 0 else INCONCLUSIVE
    raise ValueError(f"side {side!r}: expected 'lower', 'higher' or 'zero'")


def claim_verdict(verdicts: Sequence[str]) -> str:
    """A claim's verdict from its parts' (see the module docstring): on the testable parts (not ``CONSTANT``)."""
    testable = [v for v in verdicts if v != CONSTANT]
    if verdicts and not testable:
        return CONSTANT
    if CONTRADICTED in testable:
        return CONTRADICTED
    return SUPPORTED if testable and all(v == SUPPORTED for v in testable) else INCONCLUSIVE


@dataclass
class ClaimResult:
    claim: Claim
    verdict: str
    parts: list[tuple[Part, Estimate, str]]  # part, estimate, its verdict
    missing: list[Row]
    lines: dict[tuple[str, str], Line] = field(default_factory=dict)  # (table, row key) -> the line judged
    config: tuple[tuple[str, str], ...] = ()  # the configs of those lines, together

    @property
    def key(self) -> str:
        """The claim's key, and the config it was judged on where its rows have one (``C1 [model.horizon=8]``)."""
        return self.claim.key + (" [" + ", ".join(f"{k}={v}" for k, v in self.config) + "]" if self.config else "")

    @property
    def untestable(self) -> list[Part]:
        return [p for p, _, v in self.parts if v == CONSTANT]

    @property
    def verdict_text(self) -> str:
        """The verdict and, where some parts are not testable here, which."""
        if not self.untestable:
            return self.verdict
        parts = "; ".join(self.label_part(p) for p in self.untestable)
        return f"{self.verdict}: {parts}" if self.verdict == CONSTANT else f"{self.verdict}; {CONSTANT}: {parts}"

    def label_part(self, part: Part) -> str:
        return part.describe(lambda row: self.lines[_key(row)].label if _key(row) in self.lines else row.label)


def _key(row: Row) -> tuple[str, str]:
    return row.table, row.key


def row_lines(row: Row, runs: Sequence[Run], context: Sequence[str], warnings: list[str]
              ) -> list[tuple[Line, dict[int, Run]]]:
    """The lines of ``row`` among ``runs`` (one env and budget; ``lines_of``) with the ok run of each seed, those
    with one."""
    members = [r for r in runs if r.status != "skipped" and row.matches(r.identity())]
    out = []
    for line, line_runs in lines_of(row, members, context):
        ok = {s: r for s, r in one_per_seed(line.key, line_runs, warnings).items() if r.status == "ok"}
        out += [(line, ok)] if ok else []
    return out


def _shared_keys(lines: Mapping[tuple[str, str], Sequence[tuple[Line, dict[int, Run]]]]) -> str:
    """The keys that lines of several rows name, with their values: why no choice of lines is comparable."""
    values: dict[str, set[str]] = {}
    named: dict[str, set[tuple[str, str]]] = {}
    for row, found in lines.items():
        for line, _ in found:
            for k, v in line.config:
                values.setdefault(k, set()).add(v)
                named.setdefault(k, set()).add(row)
    shared = [k for k in values if len(named[k]) > 1 and len(values[k]) > 1]
    return ", ".join(f"{k}: {' / '.join(sorted(values[k]))}" for k in shared)


def estimate(part: Part, runs: dict[tuple[str, str], dict[int, Run]]) -> Estimate:
    """The part's statistic and interval; ``runs``: per row (``(table, key)``) its ok run of each seed."""
    metric = get_metric(part.metric)
    if part.baseline is None:
        return cell_interval(runs[_key(part.row)], metric)
    return paired_difference(runs[_key(part.row)], runs[_key(part.baseline)], metric, part.factor)


def judge_part(part: Part, runs: dict[tuple[str, str], dict[int, Run]]) -> tuple[Estimate, str]:
    """The part's estimate and verdict: ``CONSTANT`` for a comparison whose metric is constant over every
    episode of both rows, else ``part_verdict``."""
    e = estimate(part, runs)
    if part.baseline is not None and constant_episodes(
            [*runs[_key(part.row)].values(), *runs[_key(part.baseline)].values()], get_metric(part.metric)):
        return e, CONSTANT
    return e, part_verdict(part.side, e)


def judge(claim: Claim, runs: Sequence[Run], warnings: list[str], context: Sequence[str] | None = None
          ) -> list[ClaimResult]:
    """One claim over ``runs`` (one env and budget; ``context``: their context keys, ``aggregate.context_keys``):
    one result per comparable choice of one line per row (see the module docstring)."""
    if context is None:
        context = context_keys([r for r in runs if r.status != "skipped"])
    lines = {_key(row): row_lines(row, runs, context, warnings) for row in claim.rows}
    missing = [row for row in claim.rows if not lines[_key(row)]]
    if missing:
        return [ClaimResult(claim, "not testable (missing rows: " + ", ".join(r.label for r in missing) + ")", [],
                            missing)]
    if (count := math.prod(len(found) for found in lines.values())) > MAX_CHOICES:
        return [ClaimResult(claim, f"not testable ({count} choices of one config per row: more than {MAX_CHOICES}; "
                                   "give the folders of fewer configs)", [], [])]
    choices = [chosen for chosen in itertools.product(*lines.values())
               if all(comparable(a, b) for (a, _), (b, _) in itertools.combinations(chosen, 2))]
    if not choices:
        return [ClaimResult(claim, "not testable (no choice of one config per row agrees on the keys they share: "
                                   f"{_shared_keys(lines)})", [], [])]
    out = []
    for chosen in choices:
        by_row = {_key(line.row): ok for line, ok in chosen}
        config = dict(kv for line, _ in chosen for kv in line.config)
        parts = [(part, *judge_part(part, by_row)) for part in claim.parts]
        out.append(ClaimResult(claim, claim_verdict([v for _, _, v in parts]), parts, [],
                               {_key(line.row): line for line, _ in chosen},
                               tuple(sorted(config.items(), key=lambda kv: (not kv[0].endswith(".name"), kv[0])))))
    return out


@dataclass
class ClaimGroup:
    env: str | None
    budget: str | None
    seeds: list[int]
    results: list[ClaimResult]


def judge_all(runs: Sequence[Run], claims: Sequence[Claim] = CLAIMS) -> tuple[list[ClaimGroup], list[str]]:
    """Every claim per (env, budget) of the runs with a result; and the warnings."""
    ok = [r for r in runs if r.status == "ok"]
    warnings: list[str] = []
    groups = []
    for env, budget in sorted({(r.table_env, r.budget) for r in ok}, key=lambda k: (env_order(k[0]), str(k[1]))):
        members = [r for r in runs if (r.table_env, r.budget) == (env, budget)]
        seeds = sorted({r.seed for r in members if r.seed is not None and r.status == "ok"})
        context = context_keys([r for r in members if r.status != "skipped"])
        groups.append(ClaimGroup(env, budget, seeds, [res for c in claims for res in judge(c, members, warnings,
                                                                                             context)]))
    return groups, list(dict.fromkeys(warnings))


# --- claims.md -------------------------------------------------------------------------------------


def _estimate_text(res: ClaimResult, part: Part, e: Estimate) -> str:
    d = get_metric(part.metric).decimals
    sign = "" if part.baseline is None else "+"
    statistic = res.label_part(part)
    text = f"{statistic} = {e.value:{sign}.{d}f}" if e.value == e.value else f"{statistic}: no value"
    if e.has_interval:
        return text + f" [{e.low:{sign}.{d}f}, {e.high:{sign}.{d}f}]"
    return text + f" (no interval: {e.reason})"


def to_markdown(groups: Sequence[ClaimGroup]) -> str:
    lines = ["# Claims", "",
             f"Each part: a paired difference row − baseline over the same evaluation episodes (same seed and "
             f"evaluation episode seed), the mean over seeds, with its {CONFIDENCE:.0%} bootstrap interval "
             "(pairs resampled within seeds); claimed lower: supported if the interval is below 0, contradicted if "
             "it is at or above 0; higher: the mirror; a BR of 0: supported if the observed BR and its interval "
             "are 0, contradicted if the interval is above 0; else, or without an interval, inconclusive; a "
             "comparison whose metric is constant over every episode of both rows: not testable here. A claim is "
             "judged on its testable parts: contradicted if a part is, supported if all are, else inconclusive; "
             "runs of different configs are judged apart, the claim's key naming the config (python -m "
             "forsim.claims; definitions in forsim/claims.py)."]
    for g in groups:
        where = ", ".join(x for x in (f"env={g.env}" if g.env else "", f"budget={g.budget}" if g.budget else "") if x)
        lines += ["", f"## {where} (seeds {', '.join(map(str, g.seeds))})", "", "| Claim | Verdict | Evidence |",
                  "|:--|:--|:--|"]
        for res in g.results:
            evidence = "<br>".join(f"{_estimate_text(res, p, e)}: {v}" for p, e, v in res.parts) or "—"
            verdict = (f"**{res.verdict}**" + _md_escape(res.verdict_text[len(res.verdict):]) if res.parts
                       else _md_escape(res.verdict))
            lines.append(_md_escape(f"| {res.key}: {res.claim.text} | ") + verdict + _md_escape(f" | {evidence} |"))
    return "\n".join(lines)


def _md_escape(text: str) -> str:
    """Row labels' ``*`` (Table II's constant-action rows) as literal asterisks, not emphasis."""
    return text.replace("*", r"\*")


def make_claims(folders: Sequence[str | Path], out: str | Path | None = None) -> tuple[str, list[ClaimGroup], Path]:
    """Judge every claim over the runs below ``folders`` and write ``claims.md`` to ``out`` (default: the
    first folder). Raises ``LookupError`` (writing nothing) where no run has a result, and
    ``forsim.tables.runs.OutputInRunFolder`` where ``out`` (or the default) is a run folder or inside one."""
    runs = find_runs(folders)
    where = output_folder(out, folders, runs)
    groups, warnings = judge_all(runs)
    for w in warnings:
        log.warning("%s", w)
    if not groups:
        where = ", ".join(str(f) for f in folders)
        raise LookupError(f"no run with a result (metrics.csv) below {where}")
    markdown = to_markdown(groups)
    path = where / "claims.md"
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(path, lambda p: Path(p).write_text(markdown + "\n"))
    return markdown, groups, path


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m forsim.claims",
                                     description="The paper's claims tested on paired differences (see forsim.claims).")
    parser.add_argument("folders", nargs="+", help="sweep folder(s) (or run folders) to search for runs")
    parser.add_argument("--out", default=None, help="output folder for claims.md (default: the first folder; never a "
                                                    "run folder: give --out for a run folder given alone)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    try:
        markdown, _, path = make_claims(args.folders, args.out)
    except LookupError as err:
        print(f"python -m forsim.claims: nothing written: {err}", file=sys.stderr)
        return 1
    except OutputInRunFolder as err:
        print(f"python -m forsim.claims: nothing written: {err}", file=sys.stderr)
        return 2
    print(markdown)
    log.info("wrote %s", path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
