"""The Hydra app composes every group choice, rejects bad input before any work, and says why."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from omegaconf import OmegaConf

from forsim.config import ConfigError, compose, group_choices, validate

GROUPS = ("env", "model", "algo", "rollout", "others", "reward", "budget")


def choices(group: str) -> list[str]:
    return group_choices(group)  # as installed (the tests also run against a wheel, outside the checkout)


def make(*overrides: str):
    return compose(list(overrides))


@pytest.mark.parametrize("group", GROUPS)
def test_every_choice_composes_and_validates(group):
    assert choices(group), f"group {group} has no choices"
    for choice in choices(group):
        cfg = make(f"{group}={choice}")
        validate(cfg)
        assert cfg[group].name == choice


def test_default_is_forsim_on_small_budget():
    cfg = make()
    assert (cfg.algo.name, cfg.rollout.name, cfg.others.name) == ("rift", "aligned", "stepwise")
    assert cfg.budget.name == "small" and cfg.model.name == "small"


def test_paper_budget_brings_the_paper_model_unless_overridden():
    assert make("budget=paper").model.name == "paper"
    assert make("budget=paper", "model=small").model.name == "small"


def test_variant_configs_inherit_their_parent():
    grpo = make("algo=grpo").algo
    assert grpo.loss.clip_epsilon == 0.2 and grpo.loss.dual_clip is None and grpo.loss.kl_coef == 0.2
    assert grpo.optimizer.lr == make("algo=rift").algo.optimizer.lr
    assert make("env=merge").env.dt == 0.1
    assert make("model=paper").model.n_lon == 12


@pytest.mark.parametrize(
    ("override", "key"),
    [
        ("model.horizon=-4", "model.horizon"),
        ("env.n_cbv=0", "env.n_cbv"),
        ("env.decision_period=0.25", "env.decision_period"),
        ("rollout.replan_period=0.33", "rollout.replan_period"),
        ("env.dt=0", "env.dt"),
        ("model.n_heads=5", "model.d_model"),
        ("model.predictor.n_heads=3", "model.predictor.d_model"),
        ("model.history_frames=11", "model.history_frames"),
        ("model.ffn_ratio=0", "model.ffn_ratio"),
        ("reward.gamma=1.5", "reward.gamma"),
        ("env.n_cbv=1.5", "env.n_cbv"),
    ],
)
def test_impossible_values_name_their_key(override, key):
    cfg = make(override)
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        validate(cfg)


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("threads=-2", "threads=-2 must be a whole number (>= 1)"),
        ("threads=0", "threads=0 must be a whole number (>= 1)"),
        ("budget.eval.episodes=100000000", "budget.eval.episodes=100000000 must be a whole number (>= 1, <= 500_000)"),
        ("budget.probe.episodes=100001", "budget.probe.episodes=100001 must be a whole number (>= 1, <= 100_000)"),
        ("budget.demos.episodes=400000", "budget.demos.episodes=400000 must be a whole number (>= 1, <= 399_999)"),
        ("budget.pretrain.patience=0", "budget.pretrain.patience=0 must be a whole number (>= 1)"),
        ("budget.pretrain.lr=-1", "budget.pretrain.lr=-1 must be > 0"),
        ("budget.pretrain.radius=0", "budget.pretrain.radius=0 must be > 0"),
        ("seed=10000000000000", "seed=10000000000000 must be a whole number (>= 0, <= 9_223_372_036_853)"),
    ],
)
def test_values_that_torch_or_numpy_would_refuse_are_config_errors(override, message):
    """Each of these used to fail (or be ignored) only once a stage ran, after the run folder was made."""
    with pytest.raises(ConfigError) as err:
        validate(make(override))
    assert message in str(err.value)
    validate(make("threads=1", "budget.eval.episodes=500000", "budget.demos.episodes=399999", "seed=9223372036853"))


@pytest.mark.slow  # 24 composes, about 6 s
def test_one_evaluation_key_on_both_worlds_with_each_budgets_counts():
    from forsim.evaluate import eval_episodes

    counts = {"tiny": (1, 2), "small": (50, 200), "paper": (200, 1000)}  # (highway_env, torch): as before the merge
    for budget, (on_highway_env, on_torch) in counts.items():
        assert eval_episodes(make(f"budget={budget}", "world=highway_env")) == on_highway_env
        assert eval_episodes(make(f"budget={budget}", "world=torch")) == on_torch
        assert eval_episodes(make(f"budget={budget}")) == on_torch  # world=auto on the highway: torch
        for env in ("roundabout", "intersection", "mix"):  # world=auto on every scenario: torch
            assert eval_episodes(make(f"budget={budget}", f"env={env}")) == on_torch
        assert eval_episodes(make(f"budget={budget}", "env=mix", "world=highway_env")) == on_highway_env
    for world in ("torch", "highway_env"):  # a count given holds on either world
        assert eval_episodes(make("budget.eval.episodes=7", f"world={world}")) == 7


def test_an_old_config_with_torch_episodes_names_the_new_key():
    from omegaconf import open_dict

    from forsim.config import check_overrides

    cfg = make()
    with open_dict(cfg):
        cfg.budget.eval.torch_episodes = 200
    with pytest.raises(ConfigError, match=r"budget\.eval\.torch_episodes is no longer read: use budget\.eval\."):
        validate(cfg)
    with pytest.raises(ConfigError, match=r"torch_episodes is no longer read: use budget\.eval\.episodes"):
        check_overrides(["+budget.eval.torch_episodes=5"])


def run_cli(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "forsim.run", *args], cwd=cwd, capture_output=True,
                          text=True, timeout=120)


@pytest.mark.slow
def test_help_lists_groups_and_choices(tmp_path):
    out = run_cli("--help", cwd=tmp_path).stdout
    for group in GROUPS:
        assert f"{group}: " + ", ".join(choices(group)) in out


@pytest.mark.slow
def test_unknown_choice_fails_before_work_listing_valid_ones(tmp_path):
    res = run_cli("algo=nope", cwd=tmp_path)
    assert res.returncode != 0
    assert "Could not find 'algo/nope'" in res.stderr
    for choice in choices("algo"):
        assert choice in res.stderr
    assert not (tmp_path / "outputs").exists()


@pytest.mark.slow
def test_unknown_key_fails_before_work(tmp_path):
    res = run_cli("env.lanes=3", cwd=tmp_path)
    assert res.returncode != 0 and "env.lanes" in res.stderr
    assert not (tmp_path / "outputs").exists()


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["experiment=forsimm"], "Could not find 'experiment/forsimm'"),  # an unknown group choice
        (["algo=RIFT"], "Could not find 'algo/RIFT'"),
        (["env=Highway"], "Could not find 'env/Highway'"),
        (["budget=tinyy"], "Could not find 'budget/tinyy'"),
        (["others=nothing"], "Could not find 'others/nothing'"),
        (["budget.eval.episode=3"], "Could not override 'budget.eval.episode'"),  # an unknown key
        (["budget.eval.torch_episodes=5"], "budget.eval.torch_episodes is no longer read: use budget.eval.episodes"),
        (["algo=["], "no viable alternative at input '['"),  # bad override syntax
        (["+budget.eval.episode=3"], "budget.eval.episode: added with '+', but no code reads it"),
        (["-m", "algo=il,RIFT", "hydra/launcher=basic"], "Could not find 'algo/RIFT'"),  # a sweep's job
        (["-m", "budget.eval.episode=3"], "Could not override 'budget.eval.episode'"),
    ],
)
@pytest.mark.slow
def test_every_config_error_exits_2_with_its_message(args, message, tmp_path):
    res = run_cli(*args, "hydra.run.dir=run", "hydra.sweep.dir=sweep", cwd=tmp_path)
    assert res.returncode == 2, res.stderr[-2000:]
    assert message in res.stdout + res.stderr
    assert "Traceback" not in res.stderr
    assert not (tmp_path / "run").exists()
    # a sweep's jobs are composed once Hydra's sweeper wrote the sweep's multirun.yaml: no job folder is made
    assert not [p for p in (tmp_path / "sweep").glob("*") if p.name != "multirun.yaml"]


@pytest.mark.slow
def test_impossible_value_fails_with_key_and_exit_code(tmp_path):
    res = run_cli("env.decision_period=0.25", "hydra.run.dir=run", cwd=tmp_path)
    assert res.returncode == 2
    assert "env.decision_period=0.25 is not a multiple of env.dt=0.1" in res.stdout + res.stderr
    # A rejected config writes nothing: no run folder is left behind.
    assert not (tmp_path / "run").exists()


def test_a_missing_key_is_an_error_naming_it_and_null_stays_allowed_where_it_may_be():
    from omegaconf import open_dict

    cfg = make()
    with open_dict(cfg):
        del cfg.model["n_lon"], cfg.env.scene["history"], cfg.budget.eval["duration"], cfg.algo["recipe"]
    with pytest.raises(ConfigError) as err:
        validate(cfg)
    for key in ("model.n_lon", "env.scene.history", "budget.eval.duration", "algo.recipe"):
        assert f"{key} is missing" in str(err.value)
    validate(make("budget.finetune.torch_worlds=null", "pretrain_checkpoint=null", "workers=null"))
    with pytest.raises(ConfigError, match=r"env\.duration=None"):  # null only under env=mix (each scenario's own)
        validate(make("env.duration=null"))


def test_every_problem_is_reported_at_once():
    with pytest.raises(ConfigError) as err:
        validate(make("model.d_model=-3", "env.n_cbv=0", "budget.eval.episodes=0", "reward.gamma=2"))
    for key in ("model.d_model", "env.n_cbv", "budget.eval.episodes", "reward.gamma"):
        assert f"{key}=" in str(err.value)


def test_every_algo_declares_its_recipe():
    from forsim.recipes import RECIPES

    recipes = {choice: make(f"algo={choice}").algo.recipe for choice in choices("algo")}
    assert set(recipes.values()) <= set(RECIPES) and recipes["frea"] == "frea" and recipes["rift"] == "finetune"


def test_components_built_directly_refuse_bad_arguments_naming_the_key():
    from forsim.envs.batched import BatchedTrafficEnv
    from forsim.models.planner import Planner

    with pytest.raises(ConfigError, match=r"model\.d_model=-3 must be a whole number"):
        Planner(d_model=-3)
    with pytest.raises(ConfigError, match=r"model\.d_model=30 is not divisible by model\.n_heads=4"):
        Planner(d_model=30, n_heads=4)
    env = make().env
    with pytest.raises(ConfigError, match=r"env\.n_cbv=0 must be a whole number"):
        BatchedTrafficEnv(scene=env.scene, highway=env.highway, reward=None, n_cbv=0)
    with pytest.raises(ConfigError, match=r"env\.scene\.max_agents is missing"):
        BatchedTrafficEnv(scene={"history": 10}, reward=None)


@pytest.mark.slow
def test_the_config_check_imports_no_torch(tmp_path):
    """A refused run answers at once: the groups' rules live in light modules beside their components."""
    code = ("import sys\nfrom forsim.config import compose, validate\n"
            "for o in ([], ['env=mix'], ['algo=frea'], ['algo=ppo', 'world=highway_env']):\n    validate(compose(o))\n"
            "print(sorted(m for m in ('torch', 'torchrl', 'highway_env', 'gymnasium') if m in sys.modules))")
    res = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "[]"


@pytest.mark.parametrize("overrides", [
    ["budget=tiny", "cache_dir=/tmp/x", "seed=3"],
    ["model.horizon=8", "algo=ppo"],  # a key before a choice: Hydra applies keys after the defaults list
    ["algo=frea", "algo.feasibility.delta=0.2", "++budget.finetune.nonsense=1", "~budget.eval.duration"],
    ["budget=paper", "model=small", "rollout.replan_period=1.0"],
])
def test_compose_in_two_steps_equals_hydras_composition(overrides):
    """compose() composes the group choices once and applies the key overrides to a copy (forsim.config.compose):
    the same config, flags included, as Hydra's own composition of the whole list."""
    from forsim.config import _hydra_compose

    mine, hydras = compose(overrides), _hydra_compose(tuple(overrides), False)
    assert OmegaConf.to_yaml(mine) == OmegaConf.to_yaml(hydras)
    assert OmegaConf.is_struct(mine) and OmegaConf.is_struct(hydras)
    mine.seed = 99  # a copy per call: changing one changes no later composition
    assert compose(overrides).seed == hydras.seed
    with pytest.raises(Exception, match="Could not override 'budget.eval.episode'"):
        compose([*overrides, "budget.eval.episode=3"])


@pytest.mark.parametrize("env", ["highway", "mix"])
def test_a_scenario_without_road_draws_in_the_logs_domain_is_refused_before_any_work(env):
    """demos=human draws each scenario's road (conf/demos/human.yaml road.<scenario>): a scenario without them is a
    config error naming the key, not a failure in the demos stage; demos=matched keeps the world's roads."""
    from omegaconf import open_dict

    cfg = make(f"env={env}", "demos=human")
    with open_dict(cfg):
        del cfg.demos.road["highway"]
    with pytest.raises(ConfigError, match=r"demos=human draws no road for the scenario 'highway'.*add road\.highway"):
        validate(cfg)
    validate(make(f"env={env}", "demos=matched"))
    frea = make(f"env={env}", "algo=frea")  # FREA builds no driving logs
    with open_dict(frea):
        del frea.demos.road["highway"]
    validate(frea)


def test_every_env_config_targets_the_env_class():
    """``cfg.env`` is instantiable: its ``_target_`` is the env class (a renamed class would leave a dead name)."""
    from hydra.utils import get_class

    from forsim.envs.batched import BatchedTrafficEnv

    for choice in choices("env"):
        assert get_class(make(f"env={choice}").env._target_) is BatchedTrafficEnv, choice
