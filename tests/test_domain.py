"""The driving logs' domain (``demos=human`` / ``matched``) and the ``algo=idm`` reference row."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest
import torch
from omegaconf import OmegaConf
from scipy.stats import truncnorm

from forsim.config import compose
from forsim.demos import demos_path, episode_seeds, load_or_build_demos
from forsim.envs.world import DRIVER_PARAMETERS, HumanDriver, World, draw, draw_drivers
from forsim.metrics import metric_keys
from forsim.pretrain import pretrain_path
from forsim.scene import AgentFeature

N_DRAWS = 20_000
# A sample mean lies within 4 standard errors of its expectation but for a chance of 6e-5 (per check).
Z = 4.0


def human():
    return compose(["demos=human"]).demos


def expected_moments(spec) -> tuple[float, float, float, float]:
    """``(mean, sd, low, high)`` of the distribution ``spec`` describes."""
    if not OmegaConf.is_dict(spec):
        return float(spec), 0.0, float(spec), float(spec)
    if spec.dist == "uniform":
        return (spec.low + spec.high) / 2, (spec.high - spec.low) / math.sqrt(12), spec.low, spec.high
    if spec.dist == "integers":
        k = spec.high - spec.low + 1
        return (spec.low + spec.high) / 2, math.sqrt((k**2 - 1) / 12), spec.low, spec.high
    if spec.dist == "normal":
        a, b = (spec.low - spec.mean) / spec.std, (spec.high - spec.mean) / spec.std
        dist = truncnorm(a, b, loc=spec.mean, scale=spec.std)
        return float(dist.mean()), float(dist.std()), spec.low, spec.high
    values = np.asarray(spec["values"], float)
    return values.mean(), values.std(), values.min(), values.max()


def check_sample(name, values: np.ndarray, spec) -> None:
    mean, sd, low, high = expected_moments(spec)
    n = len(values)
    assert values.min() >= low and values.max() <= high, name
    assert abs(values.mean() - mean) <= Z * sd / math.sqrt(n) + 1e-12, (name, values.mean(), mean)
    # The sample sd's standard error is about sd / sqrt(2n) for these near-normal and bounded shapes;
    # twice that margin covers their heavier or lighter tails.
    assert abs(values.std() - sd) <= 2 * Z * sd / math.sqrt(2 * n) + 1e-12, (name, values.std(), sd)
    if sd > 0:  # the draws fill their range: their extremes are near the ends
        assert values.min() - low < 0.05 * (high - low) and high - values.max() < 0.05 * (high - low), name


@pytest.mark.slow
def test_driver_parameters_are_drawn_as_configured():
    spec = human().drivers
    drivers = draw_drivers(spec, np.random.default_rng(0), N_DRAWS)
    assert set(drivers[0]) == set(DRIVER_PARAMETERS)
    for name in DRIVER_PARAMETERS:
        check_sample(name, np.array([d[name] for d in drivers]), spec[name])
    # Independent draws: parameters of one driver are not correlated with each other.
    table = np.array([[d[name] for name in DRIVER_PARAMETERS if OmegaConf.is_dict(spec[name])] for d in drivers])
    corr = np.corrcoef(table.T)
    assert np.abs(corr[~np.eye(len(corr), dtype=bool)]).max() < Z / math.sqrt(N_DRAWS)


def test_road_keys_are_drawn_as_configured():
    spec = human().road.highway
    rng = np.random.default_rng(1)
    for key in spec:
        check_sample(key, draw(spec[key], rng, N_DRAWS).astype(float), spec[key])
    lanes = draw(spec.lanes_count, rng, N_DRAWS)
    for value in spec.lanes_count["values"]:  # each lane count equally likely
        p = 1 / len(spec.lanes_count["values"])
        assert abs((lanes == value).mean() - p) <= Z * math.sqrt(p * (1 - p) / N_DRAWS)
    assert isinstance(draw(spec.lanes_count, rng), int) and isinstance(draw(3.0, rng), float)


def test_a_truncated_normal_needs_its_mean_inside_its_range():
    with pytest.raises(ValueError, match="mean"):
        draw({"dist": "normal", "mean": 5.0, "std": 1.0, "low": 0.0, "high": 1.0}, np.random.default_rng(0))
    with pytest.raises(ValueError, match="dist"):
        draw({"dist": "gamma"}, np.random.default_rng(0))


@pytest.fixture(scope="module")
def human_world():
    cfg = compose(["demos=human"])
    return cfg, World(cfg.env, seed=4, domain=cfg.demos)


def test_a_human_episode_has_drawn_drivers_and_another_road(human_world):
    cfg, world = human_world
    vehicles = world.vehicles
    assert all(isinstance(v, HumanDriver) for v in vehicles) and world.av is vehicles[0]
    spec = cfg.demos.drivers
    for name in DRIVER_PARAMETERS:
        values = np.array([v.driver[name] for v in vehicles])
        _, sd, low, high = expected_moments(spec[name])
        assert values.min() >= low and values.max() <= high, name
        if sd > 0:
            assert len(np.unique(values)) == len(vehicles), name  # every driver has its own
    # highway-env reads the drawn values as the vehicle's IDM / MOBIL constants.
    for v in vehicles:
        d = v.driver
        assert (v.target_speed, v.TIME_WANTED, v.COMFORT_ACC_MAX, v.COMFORT_ACC_MIN) == (
            d["desired_speed"], d["time_headway"], d["max_acceleration"], -d["comfortable_deceleration"])
        assert v.DISTANCE_WANTED == d["minimum_gap"] + v.LENGTH
        assert (v.POLITENESS, v.LANE_CHANGE_MIN_ACC_GAIN) == (d["politeness"], d["lane_change_threshold"])
        assert v.reaction_frames == round(d["reaction_time"] / world.dt)
    # The road: a drawn lane count and traffic, not the evaluation's.
    lanes = world.env.config["lanes_count"]
    assert lanes in cfg.demos.road.highway.lanes_count["values"] and lanes != cfg.env.highway.lanes_count
    assert len(world.road.network.graph["0"]["1"]) == lanes
    assert len(vehicles) == world.env.config["vehicles_count"] + 1  # and the AV
    assert world.env.config["vehicles_count"] != cfg.env.highway.vehicles_count or \
        world.env.config["vehicles_density"] != cfg.env.highway.vehicles_density


@pytest.mark.slow
def test_human_episodes_are_deterministic_per_seed(human_world):
    cfg, _ = human_world
    a, b, c = (World(cfg.env, seed=s, domain=cfg.demos) for s in (7, 7, 8))
    for _ in range(20):
        for w in (a, b, c):
            w.step_frame()
    assert [v.driver for v in a.vehicles] == [v.driver for v in b.vehicles]
    assert torch.equal(a.scene().agents, b.scene().agents)
    assert [v.driver for v in a.vehicles] != [v.driver for v in c.vehicles]


@pytest.mark.slow
def test_reaction_time_delays_the_idm_command_and_the_lane_keeping_wanders(human_world, monkeypatch):
    cfg, _ = human_world
    world = World(cfg.env, seed=5, domain=cfg.demos)
    decided, applied = {}, {}
    original = HumanDriver.act

    def act(self, action=None):
        original(self, action)
        decided.setdefault(self.forsim_id, []).append(self._commands[-1])  # the IDM's command of this frame
        applied.setdefault(self.forsim_id, []).append(self.action["acceleration"])

    monkeypatch.setattr(HumanDriver, "act", act)
    for _ in range(100):
        world.step_frame()
    checked = 0
    for v in world.vehicles:
        k = v.reaction_frames
        assert k >= round(cfg.demos.drivers.reaction_time.low / world.dt) > 0
        if v.crashed:
            continue
        assert applied[v.forsim_id][k:] == decided[v.forsim_id][:-k]
        assert applied[v.forsim_id][:k] == [decided[v.forsim_id][0]] * k
        checked += 1
    assert checked == len(world.vehicles)
    # The lateral controller tracks each driver's wander, which is not the lane centre.
    wander = np.array([v.wander for v in world.vehicles])
    lat = np.array([v.lane.local_coordinates(v.position)[1] for v in world.vehicles])
    keeping = np.array([v.lane_index == v.target_lane_index for v in world.vehicles])
    assert np.abs(wander).min() > 0 and len(np.unique(wander)) == len(wander)
    assert np.median(np.abs(lat - wander)[keeping]) < 0.1
    assert np.median(np.abs(lat[keeping])) > 0.01


def logs_cfg(tmp_path, demos: str, budget: str = "tiny"):
    """highway-env's logs (world=highway_env: the reference; the batched world's are tested in test_torch_world)."""
    return compose([f"budget={budget}", f"demos={demos}", f"cache_dir={tmp_path}", "world=highway_env"])


@pytest.mark.slow
def test_matched_logs_are_those_of_commit_ffb77bb(tmp_path):
    """Before the demos group (commit ffb77bb) the logs of ``budget=tiny seed=0`` summed to these values
    (built there with ``load_or_build_demos``; bit-identical here on the machine that recorded them)."""
    logs = load_or_build_demos(logs_cfg(tmp_path, "matched"), progress=False)
    assert logs.batch_size == torch.Size([32])
    for key, total in (("future", 14642947.248956945), (("scene", "agents"), 3087232.910446573),
                       (("scene", "lanes"), 5943849.749298096)):
        assert float(logs[key].double().sum()) == pytest.approx(total, rel=1e-9), key


@pytest.mark.slow
def test_matched_logs_are_the_worlds_own_and_the_domains_never_share_a_cache_entry(tmp_path):
    matched, human_cfg = logs_cfg(tmp_path, "matched"), logs_cfg(tmp_path, "human")
    assert demos_path(matched) != demos_path(human_cfg)
    assert pretrain_path(matched) != pretrain_path(human_cfg)
    # Only the choice differs, so the keys differ by what the demos config holds.
    other = logs_cfg(tmp_path, "human")
    other.demos.drivers.politeness.high = 0.6
    assert demos_path(other) != demos_path(human_cfg)
    # matched draws nothing: the same logs as a world without a domain.
    from forsim.demos import build_demos

    seeds = episode_seeds("train", 0, 1)
    a = build_demos(matched.env, seeds, 2.0, 7, progress=False, domain=matched.demos)
    b = build_demos(matched.env, seeds, 2.0, 7, progress=False)
    assert (a == b).all()
    c = build_demos(matched.env, seeds, 2.0, 7, progress=False, domain=human_cfg.demos)
    assert c["scene"].agents.shape == a["scene"].agents.shape
    assert not torch.equal(c["scene"].agents, a["scene"].agents)


def test_human_is_the_default_and_logs_build(tmp_path):
    cfg = compose([f"cache_dir={tmp_path}", "budget=tiny", "budget.demos.episodes=1", "budget.demos.duration=2.0"])
    assert cfg.demos.name == "human"
    logs = load_or_build_demos(cfg, progress=False)
    assert len(logs) == 4 and logs["future_valid"][:, 0].all()
    # The AV of the logs is a human driver too: its speed drifts towards its own desired speed.
    assert logs["scene"].agents[:, 0, -1, AgentFeature.SPEED].std() > 0


# --- algo=idm --------------------------------------------------------------------------------------------


def world_states(env_cfg, seed: int, duration: float) -> list[dict[int, np.ndarray]]:
    """Every frame's ``{vehicle id: AgentFeature row}`` of a world nothing overrides."""
    world = World(env_cfg, seed=seed, duration=duration)
    states = [dict(zip(*world.state(), strict=True))]
    while not world.done:
        world.step_frame()
        states.append(dict(zip(*world.state(), strict=True)))
    return states


@pytest.mark.slow
def test_algo_idm_runs_end_to_end_and_its_cbvs_drive_as_the_world_does(tmp_path, cache_dir):
    from forsim.evallog import read_eval_log
    from forsim.run import run as run_recipe

    run = tmp_path / "run"
    run_recipe(compose(["algo=idm", "budget=tiny", "world=highway_env", f"cache_dir={cache_dir}"]), run)
    metrics = pd.read_csv(run / "metrics.csv")
    assert set(metric_keys()) <= set(metrics.columns) and metrics.loc[0, "algo"] == "idm"
    assert metrics[list(metric_keys())].notna().all(axis=None)
    assert not (run / "finetune.pt").exists()  # nothing trained

    log = read_eval_log(run)
    cbv = log[log.role == "cbv"]
    assert len(cbv) > 0 and (cbv.cbv_slot >= 0).all()
    # Every logged vehicle, the CBVs included, is where a world that nobody overrides puts it.
    cfg = compose(["budget=tiny"])
    seed = episode_seeds("eval", 0, 1)[0]
    states = world_states(cfg.env, seed, float(cfg.budget.eval.duration))
    columns = ["x", "y", "yaw", "speed", "acc", "steer"]
    index = [int(getattr(AgentFeature, c.upper())) for c in columns]
    for frame in (log, cbv):
        expected = np.array([states[t][i][index] for t, i in zip(frame.tick, frame.agent_id, strict=True)])
        np.testing.assert_allclose(frame[columns].to_numpy(), expected, atol=1e-4)
