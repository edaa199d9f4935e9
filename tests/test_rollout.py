"""Forward simulation: every centre / other-agent paradigm on hand-made inputs with known answers,
collisions, off-road, the reward on the rollout, and batched results against the per-branch loop."""

from __future__ import annotations

import copy
import dataclasses
import math

import pytest
import torch
from omegaconf import open_dict
from tensordict import TensorDict
from torch import nn

from forsim.config import compose
from forsim.features import featurize, to_agent, to_world
from forsim.models.planner import Planner
from forsim.models.predictor import Predictor
from forsim.reward import DenseRewardModel, dense_terms
from forsim.rollout.center import (
    Aligned,
    CenterParadigm,
    MaxLikelihood,
    ModeConsistent,
    PerfectTracking,
    TrajectoryTracking,
)
from forsim.rollout.forward import ForwardSimulator, per_branch_rollout
from forsim.rollout.others import (
    ConstantAction,
    OthersParadigm,
    SinglePrediction,
    StepwisePrediction,
    follow_points,
)
from forsim.scene import MAP_FIELDS, MAX_BRANCHES, ROLE_AV, ROLE_BACKGROUND, ROLE_CBV, Scene, straight_lanes
from forsim.scene import AgentFeature as AF
from forsim.sim import PIDController, agent_state, bicycle_rollout, pid_track

from .conftest import varied_heads

DT, H, T = 0.1, 10, 40
WIDTH = 4.0


@pytest.fixture(scope="module")
def cfg():
    return compose(["model=small"])


def road_scene(agents, n_lanes: int = 3, x0: float = -100.0, length: float = 800.0, spacing: float = 5.0) -> Scene:
    """A straight eastbound road, lanes at y = 0, 4, 8 ...; ``agents``: rows (x, y, yaw, speed, acc,
    steer), agent 0 the AV, agent 1 the centre (CBV); histories at constant velocity."""
    N = len(agents)
    a = torch.tensor(agents, dtype=torch.float32)
    back = (torch.arange(H) - (H - 1)) * DT  # [H] <= 0
    hist = torch.zeros(N, H, len(AF))
    hist[..., AF.X] = a[:, None, 0] + (a[:, 3] * torch.cos(a[:, 2]))[:, None] * back
    hist[..., AF.Y] = a[:, None, 1] + (a[:, 3] * torch.sin(a[:, 2]))[:, None] * back
    hist[..., AF.YAW] = a[:, None, 2]
    hist[..., AF.SPEED] = a[:, None, 3]
    hist[..., AF.LENGTH], hist[..., AF.WIDTH] = 5.0, 2.0
    hist[..., AF.ACC] = a[:, None, 4]
    hist[..., AF.STEER] = a[:, None, 5]
    P = int(length / spacing) + 1
    xs = x0 + torch.arange(P) * spacing
    lanes = torch.stack([torch.stack([xs, torch.full_like(xs, i * WIDTH)], -1) for i in range(n_lanes)])
    idx = torch.arange(n_lanes)
    role = torch.full((N,), ROLE_BACKGROUND)
    role[0], role[1] = ROLE_AV, ROLE_CBV
    return Scene(
        agents=hist, agent_valid=torch.ones(N, H, dtype=torch.bool), role=role,
        cbv_slot=torch.where(torch.arange(N) == 1, 0, -1), agent_id=torch.arange(N), lanes=lanes,
        lane_point_valid=torch.ones(n_lanes, P, dtype=torch.bool), lane_valid=torch.ones(n_lanes, dtype=torch.bool),
        lane_width=torch.full((n_lanes,), WIDTH), lane_speed_limit=torch.full((n_lanes,), 30.0),
        lane_left=torch.where(idx > 0, idx - 1, -1), lane_right=torch.where(idx < n_lanes - 1, idx + 1, -1),
        lane_successor=torch.full((n_lanes,), -1), lane_branches=torch.full((n_lanes, MAX_BRANCHES), -1),
        lane_s0=torch.zeros(n_lanes), lane_length=torch.full((n_lanes,), length), time=torch.tensor(0.0), batch_size=[],
    )


# AV far behind, the centre on lane 0 at 10 m/s, a background car on lane 2 far ahead: nobody collides.
QUIET = [(-80.0, 4.0, 0.0, 10.0, 0.0, 0.0), (0.0, 0.0, 0.0, 10.0, 0.0, 0.0), (150.0, 8.0, 0.0, 12.0, 0.5, 0.01)]


def straight_candidates(x: float, y: float, speeds, lanes_y, tau: float = 1.0) -> torch.Tensor:
    """``[G, T, 6]`` world-frame candidates from (x, y): mode m at speed ``speeds[m]`` converging to the
    lane at ``lanes_y[m]`` (exponentially, time constant ``tau``)."""
    t = (torch.arange(T) + 1) * DT
    v, ly = torch.tensor(speeds)[:, None], torch.tensor(lanes_y)[:, None]
    decay = torch.exp(-t / tau)
    px, py = x + v * t, ly + (y - ly) * decay
    vx, vy = v.expand(-1, T), -(y - ly) / tau * decay
    yaw = torch.atan2(vy, vx)
    return torch.stack([px, py, torch.cos(yaw), torch.sin(yaw), vx, vy], -1)


MODE_Y = [0.0, 0.0, 4.0, 4.0, 8.0, 8.0]  # G = 3 reference lines x 2 speeds
MODE_V = [8.0, 12.0, 8.0, 12.0, 8.0, 12.0]


class ScriptedPlanner(nn.Module):
    """The real Planner's output format with known answers: mode m drives at ``MODE_V[m]`` towards the
    lane at ``MODE_Y[m]`` from the featurized centre's pose (world anchored). From call
    ``permute_from`` on, the modes come out in the order ``perm``; the logits favour index
    ``favour(call)``."""

    def __init__(self, favour=lambda call: 4, perm=(1, 0, 2, 3, 4, 5), permute_from: int = 2):
        super().__init__()
        self.favour, self.perm, self.permute_from, self.calls = favour, list(perm), permute_from, 0

    def forward(self, f: TensorDict, reduce=None) -> TensorDict:
        self.calls += 1
        origin = f["origin"]
        A = origin.shape[0]
        world = torch.stack([straight_candidates(float(o[0]), float(o[1]), MODE_V, MODE_Y) for o in origin])
        if self.calls >= self.permute_from:
            world = world[:, self.perm]
        logits = torch.zeros(A, 6)
        logits[:, self.favour(self.calls)] = 1.0
        local = to_agent(world, origin[:, None, :2], origin[:, None, 2])
        out = TensorDict(trajectories=local.view(A, 3, 2, T, 6), logits=logits.view(A, 3, 2),
                         valid=torch.ones(A, 3, 2, dtype=torch.bool), batch_size=[A])
        return out if reduce is None else reduce(f, out)


class Counting(nn.Module):
    """Counts the calls of a wrapped (real) network."""

    def __init__(self, inner: nn.Module):
        super().__init__()
        self.inner, self.calls = inner, 0

    def forward(self, f, **kwargs):
        self.calls += 1
        return self.inner(f, **kwargs)


def make_sim(cfg, center, others, planner=None, predictor=None, reward=None):
    return ForwardSimulator(center, others, planner, predictor, reward or DenseRewardModel(), cfg.model, dt=DT,
                            horizon_s=T * DT)


def batch(*scenes: Scene) -> Scene:
    return torch.stack(list(scenes))


def quiet_inputs(B: int = 2):
    scene = batch(*[road_scene(QUIET)] * B)
    center = torch.ones(B, dtype=torch.long)
    cand = straight_candidates(0.0, 0.0, MODE_V, MODE_Y).expand(B, -1, -1, -1).clone()
    return scene, center, cand, torch.ones(B, 6, dtype=torch.bool)


# --- centre paradigms ---------------------------------------------------------------------------------


def test_perfect_tracking_reproduces_the_candidate_points(cfg):
    scene, center, cand, valid = quiet_inputs()
    out = make_sim(cfg, PerfectTracking(), ConstantAction())(scene, center, cand, valid)
    s = out["center_states"]
    torch.testing.assert_close(s[..., AF.X], cand[..., 0])
    torch.testing.assert_close(s[..., AF.Y], cand[..., 1])
    torch.testing.assert_close(s[..., AF.YAW], torch.atan2(cand[..., 3], cand[..., 2]))
    torch.testing.assert_close(s[..., AF.SPEED], torch.hypot(cand[..., 4], cand[..., 5]))
    assert not out["collision"].any() and not out["offroad"].any()
    assert (out["chosen"] == torch.arange(6)[:, None]).all()


def test_trajectory_tracking_calls_the_planner_only_at_t0_and_is_pid_tracking(cfg):
    torch.manual_seed(0)
    planner = Counting(Planner.from_cfg(cfg.model))
    scene, center, _, _ = quiet_inputs()
    sim = make_sim(cfg, TrajectoryTracking(), ConstantAction(), planner=planner)
    cand, _, valid = sim.plan(scene, center)
    out = sim(scene, center, cand, valid)
    assert planner.calls == 1 and sim.stats["planner_calls"] == 0
    start = agent_state(scene.current[:, 1])[:, None].expand(-1, cand.shape[1], -1)
    states, _, _, _ = pid_track(PIDController(), start, cand, T, dt=DT)
    live = ~out["collision"].any(-1)
    assert live.any()
    torch.testing.assert_close(out["center_states"][..., :4][live], states[live])
    assert (out["chosen"] == torch.arange(cand.shape[1])[:, None]).all()


@pytest.mark.parametrize("paradigm", [MaxLikelihood(), ModeConsistent(), Aligned()])
def test_replanning_paradigms_select_as_defined(cfg, paradigm):
    """Modes permuted from the second virtual re-plan on, logits favouring index 4: max_likelihood
    takes 4, mode_consistent keeps its t=0 index (now another mode), aligned follows its mode to its
    new index; for branch 0 the three answers all differ."""
    planner = ScriptedPlanner()
    scene, center, cand, valid = quiet_inputs()
    sim = make_sim(cfg, paradigm, ConstantAction(), planner=planner)
    out = sim(scene, center, cand, valid)
    R = sim.n_replans
    assert planner.calls == R - 1 == sim.stats["planner_calls"]
    g = torch.arange(6)
    expected = {
        MaxLikelihood: [g] + [torch.full((6,), 4)] * (R - 1),
        ModeConsistent: [g] * R,
        Aligned: [g, g] + [torch.tensor([1, 0, 2, 3, 4, 5])] * (R - 2),  # inverse of perm = perm
    }[type(paradigm)]
    assert torch.equal(out["chosen"], torch.stack(expected, -1).expand(2, -1, -1))
    assert not out["collision"].any()


def test_max_likelihood_follows_the_argmax_at_every_virtual_step(cfg):
    planner = ScriptedPlanner(favour=lambda call: call % 6, permute_from=10**6)
    scene, center, cand, valid = quiet_inputs()
    out = make_sim(cfg, MaxLikelihood(), ConstantAction(), planner=planner)(scene, center, cand, valid)
    expected = torch.tensor([r % 6 for r in range(1, 8)])
    assert (out["chosen"][..., 1:] == expected).all()


def test_replanned_plans_are_pid_tracked_from_the_replan_frame(cfg):
    """The centre loop against pid_track: each virtual step tracks the plan made at its start, point
    index counted from that frame, the PID windows carried over from the previous plan."""
    planner = ScriptedPlanner(favour=lambda call: [3, 0, 5, 1, 2, 4, 3][call - 1], permute_from=10**6)
    scene, center, cand, valid = quiet_inputs(1)
    sim = make_sim(cfg, MaxLikelihood(), ConstantAction(), planner=planner)
    out = sim(scene, center, cand, valid)
    g, P = 2, sim.period
    state, ctrl, parts = agent_state(scene.current[0, 1]), None, []
    for r in range(sim.n_replans):
        if r == 0:
            plan = cand[0, g]
        else:
            plan = straight_candidates(float(state[0]), float(state[1]), MODE_V, MODE_Y)[planner.favour(r)]
        states, _, _, ctrl = pid_track(PIDController(), state, plan, P, dt=DT, ctrl=ctrl)
        parts.append(states)
        state = states[-1]
    torch.testing.assert_close(out["center_states"][0, g, :, :4], torch.cat(parts), atol=1e-3, rtol=0)


def test_aligned_picks_the_least_time_aligned_ade(cfg):
    """With a real (untrained) planner, each virtual re-plan's choice is the argmin of the aligned ADE
    of that re-plan's candidates, recomputed here from the branch's own virtual state."""
    torch.manual_seed(1)
    planner = Planner.from_cfg(cfg.model)
    scene, center, _, _ = quiet_inputs(1)
    sim = make_sim(cfg, Aligned(), ConstantAction(), planner=planner)
    cand, _, valid = sim.plan(scene, center)
    out = sim(scene, center, cand, valid)
    f, r = 5, 1
    states = torch.cat([scene.agents[:, None].expand(-1, 12, -1, -1, -1), out["agents"]], dim=-2)
    vs = Scene(agents=states[..., f:f + H, :], agent_valid=scene.agent_valid[:, None], role=scene.role[:, None],
               cbv_slot=scene.cbv_slot[:, None], agent_id=scene.agent_id[:, None],
               **{k: getattr(scene, k)[:, None] for k in MAP_FIELDS},
               time=scene.time[:, None], batch_size=[])
    with torch.inference_mode():
        feats = featurize(vs, torch.ones(1, 12, dtype=torch.long), cfg.model)
        res = planner(feats)
    origin = feats["origin"][..., None, :]
    new = to_world(res["trajectories"].flatten(-4, -3), origin[..., :2], origin[..., 2])
    ade = (new[..., :T - f, :2] - cand[:, :, None, f:, :2]).norm(dim=-1).mean(-1)
    ade = torch.where(res["valid"].flatten(-2), ade, torch.inf)
    live = valid & ~out["collision"][..., :f].any(-1)
    assert live.sum() >= 4
    assert torch.equal(out["chosen"][..., r][live], ade.argmin(-1)[live])


# --- paradigm bases ------------------------------------------------------------------------------------


def test_paradigm_bases_are_abstract_and_check_what_a_paradigm_declares():
    with pytest.raises(TypeError, match="abstract"):
        CenterParadigm()
    with pytest.raises(TypeError, match="abstract"):
        OthersParadigm()

    class NoPhysics(CenterParadigm):
        replans = False

    with pytest.raises(TypeError, match="physics"):
        NoPhysics()
    with pytest.raises(TypeError, match="must define select"):
        class NoSelect(CenterParadigm):
            replans, physics = True, True
    with pytest.raises(TypeError, match="must use the predictor"):
        class RepredictsWithoutPredictor(OthersParadigm):
            uses_predictor, repredicts = False, True


class LeastLikely(CenterParadigm):
    """A new centre paradigm: re-plan, follow the valid candidate of lowest score."""

    replans, physics = True, True

    def select(self, logits, valid, candidates, reference, reference_index, elapsed):
        return torch.where(valid, logits, torch.inf).argmin(-1)


class PredictOnce(OthersParadigm):
    """A new other-agent paradigm (single's declarations under another name)."""

    uses_predictor, repredicts = True, False


def test_a_new_center_paradigm_is_one_small_subclass(cfg):
    """Logits favouring index 0 (all others tie): least_likely takes index 1 at every re-plan, the
    same branches as max_likelihood favouring index 1."""
    from hydra.utils import instantiate

    paradigm = instantiate({"_target_": f"{__name__}.LeastLikely", "name": "least_likely", "replan_period": 0.5})
    scene, center, cand, valid = quiet_inputs()
    planner = ScriptedPlanner(favour=lambda call: 0)
    out = make_sim(cfg, paradigm, ConstantAction(), planner=planner)(scene, center, cand, valid)
    assert planner.calls == 7 and (out["chosen"][..., 1:] == 1).all()
    same = make_sim(cfg, MaxLikelihood(), ConstantAction(), planner=ScriptedPlanner(favour=lambda call: 1))
    expected = same(scene, center, cand, valid)
    for key in out.keys():
        assert torch.equal(out[key], expected[key]), key


def test_a_new_others_paradigm_is_one_small_subclass(cfg):
    torch.manual_seed(2)
    predictor = Counting(Predictor.from_cfg(cfg.model))
    scene, center, cand, valid = quiet_inputs()
    out = make_sim(cfg, PerfectTracking(), PredictOnce(), predictor=predictor)(scene, center, cand, valid)
    assert predictor.calls == 1
    expected = make_sim(cfg, PerfectTracking(), SinglePrediction(), predictor=predictor)(scene, center, cand, valid)
    for key in out.keys():
        assert torch.equal(out[key], expected[key]), key


# --- other agents ---------------------------------------------------------------------------------------


def test_constant_action_equals_the_bicycle_under_held_control(cfg):
    scene, center, cand, valid = quiet_inputs()
    out = make_sim(cfg, PerfectTracking(), ConstantAction())(scene, center, cand, valid)
    now = scene.current  # [B, N, F]
    expected = bicycle_rollout(agent_state(now), now[..., AF.ACC, None].expand(-1, -1, T),
                               now[..., AF.STEER, None].expand(-1, -1, T), DT)  # [B, N, T, 4]
    for n in (0, 2):
        torch.testing.assert_close(out["agents"][:, :, n, :, :4], expected[:, None, n].expand(-1, 6, -1, -1))
    assert out["agent_valid"][0, 0].tolist() == [True, False, True]
    assert (out["fallback"] == 0).all()


def test_rifts_constant_action_holds_throttle_or_a_full_brake(cfg):
    """RIFT's constant action in highway-env's terms: an IDM acceleration a holds 0.563 x clip(a / 3, 0, 1), a
    full brake (a <= -5) holds -4.95 m/s^2, a partial brake holds nothing (constant speed); the steering is held."""
    agents = [(-80.0, 4.0, 0.0, 20.0, 1.5, 0.0), (0.0, 0.0, 0.0, 20.0, 0.0, 0.0),
              (60.0, 8.0, 0.0, 25.0, -2.0, 0.0), (120.0, 8.0, 0.0, 25.0, -6.0, 0.0), (200.0, 4.0, 0.0, 20.0, 4.0, 0.0)]
    scene = torch.stack([road_scene(agents)])
    cand = straight_candidates(0.0, 0.0, [20.0], [0.0])[None]
    one = torch.ones(1, 1, dtype=torch.bool)
    index = torch.zeros(1, 1, dtype=torch.long)
    out = make_sim(cfg, PerfectTracking(), ConstantAction(held="rift")).rollout(scene, torch.ones(1, dtype=torch.long),
                                                                                cand, index, one)
    held = {0: 0.5633837 * 0.5, 2: 0.0, 3: -4.952399, 4: 0.5633837}  # a = 1.5, -2, -6, 4 (throttle clipped at 1)
    k = torch.arange(1, T + 1, dtype=torch.float32)
    for n, acc in held.items():
        v0, x0 = agents[n][3], agents[n][0]
        speed = (v0 + acc * k * DT).clamp(min=0.0)  # frame k after k steps of explicit Euler
        x = x0 + DT * torch.cumsum(torch.cat([torch.tensor([v0]), speed[:-1]]), 0)
        torch.testing.assert_close(out["agents"][0, 0, n, :, AF.SPEED], speed, atol=1e-4, rtol=0)
        torch.testing.assert_close(out["agents"][0, 0, n, :, AF.X], x, atol=1e-3, rtol=0)
    today = make_sim(cfg, PerfectTracking(), ConstantAction(held="acceleration")).rollout(
        scene, torch.ones(1, dtype=torch.long), cand, index, one)
    torch.testing.assert_close(today["agents"][0, 0, 2, :, AF.SPEED], 25.0 - 2.0 * k * DT, atol=1e-4, rtol=0)
    with pytest.raises(ValueError, match="others.held='sometimes'"):
        ConstantAction(held="sometimes")


def _prediction(cfg, predictor, scene, center):
    """The predictor at ``scene`` (world frame, per scene agent) and which agents it covers."""
    with torch.inference_mode():
        feats = featurize(scene, center, cfg.model)
        res = predictor(feats)
    origin = feats["origin"][..., None, :]
    return to_world(res["trajectories"], origin[..., :2], origin[..., 2]), feats["neighbor_index"], res["valid"]


@pytest.mark.parametrize("others", [SinglePrediction(), StepwisePrediction()])
def test_single_predicts_once_and_stepwise_once_per_virtual_step(cfg, others):
    torch.manual_seed(2)
    predictor = Counting(varied_heads(Predictor.from_cfg(cfg.model)))
    scene, center, cand, valid = quiet_inputs()
    sim = make_sim(cfg, PerfectTracking(), others, predictor=predictor)
    out = sim(scene, center, cand, valid)
    R, P = sim.n_replans, sim.period
    assert predictor.calls == (R if others.repredicts else 1) == sim.stats["predictor_calls"]
    # Until the first re-plan every agent follows the t=0 prediction (made once, shared by the branches);
    # single keeps following it for the whole horizon.
    pred, index, ok = _prediction(cfg, predictor.inner, scene, center)
    found = [(k, n) for k, n in enumerate(index[0].tolist()) if n >= 0]
    assert sorted(n for _, n in found) == [0, 2] and ok[0, [k for k, _ in found]].all()
    upto = P if others.repredicts else T
    for k, n in found:
        torch.testing.assert_close(out["agents"][:, :, n, :upto, :2], pred[:, None, k, :upto, :2].expand(-1, 6, -1, -1))
    if others.repredicts:
        # The re-prediction at frame P from branch 3's own virtual state drives its next frames.
        b, g = 0, 3
        hist = torch.cat([scene.agents[b], out["agents"][b, g]], dim=-2)[:, P:P + H]
        virtual = Scene(**{**{k.name: getattr(scene[b], k.name) for k in dataclasses.fields(Scene)},
                           "agents": hist}, batch_size=[])
        pred2, index2, _ = _prediction(cfg, predictor.inner, virtual, torch.tensor(1))
        for k, n in [(k, n) for k, n in enumerate(index2.tolist()) if n >= 0]:
            torch.testing.assert_close(out["agents"][b, g, n, P:2 * P, :2], pred2[k, :P, :2])
        assert not torch.allclose(out["agents"][b, g, 0, P:2 * P, :2], pred[b, 0, P:2 * P, :2])
    assert (out["fallback"] == 0).all()


def test_agents_beyond_the_predictor_neighbours_fall_back_to_constant_action(cfg):
    torch.manual_seed(3)
    model = cfg.model.copy()
    model.n_neighbors = 1
    predictor = Predictor.from_cfg(model)
    scene = batch(road_scene(QUIET))
    sim = ForwardSimulator(PerfectTracking(), StepwisePrediction(), None, predictor, DenseRewardModel(), model)
    cand = straight_candidates(0.0, 0.0, MODE_V, MODE_Y)[None]
    out = sim(scene, torch.ones(1, dtype=torch.long), cand, torch.ones(1, 6, dtype=torch.bool))
    assert (out["fallback"] == 1).all()  # 2 other agents, K = 1
    now = scene.current[0, 2]  # the far car (not the nearest neighbour): held control
    expected = bicycle_rollout(agent_state(now), now[AF.ACC].expand(T), now[AF.STEER].expand(T), DT)
    torch.testing.assert_close(out["agents"][0, 0, 2, :, :4], expected)


def test_follow_points_recovers_the_bicycle_controls():
    state = torch.tensor([[0.0, 0.0, 0.1, 12.0, 5.0, 2.0, 0.0, 0.0]])
    nxt = bicycle_rollout(agent_state(state), torch.tensor([[1.5]]), torch.tensor([[0.05]]), DT)[:, 0]
    yaw, v = nxt[..., 2], nxt[..., 3]
    points = torch.stack([nxt[..., 0], nxt[..., 1], torch.cos(yaw), torch.sin(yaw), v * torch.cos(yaw),
                          v * torch.sin(yaw)], -1)
    out = follow_points(state, points, DT)
    torch.testing.assert_close(out[0, AF.ACC], torch.tensor(1.5), atol=1e-4, rtol=0)
    torch.testing.assert_close(out[0, AF.STEER], torch.tensor(0.05), atol=1e-4, rtol=0)


# --- collision, off-road, reward ------------------------------------------------------------------------


def test_driving_into_a_stopped_vehicle_flags_the_collision_frame_and_freezes(cfg):
    # Centre at 10 m/s on lane 0; a stopped car 30.3 m ahead: the boxes (5 m long) first touch when the
    # centre reaches x = 25.3, i.e. at frame 26 (x = 26.0); frame 25 (x = 25.0) is still clear.
    stopped = [(-80.0, 4.0, 0.0, 10.0, 0.0, 0.0), (0.0, 0.0, 0.0, 10.0, 0.0, 0.0), (30.3, 0.0, 0.0, 0.0, 0.0, 0.0)]
    scene = batch(road_scene(stopped))
    cand = straight_candidates(0.0, 0.0, [10.0], [0.0])[None]
    reward = DenseRewardModel()
    sim = make_sim(cfg, PerfectTracking(), ConstantAction())
    out = sim(scene, torch.ones(1, dtype=torch.long), cand, torch.ones(1, 1, dtype=torch.bool))
    hit = out["collision"][0, 0]
    assert not hit[:25].any() and hit[25]
    x = out["center_states"][0, 0, :, AF.X]
    assert x[25] == pytest.approx(26.0) and (x[26:] == x[25]).all()  # frozen where it collided
    r = out["reward"][0, 0]
    assert float(r[25]) == pytest.approx(float(r[24]) - 20.0 - 10.0, abs=1e-4)  # the collision term
    discount = reward.gamma ** torch.arange(26)
    assert float(out["returns"][0, 0]) == pytest.approx(float((r[:26] * discount).sum()), rel=1e-6)


def test_driving_off_the_road_flags_offroad_from_the_right_frame(cfg):
    # One lane 4 m wide; the candidate drifts left at 1.5 m/s: |y| = 0.15 k <= 2 up to frame 13.
    scene = batch(road_scene([(-80.0, 0.0, 0.0, 10.0, 0.0, 0.0), (0.0, 0.0, 0.0, 10.0, 0.0, 0.0)], n_lanes=1))
    t = (torch.arange(T) + 1) * DT
    yaw = torch.atan2(torch.tensor(1.5), torch.tensor(10.0))
    cand = torch.stack([10.0 * t, 1.5 * t, torch.cos(yaw).expand(T), torch.sin(yaw).expand(T),
                        torch.full((T,), 10.0), torch.full((T,), 1.5)], -1)[None, None]
    out = make_sim(cfg, PerfectTracking(), ConstantAction())(scene, torch.ones(1, dtype=torch.long), cand,
                                                             torch.ones(1, 1, dtype=torch.bool))
    off = out["offroad"][0, 0]
    assert not off[:13].any() and off[13:].all()
    s = out["center_states"]
    assert torch.equal(off, ~scene.on_road(s[..., :2].reshape(1, -1, 2), s[..., AF.YAW].reshape(1, -1))[0])


def test_reward_on_a_lane_centred_rollout_matches_a_hand_computation(cfg):
    scene, center, cand, valid = quiet_inputs(1)
    cand = straight_candidates(0.0, 0.0, [10.0], [0.0])[None]  # lane 0 at the current 10 m/s
    reward = DenseRewardModel()
    out = make_sim(cfg, PerfectTracking(), ConstantAction())(scene, center, cand, valid[:, :1])
    f = torch.tensor
    per_step = sum(dense_terms(f(10.0), f(0.0), f(0.0), f(0.0), f(0.0), f(30.0), f(False), f(False)).values())
    torch.testing.assert_close(out["reward"], per_step.expand(1, 1, T), atol=1e-4, rtol=0)
    expected = per_step * sum(reward.gamma**k for k in range(T))
    assert float(out["returns"]) == pytest.approx(float(expected), rel=1e-5)


def test_advantages_are_group_relative_over_valid_candidates(cfg):
    scene, center, cand, valid = quiet_inputs()
    valid = valid.clone()
    valid[1, 4:] = False
    center = center.clone()
    out = make_sim(cfg, PerfectTracking(), ConstantAction())(scene, center, cand, valid)
    adv = out["advantages"]
    for b in range(2):
        a = adv[b][valid[b]]
        assert abs(float(a.mean())) < 1e-5 and float(a.std(correction=0)) == pytest.approx(1.0, abs=1e-3)
    assert (adv[1, 4:] == 0).all()
    none = make_sim(cfg, PerfectTracking(), ConstantAction())(scene, torch.tensor([1, -1]), cand, valid)
    assert not none["valid"][1].any() and (none["advantages"][1] == 0).all()
    # Any batch dims: [2, 1] states (e.g. steps x CBV slots) give the same as the flat [2].
    nested = make_sim(cfg, PerfectTracking(), ConstantAction())(
        scene.unsqueeze(1), center[:, None], cand[:, None], valid[:, None])
    assert nested.batch_size == (2, 1, 6)
    torch.testing.assert_close(nested["returns"][:, 0], out["returns"])


# --- batching -------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def real_states(cfg):
    from forsim.envs.world import World

    world = World(cfg.env, seed=3)
    scenes = []
    for _ in range(2):
        for _ in range(3 * world.frames_per_decision):
            world.step_frame()
        scenes.append(world.scene())
    return torch.stack(scenes), torch.ones(2, dtype=torch.long)


@pytest.mark.parametrize(("center", "others"), [(Aligned(), StepwisePrediction()),
                                                (ModeConsistent(), SinglePrediction()),
                                                (TrajectoryTracking(), ConstantAction())])
def test_batched_results_equal_per_branch_results(cfg, real_states, center, others):
    """Float64 so that the check is about the algorithm: in float32 the networks' batch-size-dependent
    rounding (~1e-7) is amplified by the closed loop to ~1e-3 m over 4 s."""
    torch.manual_seed(4)
    planner, predictor = Planner.from_cfg(cfg.model).double(), Predictor.from_cfg(cfg.model).double()
    scene, centre = real_states
    scene = scene.apply(lambda x: x.double() if x.is_floating_point() else x)
    # 2 s, 2 states x 3 branches keep the loop short (4 virtual steps)
    sim = ForwardSimulator(center, others, planner, predictor, DenseRewardModel(), cfg.model, horizon_s=2.0)
    cand, _, valid = sim.plan(scene, centre)
    cand, valid = cand[:, :3], valid[:, :3]
    batched = sim(scene, centre, cand, valid)
    stats = dict(sim.stats)
    loop = per_branch_rollout(sim, scene, centre, cand, valid)
    for key in batched.keys():
        a, b = batched[key], loop[key]
        if a.dtype.is_floating_point:
            torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-6)
        else:
            assert torch.equal(a, b), key
    assert stats["planner_calls"] <= sim.n_replans - 1 and stats["predictor_calls"] <= sim.n_replans
    # Off-road uses the lane-simplified map: the same answers as the Scene's on_road.
    s = batched["center_states"]
    on = scene.on_road(s[..., :2].reshape(2, -1, 2), s[..., AF.YAW].reshape(2, -1)).reshape(s.shape[:3])
    assert torch.equal(batched["offroad"], ~on)


def test_straight_lanes_keep_the_lane_geometry(real_states):
    scene, _ = real_states
    simple = straight_lanes(scene)
    assert simple.lanes.shape[-2] == 2  # highway-v0's lanes are straight
    xy = scene.agents[:, :, -1, :2] + torch.randn(2, scene.agents.shape[1], 2)
    yaw = scene.agents[:, :, -1, AF.YAW]
    (i, s, d, h), (i2, s2, d2, h2) = scene.closest_lane_coordinates(xy, yaw), simple.closest_lane_coordinates(xy, yaw)
    assert torch.equal(i, i2)
    torch.testing.assert_close(s, s2, atol=1e-2, rtol=0)
    torch.testing.assert_close(d, d2, atol=1e-3, rtol=0)
    torch.testing.assert_close(h, h2, atol=1e-5, rtol=0)
    assert torch.equal(scene.on_road(xy, yaw), simple.on_road(xy, yaw))


def test_from_cfg_builds_every_paradigm_pair(cfg):
    from hydra.utils import get_class, instantiate

    from forsim.config import group_choices

    # every pair of the config groups (a new paradigm is built here without editing a list)
    assert {"perfect_tracking", "trajectory_tracking", "max_likelihood", "mode_consistent",
            "aligned"} <= set(group_choices("rollout"))
    assert {"constant_action", "single", "stepwise"} <= set(group_choices("others"))
    others_nodes = {o: compose([f"others={o}"]).others for o in group_choices("others")}
    for rollout in group_choices("rollout"):
        composed = compose([f"rollout={rollout}"])  # each choice composed once; the pairs are merged from them
        for others, node in others_nodes.items():
            c = copy.deepcopy(composed)
            with open_dict(c):
                c.others = node
            cls = get_class(c.rollout._target_)
            sim = ForwardSimulator.from_cfg(c, nn.Identity(), nn.Identity())
            assert type(sim.center) is cls and type(sim.others) is get_class(c.others._target_)
            assert sim.center.name == rollout and sim.others.name == others
            # the name is the config's: no class repeats its YAML's name
            assert not hasattr(cls, "name") and not hasattr(type(sim.others), "name")
            assert (sim.frames, sim.period, sim.n_replans) == (40, 5, 8)
            assert instantiate(c.reward).gamma == sim.reward.gamma
    with pytest.raises(ValueError, match="replan_period"):
        make_sim(cfg, Aligned(replan_period=0.33), ConstantAction(), planner=nn.Identity())
    assert math.isclose(Aligned().replan_period, 0.5)


def test_rifts_lane_terms_score_a_lane_change_against_its_own_reference_line(cfg):
    """reward.lane_terms=reference (RIFT's get_ref_line_info): a candidate of reference line r is measured against
    line r, whatever lane is closest; the centre on the middle lane (y = 4) has lines (4, 0, 8) for r = 0, 1, 2."""
    from forsim.rollout.forward import reference_lane_offsets

    agents = [(-80.0, 0.0, 0.0, 20.0, 0.0, 0.0), (0.0, 4.0, 0.0, 20.0, 0.0, 0.0)]
    scene = torch.stack([road_scene(agents)])
    center = torch.ones(1, dtype=torch.long)
    features = featurize(straight_lanes(scene), center, cfg.model)
    n_lon = int(cfg.model.n_lon)
    change = straight_candidates(0.0, 4.0, [20.0], [8.0])  # [1, T, 6]: from y = 4 to the lane at y = 8
    candidates = torch.cat([change, change])[None]  # [1, 2, T, 6]
    index = torch.tensor([[2 * n_lon, 1 * n_lon]])  # the first of line 2 (y = 8), the second of line 1 (y = 0)
    d, theta = reference_lane_offsets(features, candidates, index, n_lon)
    y, yaw = change[0, :, 1], torch.atan2(change[0, :, 3], change[0, :, 2])
    # highway-env's sign: d > 0 left of the lane's direction (+x), i.e. at larger y
    torch.testing.assert_close(d[0, 0], y - 8.0, atol=1e-4, rtol=0)
    torch.testing.assert_close(d[0, 1], y - 0.0, atol=1e-4, rtol=0)
    torch.testing.assert_close(theta[0, 0], yaw, atol=1e-5, rtol=0)
    # the closest lane (lane_terms=closest) would charge the first point 0.38 m (from y = 4), the change 3.6 m
    assert float(y[0] - 4.0) < 0.5 and float(d[0, 0, 0].abs()) > 3.5
