"""The rows of the paper's Tables I-III: one registry for the sweeps, ``forsim.tables``, ``forsim.bench
forward`` and the tests.

A row is defined by what ran: the config choices in ``Row.choices`` (``algo``, ``demos``, and for the
algos that forward-simulate, ``rollout`` and ``others``). A run belongs to every row whose choices it matches,
whatever preset (``experiment=``) or overrides produced it, so ``-m algo=il,rift`` fills the IL and
RIFT rows of Table I, and the one ForSim run (rift + aligned + stepwise) is the ForSim row of Table I,
the Trajectory-Aligned row of Table II and the Stepwise row of Table III at once. ``Row.preset`` is
the experiment preset (``conf/experiment/<preset>.yaml``) that selects those choices: identical rows
share one preset, so a sweep over several tables trains each configuration once.

To add a row: one entry here and, if no preset selects its choices yet, one file in
``conf/experiment/``; ``tests/test_sweeps.py`` checks that they agree.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

__all__ = ["IDENTITY", "IDENTITY_KEYS", "LATER_IDENTITY", "run_identity", "Row", "ROWS", "TABLE_NAMES", "rows_of",
           "presets_of", "paradigm_pairs", "row_of"]

# The identity columns of ``metrics.csv`` (what ran), in order.
IDENTITY = ("experiment", "algo", "rollout", "others", "demos", "env", "world", "budget", "v_max", "seed")
# Where each identity column is in a run's config.
IDENTITY_KEYS = {"experiment": "experiment", "algo": "algo.name", "rollout": "rollout.name", "others": "others.name",
                 "demos": "demos.name", "env": "env.name", "world": "world.name", "budget": "budget.name",
                 "v_max": "reward.v_max", "seed": "seed"}  # world: the one world=auto chose
# Identity columns a run may predate (``metrics.csv`` without them is still usable, and complete): each is then
# taken from the run's ``.hydra/config.yaml``, or is this value where the config predates it too (before the
# ``demos`` group, the driving logs were the closed-loop world's own: ``demos=matched``; before the ``world``
# group, highway-env was the real domain; before ``reward.v_max``, the velocity bound was the lane's: None).
LATER_IDENTITY = {"demos": "matched", "world": "highway_env", "v_max": None}
# The driving logs of the paper's rows: another domain's drivers (``conf/demos/human.yaml``), as Pluto's
# nuPlan logs are to CARLA. ``demos=matched`` (the closed-loop world's own drivers) is an ablation row.
PAPER_DEMOS = "human"
TABLE_NAMES = ("I", "II", "III")


def run_identity(cfg: Any) -> dict[str, Any]:
    """The identity columns of a run's ``metrics.csv`` from its config (a DictConfig), in ``IDENTITY``
    order (None where the config lacks the key or cannot resolve it)."""
    from omegaconf import OmegaConf  # here: this module imports nothing beyond the standard library

    return {k: OmegaConf.select(cfg, IDENTITY_KEYS[k], default=None, throw_on_resolution_failure=False)
            for k in IDENTITY}


@dataclass(frozen=True)
class Row:
    """One row of one table.

    table: "I", "II" or "III". key: unique within its table. label: as printed. preset: the
    experiment preset that runs it. choices: the identity values that define it (a run matches when it
    has every one). kind: the paper's "Type" column (Table I). group: rows of another group are
    separated by a rule. reference: a row that is not in the paper (shown, marked, never ranked).
    ablation: a row that varies a setting the paper fixes; it is run by ``sweep=ablations`` (and
    ``sweep=all``), not by its table's sweep."""

    table: str
    key: str
    label: str
    preset: str
    choices: Mapping[str, str] = field(default_factory=dict)
    kind: str = ""
    group: int = 0
    reference: bool = False
    ablation: bool = False

    def matches(self, identity: Mapping[str, object]) -> bool:
        return all(identity.get(k) == v for k, v in self.choices.items())


def _rl(algo: str, rollout: str | None = None, others: str | None = None, demos: str = PAPER_DEMOS,
        v_max: float | None = None) -> dict[str, str]:
    """The choices of a row: the algo, the driving logs and the velocity term's bound (``reward.v_max``: None, the
    lane's speed limit), plus the forward simulation where the algo uses one."""
    out = {"algo": algo, "demos": demos, "v_max": v_max}
    if rollout is not None:
        out.update(rollout=rollout, others=others)
    return out


RIFT_SIM = ("trajectory_tracking", "constant_action")  # RIFT's forward simulation (PDM-Closed style)
FORSIM_SIM = ("aligned", "stepwise")

ROWS: tuple[Row, ...] = (
    # Table I: comparison in controllability and realism.
    Row("I", "il", "Pluto", "il", _rl("il"), "IL", 0),
    Row("I", "sft", "SFT-Pluto", "sft", _rl("sft"), "SFT", 1),
    Row("I", "rs", "RS-Pluto", "rs", _rl("rs"), "SFT+RLFT", 1),
    Row("I", "rtr", "RTR-Pluto", "rtr", _rl("rtr"), "SFT+RLFT", 1),
    Row("I", "ppo", "PPO-Pluto", "ppo", _rl("ppo"), "RLFT", 1),
    Row("I", "reinforce", "REINFORCE-Pluto", "reinforce", _rl("reinforce"), "RLFT", 1),
    Row("I", "grpo", "GRPO-Pluto", "grpo", _rl("grpo", *RIFT_SIM), "RLFT", 1),
    Row("I", "rift", "RIFT-Pluto", "rift", _rl("rift", *RIFT_SIM), "RLFT", 1),
    Row("I", "forsim", "ForSim-Pluto (ours)", "forsim", _rl("rift", *FORSIM_SIM), "RLFT", 1),
    # FREA: PPO from scratch (no driving logs, no pre-training: its demos column is the default's, unused).
    Row("I", "frea", "FREA", "frea", _rl("frea"), "RL", 1),
    # Not in the paper: the closed-loop world's own IDM/MOBIL drivers on the CBV slots, what "realistic"
    # means there and how far IL falls short of it.
    Row("I", "idm", "IDM (the world's drivers)", "idm", _rl("idm"), "reference", 2, reference=True),
    # Not in the paper: IL pre-trained on logs of the closed-loop world's own drivers (no domain shift).
    Row("I", "il_matched", "Pluto, matched logs", "il_matched", _rl("il", demos="matched"), "ablation", 2,
        reference=True, ablation=True),
    # Not in the paper: RIFT's CARLA bound of the velocity reward (20 m/s) instead of the lane's speed limit.
    Row("I", "rift_vmax20", "RIFT-Pluto, v_max 20 m/s", "rift_vmax20", _rl("rift", *RIFT_SIM, v_max=20.0),
        "ablation", 2, reference=True, ablation=True),
    Row("I", "forsim_vmax20", "ForSim-Pluto, v_max 20 m/s", "forsim_vmax20", _rl("rift", *FORSIM_SIM, v_max=20.0),
        "ablation", 2, reference=True, ablation=True),
    # Table II: centre-agent paradigms under RIFT's objective (* constant-action other agents).
    Row("II", "perfect_tracking+constant_action", "Perfect Tracking*", "center_perfect_tracking",
        _rl("rift", "perfect_tracking", "constant_action"), group=0),
    Row("II", "trajectory_tracking+constant_action", "Trajectory Tracking*", "rift", _rl("rift", *RIFT_SIM), group=0),
    Row("II", "max_likelihood+stepwise", "Max-Likelihood", "center_max_likelihood",
        _rl("rift", "max_likelihood", "stepwise"), group=1),
    Row("II", "mode_consistent+stepwise", "Mode-Consistent", "center_mode_consistent",
        _rl("rift", "mode_consistent", "stepwise"), group=1),
    Row("II", "aligned+stepwise", "Trajectory-Aligned", "forsim", _rl("rift", *FORSIM_SIM), group=1),
    # Table III: other-agent paradigms with the Trajectory-Aligned centre agent.
    Row("III", "constant_action", "Constant-Action", "others_constant_action",
        _rl("rift", "aligned", "constant_action")),
    Row("III", "single", "Single-Prediction", "others_single", _rl("rift", "aligned", "single")),
    Row("III", "stepwise", "Stepwise Prediction", "forsim", _rl("rift", *FORSIM_SIM)),
)


def rows_of(table: str) -> tuple[Row, ...]:
    if table not in TABLE_NAMES:
        raise KeyError(f"unknown table {table!r}: expected one of {', '.join(TABLE_NAMES)}")
    return tuple(r for r in ROWS if r.table == table)


def presets_of(tables: Iterable[str], ablation: bool = False) -> list[str]:
    """The experiment presets that run every row of ``tables`` (the ablation rows instead, with
    ``ablation``), each once, in table order."""
    out: list[str] = []
    for table in tables:
        out += [r.preset for r in rows_of(table) if r.ablation == ablation and r.preset not in out]
    return out


def row_of(table: str, identity: Mapping[str, object]) -> Row | None:
    """The row of ``table`` that a run with this identity (``IDENTITY`` values) belongs to, or None."""
    return next((r for r in rows_of(table) if r.matches(identity)), None)


def paradigm_pairs() -> list[tuple[str, str]]:
    """Every (rollout, others) pair of Tables II and III, each once: what ``forsim.bench forward`` times."""
    pairs: list[tuple[str, str]] = []
    for r in ROWS:
        if r.table in ("II", "III") and (pair := (r.choices["rollout"], r.choices["others"])) not in pairs:
            pairs.append(pair)
    return pairs
