"""Hydra entry point: ``python -m forsim.run [group=choice ...] [key=value ...]``.

The recipe of one experiment (:func:`run`), in the order of the paper's pipeline::

    logs  = demos_stage(cfg)                      # driving logs (cached)
    pre   = pretrain_stage(cfg, logs)             # imitation pre-training (cached)
    tuned = finetune_stage(cfg, pre, run_dir)     # closed-loop fine-tuning (resumable)
    evaluation = evaluate_stage(cfg, tuned.planner, run_dir)   # metrics.csv
    plot_training_curves(run_dir)                 # figures, after the stages

That is ``algo.recipe: finetune``; an algo of ``algo.recipe: frea`` (``algo=frea``, :mod:`forsim.recipes`) has
stages of its own instead of the first three (:mod:`forsim.frea`: feasibility, then PPO from scratch), then the
same evaluation.

:func:`main` first checks the config (a bad value or an added key exits with code 2 before anything is
written), then holds the run folder (:mod:`forsim.rundir`: one process per folder, the recorded config
must match, a complete folder is not recomputed) and runs the recipe. In a sweep a failing job records
``FAILED`` (its traceback) in its folder and the others go on; the sweep then exits non-zero and lists
the failed jobs (:class:`SweepSummary`). Stage modules are imported inside the functions so that
``--help`` and config errors answer at once.
"""

from __future__ import annotations

import logging
import random
import shutil
import sys
import time
import traceback
from pathlib import Path
from typing import Any

import hydra
from hydra.core.hydra_config import HydraConfig
from hydra.experimental.callback import Callback
from hydra.types import RunMode
from omegaconf import DictConfig

from forsim.config import CONFIG_NAME, CONFIG_PATH, ConfigError, check_overrides, register, renamed_key, validate

log = logging.getLogger("forsim")
DESCRIBED_GROUPS = ("env", "world", "model", "algo", "rollout", "others", "reward", "budget")


def seed_everything(seed: int) -> None:
    """One seed drives python, numpy and torch (highway-env is seeded per episode from it)."""
    import numpy as np
    import torch

    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def describe(cfg: DictConfig) -> str:
    choices = dict(HydraConfig.get().runtime.choices) if HydraConfig.initialized() else {}
    if choices.get("world") == "auto":  # say which world auto chose
        choices["world"] = f"auto({cfg.world.name})"
    return " ".join(f"{group}={choices.get(group, '?')}" for group in DESCRIBED_GROUPS) + f" seed={cfg.seed}"


def _timed(name: str, stage, *args):
    start = time.perf_counter()
    log.info("stage %s ...", name)
    out = stage(*args)
    log.info("stage %s done in %.1f s", name, time.perf_counter() - start)
    return out


def run(cfg: DictConfig, run_dir: Path) -> dict:
    """The recipe of one run in ``run_dir`` (module docstring); returns the evaluation metrics."""
    from forsim.algos import uses_forward_simulation
    from forsim.demos import demos_stage
    from forsim.evaluate import evaluate_stage
    from forsim.finetune import finetune_stage
    from forsim.frea import feasibility_stage, frea_stage
    from forsim.pretrain import pretrain_stage
    from forsim.provenance import CODE_PREFIX, MACHINE_PREFIX, code_version, machine
    from forsim.recipes import recipe_of
    from forsim.threads import describe as describe_threads
    from forsim.threads import set_threads

    validate(cfg)
    seed_everything(cfg.seed)
    set_threads(cfg.threads)  # null: the policy's default (forsim.threads.default_threads)
    log.info("forsim run: %s", describe(cfg))
    log.info("run folder: %s", run_dir)
    log.info("threads: %s", describe_threads())
    log.info("%s%s", CODE_PREFIX, code_version())
    log.info("%s%s", MACHINE_PREFIX, machine())
    if not uses_forward_simulation(cfg.algo):
        log.info("algo=%s does not forward-simulate: rollout=%s and others=%s are recorded but not used",
                 cfg.algo.name, cfg.rollout.name, cfg.others.name)

    if recipe_of(cfg.algo) == "frea":  # algo.recipe (forsim.recipes)
        log.info("algo=%s trains its policy from scratch: demos=%s and model=%s are recorded but not used",
                 cfg.algo.name, cfg.demos.name, cfg.model.name)
        feasibility = _timed("feasibility", feasibility_stage, cfg)
        policy = _timed("frea", frea_stage, cfg, feasibility, run_dir)
        evaluation = _timed("evaluate", evaluate_stage, cfg, policy, run_dir)
    else:
        logs = _timed("demos", demos_stage, cfg)
        pre = _timed("pretrain", pretrain_stage, cfg, logs)
        tuned = _timed("finetune", finetune_stage, cfg, pre, run_dir)
        evaluation = _timed("evaluate", evaluate_stage, cfg, tuned.planner, run_dir)
    draw_figures(run_dir)
    print(summary_table(cfg, evaluation, run_dir))
    return evaluation


def draw_figures(run_dir: Path) -> None:
    """The run's figures from what its stages wrote (the training curves, when it fine-tuned)."""
    from forsim.viz import plot_training_curves, scalar_files

    if scalar_files(run_dir):
        plot_training_curves(run_dir)


def summary_table(cfg: DictConfig, evaluation: dict, run_dir: Path) -> str:
    """A short plain-text table of the evaluation, printed at the end of a run."""
    lines = [f"forsim {describe(cfg)}", f"evaluation ({evaluation.get('episodes', 0)} episodes) -> {run_dir}"]
    width = max((len(k) for k in evaluation), default=0)
    lines += [f"  {k:<{width}}  {v:.4g}" if isinstance(v, float) else f"  {k:<{width}}  {v}"
              for k, v in evaluation.items()]
    return "\n".join(lines)


def run_in_folder(cfg: DictConfig, run_dir: Path) -> dict:
    """Hold ``run_dir`` (:func:`forsim.rundir.open_run`), skip it if complete, else :func:`run` it; a
    successful run removes an earlier attempt's ``FAILED``."""
    from forsim.rows import IDENTITY, LATER_IDENTITY
    from forsim.rundir import is_complete, log_to, open_run

    # A busy folder, or another config's, is refused before the heavy imports (12 s); a complete one is reported on
    # the console only (its run.log stays as its run left it).
    with open_run(run_dir, log_file=False):
        from forsim.metrics import metric_keys

        complete, why = is_complete(run_dir, metric_keys(), [k for k in IDENTITY if k not in LATER_IDENTITY])
        if complete:
            log.info("run folder %s is already complete (metrics.csv is there): nothing to do", run_dir)
            (run_dir / "FAILED").unlink(missing_ok=True)
            return {}
        with log_to(run_dir):
            if why:
                log.warning("%s: not complete, recomputing", why)
            evaluation = run(cfg, run_dir)
        (run_dir / "FAILED").unlink(missing_ok=True)
        return evaluation


# Jobs of a sweep refused by their folder (busy, or another config's) leave the folder untouched: the
# refusal is noted here, in the sweep folder, for the summary.
REFUSED = ".forsim-refused"


class SweepSummary(Callback):
    """After a multirun: list the jobs that failed (``FAILED`` in their folder) or were refused by their
    folder, and exit non-zero if there are any."""

    def on_multirun_end(self, config: DictConfig, **kwargs: Any) -> None:
        sweep_dir = Path(config.hydra.sweep.dir)
        from forsim.rundir import failed_gist

        lines = [f"{p.parent}: {failed_gist(p)}" for p in sorted(sweep_dir.glob("*/FAILED"))]
        notes = sweep_dir / REFUSED
        lines += [f"{sweep_dir / p.stem}: {failed_gist(p)}" for p in sorted(notes.glob("*.txt"))]
        shutil.rmtree(notes, ignore_errors=True)
        if lines:
            print(f"forsim sweep {sweep_dir}: {len(lines)} job(s) failed (each folder's FAILED holds its "
                  "traceback):\n  " + "\n  ".join(lines), file=sys.stderr)
            sys.exit(1)


register()
_in_job = False  # True while main runs a job: Hydra's errors outside a job are the command's (cli)


@hydra.main(version_base="1.3", config_path=CONFIG_PATH, config_name=CONFIG_NAME)
def main(cfg: DictConfig) -> None:
    global _in_job
    _in_job = True
    try:
        _job(cfg)
    finally:
        _in_job = False


def _job(cfg: DictConfig) -> None:
    from forsim.cache import OutOfSpaceError, ReadOnlyCacheError
    from forsim.rundir import RunFolderError, discard_attempt

    hydra_cfg = HydraConfig.get()
    run_dir = Path(hydra_cfg.runtime.output_dir)
    sweep = hydra_cfg.mode == RunMode.MULTIRUN
    try:
        check_overrides(hydra_cfg.overrides.task)
        validate(cfg)
    except ConfigError as err:
        discard_attempt(run_dir)
        log.error("%s", err)
        if not sweep:
            sys.exit(2)
        _mark_failed(run_dir, str(err))
        return
    try:
        run_in_folder(cfg, run_dir)
    except RunFolderError as err:
        log.error("%s", err)
        if not sweep:
            sys.exit(1)
        note = Path(hydra_cfg.sweep.dir) / REFUSED / f"{run_dir.name}.txt"
        note.parent.mkdir(parents=True, exist_ok=True)
        note.write_text(str(err).replace("\n", " "))
    except (OutOfSpaceError, ReadOnlyCacheError) as err:  # one line naming the file or cache and the fix
        log.error("%s", err)
        if not sweep:
            sys.exit(1)
        _mark_failed(run_dir, str(err))
    except Exception as err:
        # In a sweep one failing job must not stop the others: record it in its folder (the summary at
        # the end and the tables script report it) and let the launcher go on. A single run fails loudly.
        if not sweep:
            raise
        log.exception("job failed: %s", err)
        _mark_failed(run_dir, traceback.format_exc())


def _mark_failed(run_dir: Path, text: str) -> None:
    from forsim.cache import atomic_write

    atomic_write(run_dir / "FAILED", lambda p: p.write_text(text))


def cli() -> None:
    """``python -m forsim.run``: :func:`main` under Hydra, with Hydra's own config errors (an unknown group choice
    or key, an override it cannot parse) given the exit code of forsim's (2) and Hydra's message (it lists the valid
    choices), in a single run and a sweep alike; so is a run or sweep folder that cannot be made (its path named).
    Hydra reports both with exit code 1; it raises them instead under ``HYDRA_FULL_ERROR`` (set here while it
    composes and launches). Errors inside a job keep their own handling (:func:`main`; a sweep's failed jobs exit
    1 from :class:`SweepSummary`)."""
    import os

    from hydra.errors import CompactHydraException, ConfigCompositionException, OverrideParseException
    from omegaconf.errors import OmegaConfBaseException

    full = os.environ.get("HYDRA_FULL_ERROR")
    os.environ["HYDRA_FULL_ERROR"] = "1"
    try:
        main()
    except (ConfigCompositionException, OverrideParseException, OmegaConfBaseException) as err:
        if _in_job:  # raised by a job's own code, not by composing the command's config
            raise
        _report(err, full)
        lines = [str(err)] + ([str(err.__cause__)] if isinstance(err, CompactHydraException)
                              and isinstance(err.__cause__, OmegaConfBaseException) else [])
        lines += [hint for arg in sys.argv[1:] if (hint := renamed_key(arg.split("=")[0].lstrip("+~")))]
        print("\n".join(lines), file=sys.stderr)
        sys.exit(2)
    except OSError as err:
        if _in_job or err.filename is None:
            raise
        _report(err, full)
        print(f"forsim: cannot make the run folder {err.filename}: {err.strerror or err} (give a folder this user "
              "may write: hydra.run.dir=..., or hydra.sweep.dir=... with -m)", file=sys.stderr)
        sys.exit(2)
    finally:
        if full is None:
            os.environ.pop("HYDRA_FULL_ERROR", None)
        else:
            os.environ["HYDRA_FULL_ERROR"] = full


def _report(err: BaseException, full: str | None) -> None:
    """The whole traceback, where the user asked Hydra for it (``HYDRA_FULL_ERROR=1``)."""
    if full not in (None, "", "0"):
        traceback.print_exception(err)


if __name__ == "__main__":
    cli()
