"""The config: where Hydra finds it, one ``compose()`` for code outside ``@hydra.main``, and the checks
that Hydra's schema-free YAML cannot express.

- ``CONFIG_MODULE`` (``forsim.conf``, the top-level ``conf/``) holds the config groups. The sweeps
  (``forsim.sweeps``, the top-level ``sweeps/``) are registered as the ``sweep`` group by
  :func:`register` (a Hydra group must be a folder inside a config root, and ``sweeps/`` is its own
  root), together with the ``forsim.presets`` resolver that gives a sweep the presets of table rows
  (:mod:`forsim.rows`). This module is the one place that reads YAML files.
- :func:`compose` is the composed run config for benchmarks, figures, tables and tests.
- :func:`validate`: Hydra already rejects an unknown group choice (listing the valid ones) and an
  unknown key. What is left is values that compose but make no sense, and keys a component reads that the
  config lacks; each is reported with the key that holds it and what to do, all in one
  :class:`~forsim.checks.ConfigError`, before any work starts. Each group's rules live beside the component
  that reads the group, whose constructor applies them too (:mod:`forsim.checks`); this module keeps only the
  rules across groups and those of the root's own keys.
"""

from __future__ import annotations

import copy
import functools
import math
import os
from collections.abc import Sequence
from importlib import resources

from omegaconf import DictConfig, OmegaConf

from forsim.checks import MISSING, ConfigError, Rules, check, is_number, is_whole, lookup

# Keys that do not change what a run computes (where caches live, how many threads and processes it uses): left
# out of a run's key (forsim.checkpoint), of the run-folder comparison (forsim.rundir) and of the tables' configs.
IGNORED_KEYS = ("cache_dir", "threads", "workers")
CONFIG_MODULE = "forsim.conf"
CONFIG_PATH = f"pkg://{CONFIG_MODULE}"
CONFIG_NAME = "config"
SWEEPS_MODULE = "forsim.sweeps"
_registered = False


def group_choices(group: str) -> list[str]:
    """The choices of a config group shipped in ``forsim.conf`` (``conf/<group>/<name>.yaml``)."""
    folder = resources.files(CONFIG_MODULE).joinpath(group)
    return sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".yaml")) if folder.is_dir() else []


def sweep_names() -> list[str]:
    """The sweep definitions shipped in ``forsim.sweeps`` (``sweeps/<name>.yaml``)."""
    return sorted(p.name[:-5] for p in resources.files(SWEEPS_MODULE).iterdir() if p.name.endswith(".yaml"))


def _presets_resolver(*tables: str) -> str:
    from forsim.rows import presets_of

    return ",".join(presets_of(str(t) for t in tables))


def _ablations_resolver(*tables: str) -> str:
    from forsim.rows import presets_of

    return ",".join(presets_of((str(t) for t in tables), ablation=True))


def _world_resolver(scenario: str) -> str:
    """``world=auto``'s world for ``env.name == scenario``: ``torch`` where the batched world models it."""
    from forsim.envs.coverage import COVERED

    return "torch" if str(scenario) in COVERED else "highway_env"


def _by_world(counts, *, _root_) -> object:
    """``${forsim.by_world:{highway_env: 50, torch: 200}}``: the value of this run's world (``world.name``), so one
    key (``budget.eval.episodes``) holds each world's default and a value given on the command line holds on both."""
    world = OmegaConf.select(_root_, "world.name")
    if world not in counts:
        raise ConfigError(f"forsim.by_world: no value for world {world!r} in {dict(counts)}")
    return counts[world]


def register() -> None:
    """Register the ``sweep`` group (every ``sweeps/*.yaml``) in Hydra's ConfigStore and the
    ``forsim.presets`` resolver (``${forsim.presets:I,II}`` -> the presets of those tables' rows) and
    ``forsim.ablations`` (the presets of their ablation rows), ``forsim.world`` (``world=auto``'s choice),
    ``forsim.by_world`` (a value per world, :func:`_by_world`).
    Idempotent; ``forsim.run`` and :func:`compose` call it before composing."""
    global _registered
    if _registered:
        return
    from hydra.core.config_store import ConfigStore

    store = ConfigStore.instance()
    for name in sweep_names():
        node = OmegaConf.load(resources.files(SWEEPS_MODULE).joinpath(f"{name}.yaml"))
        store.store(group="sweep", name=name, node=node, package="_global_", provider="forsim.sweeps")
    if not OmegaConf.has_resolver("forsim.presets"):
        OmegaConf.register_new_resolver("forsim.presets", _presets_resolver)
    if not OmegaConf.has_resolver("forsim.ablations"):
        OmegaConf.register_new_resolver("forsim.ablations", _ablations_resolver)
    if not OmegaConf.has_resolver("forsim.world"):  # world=auto: torch where it models the scenario
        OmegaConf.register_new_resolver("forsim.world", _world_resolver)
    if not OmegaConf.has_resolver("forsim.by_world"):  # budget.eval.episodes: each world's default count
        OmegaConf.register_new_resolver("forsim.by_world", _by_world)
    if not OmegaConf.has_resolver("forsim.pid"):  # the pending-config folder of this process (forsim.rundir)
        OmegaConf.register_new_resolver("forsim.pid", os.getpid)
    _registered = True


def compose(overrides: Sequence[str] = (), return_hydra_config: bool = False) -> DictConfig:
    """The run config ``python -m forsim.run <overrides>`` would get (not validated: call
    :func:`validate`). ``return_hydra_config`` keeps the ``hydra`` node (e.g. a sweep's params).

    Each call returns a config of its own (a copy: the caller may change it). Hydra reads and merges some twenty
    YAML files per composition (about 0.2 s), and tables, figures, benchmarks and tests compose the same configs
    again and again with a few keys changed, so a composition is done as Hydra does it, in its two steps, the
    first remembered for the process: the group choices (``algo=rift``, ``+experiment=...``) compose the defaults
    list, once per distinct set (:func:`_remembered_compose`); the key overrides (``model.horizon=8``,
    ``+key=v``, ``~key``) are then applied to a copy by Hydra's own ``_apply_overrides_to_config``, the function
    its composition ends with (``tests/test_config.py`` checks the two paths give equal configs). The config files
    do not change while a process runs, and interpolations (``${oc.env:FORSIM_CACHE,...}``) stay unresolved. The
    ``hydra`` node holds the process's runtime (its working directory), so it and ``hydra.*`` overrides are
    composed afresh."""
    if return_hydra_config:
        return _hydra_compose(tuple(overrides), True)
    choices, keys = _split_overrides(overrides)
    cfg = copy.deepcopy(_remembered_compose(choices))
    if keys:
        from hydra._internal.config_loader_impl import ConfigLoaderImpl
        from hydra.core.override_parser.overrides_parser import OverridesParser

        ConfigLoaderImpl._apply_overrides_to_config(OverridesParser.create().parse_overrides(list(keys)), cfg)
    return cfg


def _split_overrides(overrides: Sequence[str]) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """``overrides`` as (what composes the defaults list, what sets keys of the composed config), each in its
    order: a key override names a key path (``a.b``, a root key such as ``seed``), not a config group, a package
    (``@``) or the ``hydra`` node; anything else (and a sweep, which compose refuses) goes to Hydra whole."""
    from hydra.core.override_parser.overrides_parser import OverridesParser

    groups = set(config_groups())
    choices, keys = [], []
    for line, o in zip(overrides, OverridesParser.create().parse_overrides(list(overrides)), strict=True):
        name = o.key_or_group
        is_key = ("/" not in name and "@" not in name and o.package is None and not o.is_sweep_override()
                  and name not in groups and name.split(".")[0] != "hydra")
        (keys if is_key else choices).append(line)
    return tuple(choices), tuple(keys)


@functools.lru_cache(maxsize=256)
def _remembered_compose(overrides: tuple[str, ...]) -> DictConfig:
    return _hydra_compose(overrides, False)


def _hydra_compose(overrides: tuple[str, ...], return_hydra_config: bool) -> DictConfig:
    from hydra import compose as hydra_compose
    from hydra import initialize_config_module

    register()
    with initialize_config_module(config_module=CONFIG_MODULE, version_base="1.3"):
        return hydra_compose(config_name=CONFIG_NAME, overrides=list(overrides),
                             return_hydra_config=return_hydra_config)


def read_config(path) -> DictConfig:
    """A config file Hydra wrote (a run's ``config.yaml``), not resolved (forsim's resolvers registered, so that
    its ``${forsim.world:...}`` resolves)."""
    register()
    return OmegaConf.load(path)


def run_config(run_dir) -> DictConfig:
    """The composed config a run recorded (``<run_dir>/.hydra/config.yaml``, not resolved)."""
    from pathlib import Path

    return read_config(Path(run_dir) / ".hydra" / "config.yaml")


def run_overrides(run_dir) -> list[str]:
    """The command-line overrides a run recorded (``<run_dir>/.hydra/overrides.yaml``): composing them
    again gives its config."""
    from pathlib import Path

    path = Path(run_dir) / ".hydra" / "overrides.yaml"
    if not path.exists():
        raise FileNotFoundError(f"{path} not found: {run_dir} is not a forsim run folder")
    return [str(x) for x in OmegaConf.load(path)]


def config_groups() -> list[str]:
    """Every config group a ``+group=choice`` override may add: the folders of ``conf/`` (Hydra's own
    groups included, under ``hydra/``) and the registered ``sweep`` group."""
    folders = [p.name for p in resources.files(CONFIG_MODULE).iterdir() if p.is_dir() and not p.name.startswith("_")]
    return sorted([*folders, "sweep"])


def check_overrides(overrides: Sequence[str]) -> None:
    """Raise ``ConfigError`` for ``+key=value`` overrides that add a key no config declares: Hydra's ``+``
    appends any key, so a typo (``+budget.finetune.epoch=4``) would be accepted and never read.
    ``+group=choice`` (adding a config group) and ``++key=value`` (force) stay allowed."""
    from hydra.core.override_parser.overrides_parser import OverridesParser

    added = [o for o in OverridesParser.create().parse_overrides(list(overrides))
             if o.is_add() and o.key_or_group.split("@")[0].split("/")[0] not in config_groups()]
    if added:
        keys = ", ".join(o.key_or_group for o in added)
        renamed = [hint for o in added if (hint := renamed_key(o.key_or_group))]
        raise ConfigError(f"invalid config:\n  - {keys}: added with '+', but no code reads it (no config declares "
                          "it)" + "".join(f"\n  - {hint}" for hint in renamed)
                          + "\nCheck the spelling against python -m forsim.run --cfg job (keys are overridden "
                          "without '+').")


def renamed_key(key: str) -> str | None:
    """What to use instead of ``key`` where it is a key that is no longer read (:data:`forsim.budget.RENAMED`)."""
    from forsim.budget import RENAMED

    stage, _, name = key.removeprefix("budget.").partition(".")
    new = RENAMED.get(stage, {}).get(name) if key.startswith("budget.") else None
    return f"{key} is no longer read: use {new}" if new else None


def _multiple_of(value: float, step: float) -> bool:
    ratio = value / step
    return math.isclose(ratio, round(ratio), rel_tol=0.0, abs_tol=1e-6) and round(ratio) >= 1


DEVICE_TYPES = ("cpu", "cuda")


def device_problems(value) -> list[str]:
    """What is wrong with ``device=value`` (empty if it names a device this machine has; ``forsim.device``). torch
    is imported only to look for a CUDA device, so a ``device=cpu`` config is checked at once."""
    kind, _, index = str(value).partition(":")
    if kind not in DEVICE_TYPES or (index and not index.isdigit()):
        return [f"device={value!r}: one of {', '.join(DEVICE_TYPES)} (or cuda:N)"]
    if kind == "cpu":
        return [] if not index or index == "0" else [f"device={value!r}: the CPU has no index (device=cpu)"]
    import torch

    if not torch.cuda.is_available():
        return [f"device={value!r}: torch sees no CUDA device on this machine (torch.cuda.is_available() is "
                f"False, torch {torch.__version__}); run with device=cpu, or install a CUDA build of torch"]
    if index and int(index) >= torch.cuda.device_count():
        return [f"device={value!r}: this machine has {torch.cuda.device_count()} CUDA device(s), "
                f"cuda:0 .. cuda:{torch.cuda.device_count() - 1}"]
    return []


def root_problems(cfg: DictConfig) -> list[str]:
    """The root config's own keys (``conf/config.yaml``; no group's): ``seed`` (its episode seeds fit in int64),
    ``threads``, ``workers``, ``pretrain_checkpoint`` and ``device`` (:func:`device_problems`)."""
    from forsim.budget import MAX_SEED

    r = Rules(cfg)
    r.whole("seed", minimum=0, maximum=MAX_SEED, why="it picks the episode seeds of logs, collection and evaluation")
    r.whole("threads", nullable=True, why="torch's intra-op threads; null leaves torch's default")
    r.whole("workers", nullable=True)
    checkpoint = r.get("pretrain_checkpoint", nullable=True)
    if checkpoint:
        path = os.path.abspath(os.path.expanduser(str(checkpoint)))
        if not os.path.isfile(path):
            r.add(f"pretrain_checkpoint={checkpoint}: no such file ({path}); give the path of a "
                  "python -m forsim.pretrain checkpoint, or leave it null to pre-train")
        elif not os.access(path, os.R_OK):
            r.add(f"pretrain_checkpoint={checkpoint}: the file is not readable (permissions)")
    device = r.get("device", optional=True)
    return r.problems + device_problems("cpu" if device is MISSING or device is None else device)


def group_problems(cfg: DictConfig) -> list[str]:
    """Every config group's own rules, each kept beside the component that reads the group (and that its
    constructor applies too): ``model`` (:mod:`forsim.models.checks`), ``env`` and ``world``
    (:mod:`forsim.envs.checks`), ``reward`` and an algo's ``step_reward`` (:mod:`forsim.reward_checks`), ``budget``
    (:mod:`forsim.budget`), ``algo`` (:mod:`forsim.recipes`; ``algo.recipe: frea``'s keys and ``budget.frea``:
    :mod:`forsim.frea.checks`), ``collision`` and ``others.held`` (:mod:`forsim.rollout.checks`), ``schedule``
    (:mod:`forsim.schedule_checks`), ``collection`` (:mod:`forsim.envs.checks`)."""
    from forsim.budget import budget_problems
    from forsim.envs.checks import collection_problems, env_problems, world_problems
    from forsim.models.checks import model_problems
    from forsim.recipes import algo_problems
    from forsim.reward_checks import reward_problems
    from forsim.rollout.checks import collision_problems, others_problems
    from forsim.schedule_checks import schedule_problems

    problems = (model_problems(lookup(cfg, "model")) + env_problems(lookup(cfg, "env"))
                + world_problems(lookup(cfg, "world")) + budget_problems(lookup(cfg, "budget"))
                + algo_problems(lookup(cfg, "algo")) + reward_problems(lookup(cfg, "reward"))
                + collision_problems(lookup(cfg, "collision")) + others_problems(lookup(cfg, "others"))
                + schedule_problems(cfg) + collection_problems(cfg))
    step_reward = lookup(cfg, "algo.step_reward")
    if step_reward is not MISSING and step_reward is not None:  # ppo, reinforce, rtr, rs: the real step's reward
        problems += reward_problems(step_reward, "algo.step_reward")
    if lookup(cfg, "algo.recipe") == "frea":
        from forsim.frea.checks import frea_problems

        problems += frea_problems(cfg)
    return problems


def cross_problems(cfg: DictConfig) -> list[str]:
    """The rules that tie groups together: the decision period and the virtual step are multiples of the time
    step (``env.decision_period``, ``rollout.replan_period`` vs ``env.dt``), the encoders read no more history than
    the scenes keep (``model.history_frames`` vs ``env.scene.history``), and the batched world models the scenario
    and splits the fine-tuning's steps evenly (``world=torch`` vs ``env.name``, ``budget.finetune``)."""
    r = Rules(cfg)
    dt = lookup(cfg, "env.dt")
    replan = r.positive("rollout.replan_period")
    if is_number(dt) and dt > 0:
        for key, value in (("env.decision_period", lookup(cfg, "env.decision_period")),
                           ("rollout.replan_period", replan)):
            if is_number(value) and value > 0 and not _multiple_of(value, dt):
                r.add(f"{key}={value} is not a multiple of env.dt={dt} (use e.g. {key}={5 * dt:g})")
    frames, history = lookup(cfg, "model.history_frames"), lookup(cfg, "env.scene.history")
    if is_whole(frames) and is_whole(history) and frames > history:
        r.add(f"model.history_frames={frames} exceeds env.scene.history={history}: the scenes keep "
              f"{history} frames per agent (lower model.history_frames or raise env.scene.history)")
    if lookup(cfg, "world.name") == "torch":
        from forsim.envs.coverage import COVERED

        scenario = lookup(cfg, "env.name")
        if scenario not in COVERED:
            r.add(f"world=torch models env={'|'.join(COVERED)}, not env={scenario} (its lanes or junction rules "
                  "stay with highway-env): use world=highway_env with it")
        worlds, steps = lookup(cfg, "budget.finetune.torch_worlds"), lookup(cfg, "budget.finetune.steps_per_iteration")
        if is_whole(worlds) and is_whole(steps) and steps % worlds:
            r.add(f"budget.finetune.steps_per_iteration={steps} is not a multiple of "
                  f"budget.finetune.torch_worlds={worlds}: each world collects the same number of steps")
    if lookup(cfg, "algo.recipe") != "frea":  # FREA builds no driving logs
        r.problems += _road_draw_problems(cfg)
    return r.problems


def _road_draw_problems(cfg: DictConfig) -> list[str]:
    """The driving logs' domain draws a road for every scenario the run plays (``demos.road.<scenario>``, where the
    domain draws roads: ``demos=human``), so that a scenario added to ``conf/env`` without its draws is refused here,
    not in the demos stage (:func:`forsim.envs.world._road_spec` says the same there)."""
    roads = lookup(cfg, "demos.road")
    if not roads or roads is MISSING:  # demos=matched: the world's own roads
        return []
    mix = lookup(cfg, "env.mix")
    played = ([k for k, w in mix.items() if is_number(w) and w > 0] if mix and mix is not MISSING
              else [lookup(cfg, "env.name")])
    domain = lookup(cfg, "demos.name")
    return [f"demos={domain} draws no road for the scenario {name!r} (it has {sorted(roads)}): add road.{name} to "
            f"conf/demos/{domain}.yaml (highway-env config keys of that scenario), or road.{name}: null to keep its "
            "road" for name in played if name not in roads]


def validate(cfg: DictConfig) -> None:
    """Raise one ``ConfigError`` listing every impossible value (each group's own rules, :func:`group_problems`;
    the rules across groups, :func:`cross_problems`; the root's keys, :func:`root_problems`); return silently if
    all are sane. A key a rule reads that the config lacks is a problem too. Imports no torch (``device=cpu``)."""
    problems = group_problems(cfg) + cross_problems(cfg) + root_problems(cfg)
    check(list(dict.fromkeys(problems)))
