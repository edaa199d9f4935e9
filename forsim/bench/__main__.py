"""Benchmarks: ``python -m forsim.bench {planner,...} [options]``.

Each subcommand is one entry of ``COMMANDS``: a benchmark module with ``HELP`` (its help line),
``add_arguments(subparser)`` and ``run(args)`` (the benchmark, with the parsed arguments). Add a
benchmark by adding a module and an entry. At the top the modules import only torch and the config, so
``--help`` is quick: the rest of the library (tensordict, highway-env, TorchRL) is imported inside ``run``.
"""

from __future__ import annotations

import argparse
import sys

from forsim.bench import env, evallog, fidelity, forward, parity, planner, predictor, threads, world

# name -> benchmark module
COMMANDS = {"planner": planner, "env": env, "forward": forward, "world": world, "parity": parity, "evallog": evallog,
            "fidelity": fidelity, "predictor": predictor, "threads": threads}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m forsim.bench", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    for name, module in COMMANDS.items():
        p = sub.add_parser(name, help=module.HELP)
        module.add_arguments(p)
        p.set_defaults(run=module.run)
    args = parser.parse_args(argv)
    args.run(args)


if __name__ == "__main__":
    main(sys.argv[1:])
