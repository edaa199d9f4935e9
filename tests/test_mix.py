"""``env=mix`` (``forsim.envs.mix``): the per-seed scenario draw, one Scene shape for every scenario with
each scenario's own export inside it, config errors, the per-scenario road draws of the driving logs'
domain, the evaluation log's scenario and the tables' breakdown by scenario; and the routes in the Scene
(``Scene.agent_route``) that the reference lines follow."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest
import torch

from forsim.config import ConfigError, compose, validate
from forsim.envs.mix import MixedWorld, scenario_configs, scenario_of, scene_shape, weights_of
from forsim.envs.world import World
from forsim.features import featurize

from .conftest import junctions, scenarios
from .test_metrics import track

Z = 4.0  # standard errors: a frequency test that fails by chance about once in 15,000 runs


@pytest.fixture(scope="module")
def mix_cfg():
    return compose(["env=mix"])


def test_each_seed_draws_its_scenario_by_the_weights():
    probabilities = {"highway": 0.25, "merge": 0.0, "roundabout": 0.75}
    draws = [scenario_of(s, probabilities) for s in range(4000)]
    assert draws == [scenario_of(s, probabilities) for s in range(4000)]  # fixed by the seed alone
    p = 0.75
    share = draws.count("roundabout") / len(draws)
    assert abs(share - p) <= Z * math.sqrt(p * (1 - p) / len(draws))
    assert "merge" not in draws  # weight 0: never drawn
    cfg = compose(["env=mix", "env.mix.highway=3", "env.mix.merge=0"])
    assert weights_of(cfg.env) == {"highway": 0.6, "roundabout": 0.2, "intersection": 0.2}


@pytest.mark.slow
def test_a_mixed_world_plays_each_scenario_as_its_own_world_does(mix_cfg):
    mixed = MixedWorld(mix_cfg.env)
    configs = scenario_configs(mix_cfg.env)
    N, H, L, P = scene_shape(mix_cfg.env)
    assert (L, P) == (24, 181)  # the roundabout's lanes, the junctions' 60 m back + 120 m ahead every 1 m
    seen = {}
    for seed in range(40):
        name = scenario_of(seed, mixed.probabilities)
        if name in seen:
            continue
        scene = mixed.reset(seed)
        assert mixed.scenario == name and mixed.current is mixed.worlds[name]
        own = World(configs[name], seed=seed)  # the scenario alone: its own crop, no padding
        for _ in range(7):
            mixed.step_frame()
            own.step_frame()
        scene, alone = mixed.scene(), own.scene()
        p = alone.lanes.shape[-2]
        assert scene.lanes.shape == (L, P, 2) and scene.agents.shape[-3:-1] == (N, H)
        assert torch.equal(scene.lanes[:, :p], alone.lanes) and not scene.lane_point_valid[:, p:].any()
        assert torch.equal(scene.agents, alone.agents) and torch.equal(scene.agent_route, alone.agent_route)
        assert mixed.cbv_routes == (name in junctions())
        seen[name] = scene
        if len(seen) == len(scenarios()):
            break
    assert set(seen) == set(scenarios())  # every scenario of conf/env, each drawn by some seed
    assert torch.stack(list(seen.values())).batch_size == (len(seen),)  # scenes of every scenario stack


@pytest.mark.parametrize("override, message", [
    ("env.mix.highway=-1", "env.mix.highway=-1 must be a number >= 0"),
    ("env.scenarios.merge.dt=0.05", "env.scenarios.merge.dt=0.05 differs from the mix's env.dt=0.1"),
    ("env.scenarios.roundabout.n_cbv=3", "the scenarios of a mix share it"),
])
def test_a_bad_mix_is_a_config_error_naming_the_key(override, message):
    with pytest.raises(ConfigError, match=message.replace(".", r"\.").replace("'", ".")):
        validate(compose(["env=mix", override]))


def test_a_weight_for_no_scenario_and_all_zero_weights_are_refused():
    cfg = compose(["env=mix", "++env.mix.carla=1.0"])
    with pytest.raises(ConfigError, match="env.mix.carla: no such scenario"):
        validate(cfg)
    zeros = [f"env.mix.{k}=0" for k in scenarios()]
    with pytest.raises(ConfigError, match="the weights sum to 0"):
        validate(compose(["env=mix", *zeros]))


@pytest.mark.slow
def test_the_logs_domain_draws_each_scenarios_road_and_names_a_missing_one():
    cfg = compose(["env=roundabout", "demos=human"])
    radii = {World(cfg.env, seed=s, domain=cfg.demos).env.config["roundabout_radius"] for s in range(12)}
    assert radii <= {16, 24, 28} and len(radii) > 1  # never the evaluation's 20
    world = World(compose(["env=intersection", "demos=human"]).env, seed=2, domain=cfg.demos)
    assert world.env.config["destination"] in ("o1", "o2", "o3")
    domain = {**cfg.demos, "road": {"highway": cfg.demos.road.highway}}
    with pytest.raises(ValueError, match="draws no road for the scenario 'roundabout'.*add road.roundabout"):
        World(cfg.env, domain=domain)


def test_evaluation_logs_name_the_scenario_and_the_tables_break_rows_down_by_it(tmp_path, mix_cfg):
    from forsim.evaluate import write_episode_metrics, write_metrics, write_scenario_metrics
    from forsim.metrics import compute_metrics
    from forsim.tables import make_tables

    # Four episodes: the CBV crashes in both roundabout episodes, in neither highway one.
    parts = []
    for episode, (scenario, crash) in enumerate([("highway", False), ("roundabout", True), ("highway", False),
                                                 ("roundabout", True)]):
        x = np.arange(40.0)
        log = pd.concat([track(0, "av", x - 20, episode=episode), track(1, "cbv", 2 * x, y=4.0, speed=20.0,
                                                                         episode=episode, crashed=crash)])
        log.insert(2, "scenario", scenario)
        parts.append(log)
    log = pd.concat(parts, ignore_index=True)
    run = tmp_path / "sweep" / "run0"
    (run / ".hydra").mkdir(parents=True)
    cfg = compose(["env=mix", "algo=il", "budget=tiny", "world=highway_env"])  # tables label torch runs mix@torch
    write_episode_metrics(run, log, cfg)
    by_scenario = write_scenario_metrics(run, log, cfg)
    write_metrics(run, log, cfg)
    assert list(by_scenario.scenario) == ["highway", "roundabout"] and set(by_scenario.env) == {"mix"}
    assert list(pd.read_csv(run / "episode_metrics.csv").scenario) == ["highway", "roundabout"] * 2
    expected = {s: compute_metrics(log[log.scenario == s], cfg.metrics) for s in ("highway", "roundabout")}
    assert expected["highway"]["CPK"] == 0.0 < expected["roundabout"]["CPK"]

    report = make_tables([tmp_path / "sweep"], figures=False, curves=False, tables=["I"])
    envs = [r.env for r in report.results]
    assert envs == ["mix", "mix/highway", "mix/roundabout"]
    tidy = pd.read_csv(tmp_path / "sweep" / "tables.csv").set_index(["env", "row", "metric"])
    for s in ("highway", "roundabout"):
        assert tidy.loc[(f"mix/{s}", "il", "CPK"), "mean"] == pytest.approx(expected[s]["CPK"])
        assert tidy.loc[(f"mix/{s}", "il", "CPK"), "episodes"] == 2  # that scenario's episodes only
    assert tidy.loc[("mix", "il", "CPK"), "episodes"] == 4
    report = make_tables([tmp_path / "sweep"], figures=False, curves=False, tables=["I"], by_scenario=False)
    assert [r.env for r in report.results] == ["mix"]


# --- routes -------------------------------------------------------------------------------------------


def test_route_lanes_are_the_lanes_highway_env_drives_the_vehicle_on():
    # The intersection's roads have one lane each: an IDM vehicle never changes lanes, so the lanes it
    # visits are exactly its route's.
    world = World(compose(["env=intersection"]).env, seed=5)
    planned = {world._id(v): [world._map.keys[j] for j in world.route_lanes(v)] for v in world.vehicles}
    visited = {vid: [tuple(world.vehicle(vid).lane_index)] for vid in planned}
    for _ in range(80):
        world.step_frame()
        for vid, lanes in visited.items():
            try:
                index = tuple(world.vehicle(vid).lane_index)
            except KeyError:  # left the map and removed
                continue
            if index != lanes[-1]:
                lanes.append(index)
    turned = 0
    for vid, lanes in visited.items():
        assert lanes == planned[vid][: len(lanes)], vid
        turned += len(lanes) > 1
    assert turned >= 3


def test_the_current_reference_line_follows_the_route_through_a_junction():
    cfg = compose(["env=intersection"])
    world = World(cfg.env, seed=5)
    for _ in range(40):  # vehicles reach their approach lanes' ends
        world.step_frame()
    scene = world.scene()
    n = int((scene.role >= 0).sum())
    feats = featurize(scene, torch.arange(n), cfg.model)
    without = scene.clone()
    without.agent_route = None  # no routes known: every line continues on the successor
    no_routes = featurize(without, torch.arange(n), cfg.model)
    checked = 0
    for a in range(n):
        route = scene.agent_route[a]
        current = int(feats["ref_index"][a, 0])
        if current < 0 or int(route[0]) != current or int(route[1]) < 0:
            continue
        nxt = int(route[1])
        if nxt == int(scene.lane_successor[current]):
            assert torch.equal(feats["refs"][a], no_routes["refs"][a])  # the successor: nothing changes
            continue
        # Ref 0's points past the current lane's end lie on the route's next lane, not on the successor.
        world_xy = _to_world(feats["refs"][a, 0, :, :2], feats["origin"][a])
        pv = feats["ref_point_valid"][a, 0]
        s, d, _ = scene.lane_coordinates(world_xy[pv])
        past = s[:, current] > float(scene.lane_length[current]) + 1.0
        on_next = past & (s[:, nxt] < float(scene.lane_length[nxt]))
        assert on_next.any()
        assert d[on_next, nxt].abs().max() < 0.05
        successor = int(scene.lane_successor[current])
        if successor >= 0:  # another way on: the line left it
            assert d[on_next, successor].abs().max() > 1.0
        checked += 1
    assert checked >= 1


def _to_world(xy: torch.Tensor, origin: torch.Tensor) -> torch.Tensor:
    """Points ``[Q, 2]`` in the frame at ``origin (x, y, yaw)`` -> world frame."""
    c, s = torch.cos(origin[2]), torch.sin(origin[2])
    return torch.stack([origin[0] + c * xy[:, 0] - s * xy[:, 1], origin[1] + s * xy[:, 0] + c * xy[:, 1]], -1)


def test_the_figures_find_a_scenarios_states_and_episodes(mix_cfg):
    from tensordict import TensorDict

    from forsim.demos import episode_seeds
    from forsim.viz import first_seed_of, scenario_logs

    p = weights_of(mix_cfg.env)
    seed = first_seed_of(mix_cfg, "intersection")
    earlier = [s for s in episode_seeds("eval", 0, 1000) if s < seed]
    assert scenario_of(seed, p) == "intersection" and all(scenario_of(s, p) != "intersection" for s in earlier)
    logs = TensorDict(seed=torch.arange(40), batch_size=[40])
    kept = scenario_logs(logs, mix_cfg, "roundabout")["seed"].tolist()
    assert kept == [s for s in range(40) if scenario_of(s, p) == "roundabout"] and kept
    with pytest.raises(ValueError, match="not drawn by env=mix"):
        scenario_logs(logs, compose(["env=mix", "env.mix.roundabout=0"]), "roundabout")
    with pytest.raises(ValueError, match="env=highway has no other scenario"):
        first_seed_of(compose(["env=highway"]), "roundabout")


def test_a_vehicle_handed_back_after_leaving_its_route_plans_it_again(caplog):
    # The roundabout's vehicles drive highway-env routes to an exit; one driven elsewhere (here: held
    # still, then steered hard) plans its route again from its own lane once IDM takes it back.
    world = World(compose(["env=roundabout"]).env, seed=1)
    v = next(u for u in world.vehicles if u is not world.av and u.route)
    destination = v.route[-1][1]
    vid = world._id(v)
    for _ in range(25):
        world.step_frame({vid: (0.5, 0.25)})
    with caplog.at_level("WARNING", logger="highway_env"):
        world.step_frame()
        assert tuple(v.route[0]) == tuple(v.lane_index) and v.route[-1][1] in (destination, v.lane_index[1])
        for _ in range(40):
            world.step_frame()
    assert not [r for r in caplog.records if "does not start after" in r.getMessage()]
