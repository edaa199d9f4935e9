"""The config: where Hydra finds it, one ``compose()`` for code outside ``@hydra.main``, and the checks
that Hydra's schema-free YAML cannot express.

- ``CONFIG_MODULE`` (``forsim.conf``, the top-level ``conf/``) holds the config groups. The sweeps
  (``forsim.sweeps``, the top-level ``sweeps/``) are registered as the ``sweep`` group by
  :func:`register` (a Hydra group must be a folder inside a config root, and ``sweeps/`` is its own
  root), together with the ``forsim.presets`` resolver that gives a sweep the presets of table rows
  (:mod:`forsim.rows`). This module is the one place that reads YAML files.
- :func:`compose` is the composed run config for benchmarks, figures, tables and tests.
- :func:`validate`: Hydra already rejects an unknown group choice (listing the valid ones) and an
  unknown key. What is left is values that compose but make no sense; each is reported with the key
  that holds it and what to do, before any work starts.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from importlib import resources

from omegaconf import DictConfig, OmegaConf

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


def register() -> None:
    """Register the ``sweep`` group (every ``sweeps/*.yaml``) in Hydra's ConfigStore and the
    ``forsim.presets`` resolver (``${forsim.presets:I,II}`` -> the presets of those tables' rows) and
    ``forsim.ablations`` (the presets of their ablation rows), ``forsim.world`` (``world=auto``'s choice).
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
    if not OmegaConf.has_resolver("forsim.pid"):  # the pending-config folder of this process (forsim.rundir)
        OmegaConf.register_new_resolver("forsim.pid", os.getpid)
    _registered = True


def compose(overrides: Sequence[str] = (), return_hydra_config: bool = False) -> DictConfig:
    """The run config ``python -m forsim.run <overrides>`` would get (not validated: call
    :func:`validate`). ``return_hydra_config`` keeps the ``hydra`` node (e.g. a sweep's params)."""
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


def to_plain(cfg) -> dict:
    """A (nested) mapping or OmegaConf config as a plain, resolved dict."""
    return OmegaConf.to_container(cfg, resolve=True) if OmegaConf.is_config(cfg) else dict(cfg)


class ConfigError(ValueError):
    """An impossible value in the composed config; the message names the key and the fix."""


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
        raise ConfigError(f"invalid config:\n  - {keys}: added with '+', but no code reads it (no config declares "
                          "it)\nCheck the spelling against python -m forsim.run --cfg job (keys are overridden "
                          "without '+').")


def _multiple_of(value: float, step: float) -> bool:
    ratio = value / step
    return math.isclose(ratio, round(ratio), rel_tol=0.0, abs_tol=1e-6) and round(ratio) >= 1


def _frea_problems(get) -> list[str]:
    """``algo=frea``'s values that compose but make no sense (``conf/algo/frea.yaml``, ``conf/feasibility/``,
    ``budget.frea``)."""
    from forsim.frea.switch import FEASIBILITY_MODES

    problems = []
    mode = get("algo.feasibility_mode")
    if mode not in FEASIBILITY_MODES:
        problems.append(f"algo.feasibility_mode={mode!r}: one of {', '.join(FEASIBILITY_MODES)}")
    for key in ("algo.control_limits.acceleration", "algo.control_limits.steering", "algo.goal_distance",
                "algo.shaping_scale", "algo.reward.goal_radius", "algo.feasibility.delta", "algo.feasibility.radius"):
        value = get(key)
        if not isinstance(value, int | float) or not value > 0:
            problems.append(f"{key}={value!r} must be > 0")
    counts = ("iterations", "steps_per_iteration", "feasibility.steps", "feasibility.updates")
    on_torch = [f"budget.frea.torch.{k}" for k in (*counts, "worlds")]  # the world=torch values, where set
    for key in (*(f"budget.frea.{k}" for k in counts), "algo.feasibility.batch_size",
                *(k for k in on_torch if get(k) is not None)):
        value = get(key)
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            problems.append(f"{key}={value!r} must be a whole number (>= 1)")
    worlds, steps = get("budget.frea.torch.worlds"), get("budget.frea.torch.steps_per_iteration")
    steps = get("budget.frea.steps_per_iteration") if steps is None else steps
    if isinstance(worlds, int) and worlds >= 1 and isinstance(steps, int) and steps % worlds:
        problems.append(f"budget.frea.torch.steps_per_iteration={steps} is not a multiple of "
                        f"budget.frea.torch.worlds={worlds}: on world=torch the worlds collect the same number each")
    for key, closed in (("algo.feasibility.expectile", False), ("algo.feasibility.tau", True),
                        ("algo.feasibility.gamma", False), ("algo.gae.gamma", True), ("algo.gae.lmbda", True)):
        value = get(key)
        if not isinstance(value, int | float) or not (0.0 < value <= 1.0 if closed else 0.0 < value < 1.0):
            problems.append(f"{key}={value!r} must be in (0, 1{']' if closed else ')'}")
    unsafe, safe = get("algo.feasibility.unsafe"), get("algo.feasibility.safe")
    if not (isinstance(unsafe, int | float) and isinstance(safe, int | float) and safe <= 0 < unsafe):
        problems.append(f"algo.feasibility.unsafe={unsafe!r} and safe={safe!r}: the constraint h must be > 0 where "
                        "violated and <= 0 elsewhere (the LFR is V_h <= 0)")
    return problems


def _torch_world_problems(get) -> list[str]:
    """``world=torch``: a scenario it models, a positive batch, a known dtype."""
    from forsim.envs.coverage import COVERED
    from forsim.envs.coverage import DTYPE_NAMES as DTYPES

    problems = []
    scenario = get("env.name")
    if scenario not in COVERED:
        problems.append(f"world=torch models env={'|'.join(COVERED)}, not env={scenario} (its lanes or junction rules "
                        "stay with highway-env): use world=highway_env with it")
    batch = get("world.batch")
    if isinstance(batch, bool) or not isinstance(batch, int) or batch < 1:
        problems.append(f"world.batch={batch!r} must be a whole number >= 1 (worlds stepped at once)")
    if get("world.dtype") not in DTYPES:
        problems.append(f"world.dtype={get('world.dtype')!r}: one of {sorted(DTYPES)}")
    worlds, steps = get("budget.finetune.torch_worlds"), get("budget.finetune.steps_per_iteration")
    if worlds is not None and (isinstance(worlds, bool) or not isinstance(worlds, int) or worlds < 1):
        problems.append(f"budget.finetune.torch_worlds={worlds!r} must be a whole number >= 1")
    elif isinstance(worlds, int) and isinstance(steps, int) and steps % worlds:
        problems.append(f"budget.finetune.steps_per_iteration={steps} is not a multiple of "
                        f"budget.finetune.torch_worlds={worlds}: each world collects the same number of steps")
    return problems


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


def validate(cfg: DictConfig) -> None:
    """Raise ``ConfigError`` for the first impossible value; return silently if all are sane."""
    problems: list[str] = []

    def get(key: str):
        return OmegaConf.select(cfg, key, default=None)

    def positive(key: str, integer: bool = False) -> None:
        value = get(key)
        if value is None:
            return
        if integer and (isinstance(value, bool) or not isinstance(value, int)):
            problems.append(f"{key}={value!r} must be a whole number (>= 1)")
        elif not value > 0:
            problems.append(f"{key}={value!r} must be > 0")

    for key in ("env.dt", "env.decision_period", "env.duration", "env.cbv_radius", "env.cbv_release_radius",
                "env.scene.lane_spacing", "env.scene.crop_back", "env.scene.crop_ahead",
                "model.lane_spacing", "model.ref_spacing"):
        positive(key)
    for key in ("env.n_cbv", "env.scene.max_agents", "env.scene.history", "env.scene.max_lanes",
                "model.d_model", "model.n_heads", "model.encoder_layers", "model.decoder_layers",
                "model.n_ref", "model.n_lon", "model.horizon", "model.n_neighbors", "model.n_lanes",
                "model.lane_points", "model.ref_points", "model.history_frames", "model.ffn_ratio",
                "model.predictor.d_model", "model.predictor.n_heads", "model.predictor.encoder_layers",
                "model.predictor.ffn_ratio",
                "budget.demos.episodes", "budget.pretrain.epochs", "budget.pretrain.batch_size",
                "budget.finetune.iterations", "budget.finetune.steps_per_iteration", "budget.probe.episodes",
                "budget.probe.states", "algo.epochs", "algo.batch_size", "budget.eval.episodes",
                "budget.eval.torch_episodes", "workers"):
        positive(key, integer=True)
    for key in ("budget.demos.duration", "budget.eval.duration", "budget.probe.duration"):
        positive(key)

    seed = get("seed")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        problems.append(f"seed={seed!r} must be a whole number >= 0 (it picks the episode seeds of logs, "
                        "collection and evaluation)")
    checkpoint = get("pretrain_checkpoint")
    if checkpoint is not None:
        path = os.path.abspath(os.path.expanduser(str(checkpoint)))
        if not os.path.isfile(path):
            problems.append(f"pretrain_checkpoint={checkpoint}: no such file ({path}); give the path of a "
                            "python -m forsim.pretrain checkpoint, or leave it null to pre-train")
        elif not os.access(path, os.R_OK):
            problems.append(f"pretrain_checkpoint={checkpoint}: the file is not readable (permissions)")

    dt = get("env.dt")
    if isinstance(dt, int | float) and dt > 0:
        for key in ("env.decision_period", "rollout.replan_period"):
            value = get(key)
            if isinstance(value, int | float) and value > 0 and not _multiple_of(value, dt):
                problems.append(f"{key}={value} is not a multiple of env.dt={dt} (use e.g. {key}={5 * dt:g})")

    if get("env.mix") is not None:
        from forsim.envs.mix import mix_problems

        problems += mix_problems(cfg.env)
    radius, release = get("env.cbv_radius"), get("env.cbv_release_radius")
    if isinstance(radius, int | float) and isinstance(release, int | float) and release < radius:
        problems.append(f"env.cbv_release_radius={release} is below env.cbv_radius={radius}: "
                        "a CBV would be released as soon as it is chosen")
    frames, history = get("model.history_frames"), get("env.scene.history")
    if isinstance(frames, int) and isinstance(history, int) and frames > history:
        problems.append(f"model.history_frames={frames} exceeds env.scene.history={history}: the scenes keep "
                        f"{history} frames per agent (lower model.history_frames or raise env.scene.history)")
    for prefix in ("model", "model.predictor"):
        d_model, heads = get(f"{prefix}.d_model"), get(f"{prefix}.n_heads")
        if isinstance(d_model, int) and isinstance(heads, int) and heads > 0 and d_model % heads:
            problems.append(f"{prefix}.d_model={d_model} is not divisible by {prefix}.n_heads={heads}")
    if get("model.n_ref") is not None and get("model.n_ref") > 3:
        problems.append(f"model.n_ref={get('model.n_ref')}: reference lines are the current, left and "
                        "right lanes, so at most 3")
    frac = get("budget.pretrain.val_fraction")
    if frac is not None and not 0.0 < frac < 1.0:
        problems.append(f"budget.pretrain.val_fraction={frac} must be in (0, 1)")
    gamma = get("reward.gamma")
    if gamma is not None and not 0.0 < gamma <= 1.0:
        problems.append(f"reward.gamma={gamma} must be in (0, 1]")
    if get("algo.feasibility_mode") is not None:
        problems += _frea_problems(get)
    if get("world.name") == "torch":
        problems += _torch_world_problems(get)
    problems += device_problems(get("device") or "cpu")

    if problems:
        raise ConfigError("invalid config:\n  - " + "\n  - ".join(problems)
                          + "\nFix the value on the command line (key=value) or in its config file.")
