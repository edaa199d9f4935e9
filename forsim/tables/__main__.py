"""``python -m forsim.tables <folder> [<folder> ...] [--out DIR] [--tables I,II]``: see ``forsim.tables``."""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence

from forsim.rows import ROWS, TABLE_NAMES
from forsim.tables import DEFAULT_BASELINE, NoTables, OutputInRunFolder, make_tables

log = logging.getLogger("forsim.tables")


def _table_names(text: str) -> list[str]:
    names = [t.strip() for t in text.split(",") if t.strip()]
    unknown = [t for t in names if t not in TABLE_NAMES]
    if unknown or not names:
        raise argparse.ArgumentTypeError(f"{text!r}: expected a comma-separated list of {', '.join(TABLE_NAMES)}")
    return names


def _row_key(text: str) -> str:
    keys = list(dict.fromkeys(r.key for r in ROWS))
    if text not in keys:
        raise argparse.ArgumentTypeError(f"{text!r}: expected a row key of forsim.rows: {', '.join(keys)}")
    return text


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m forsim.tables",
                                     description="The paper's Tables I-III from run folders (see forsim.tables).")
    parser.add_argument("folders", nargs="+", help="sweep folder(s) (or run folders) to search for runs")
    parser.add_argument("--out", default=None, help="output folder (default: the first folder; never a run folder: "
                                                    "give --out for a run folder given alone)")
    parser.add_argument("--tables", type=_table_names, default=None,
                        help="only these tables, e.g. I,II (default: chosen from the runs, see forsim.tables)")
    parser.add_argument("--baseline", type=_row_key, default=DEFAULT_BASELINE,
                        help="the row the paired differences are taken against (a row key of forsim.rows; "
                             f"default {DEFAULT_BASELINE})")
    parser.add_argument("--no-figures", action="store_true", help="skip the bar charts")
    parser.add_argument("--no-curves", action="store_true", help="skip the runs' training-curve figures")
    parser.add_argument("--no-scenarios", action="store_true",
                        help="no per-scenario breakdown of env=mix runs (tables of the whole mix only)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    try:
        report = make_tables(args.folders, args.out, figures=not args.no_figures, curves=not args.no_curves,
                             tables=args.tables, baseline=args.baseline, by_scenario=not args.no_scenarios)
    except NoTables as err:
        print(f"python -m forsim.tables: no table written: {err}", file=sys.stderr)
        return 1
    except OutputInRunFolder as err:
        print(f"python -m forsim.tables: no table written: {err}", file=sys.stderr)
        return 2
    print(report.markdown)
    log.info("wrote %s", ", ".join(str(p) for p in report.files[:5 + len(report.results)]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
