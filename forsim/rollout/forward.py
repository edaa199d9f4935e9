"""Batched stepwise forward simulation (paper Sec. III-B/C, Algorithm 2): every candidate of every real
state unrolled in its own virtual world, all B x G branches at once, then scored.

    sim = ForwardSimulator.from_cfg(cfg, planner, predictor)
    candidates, logits, valid = sim.plan(scene, center)        # the old policy at t=0 (or the collector's,
    out = sim(scene, center, candidates, valid)                 # via world_candidates); TensorDict [*S, G]
    out["returns"], out["advantages"]                           # [*S, G]

A collector hook is a thin wrapper: the batch's scenes ``[S]`` expanded over the CBV slots
(``scene.unsqueeze(1).expand(S, n)``), the slots' agent indices ``[S, n]`` (-1 for an empty slot) and their
candidates ``[S, n, G, T, 6]`` with ``valid [S, n, G]``; any batch dims are flattened inside.

One virtual world per branch (real state b, candidate g). The loop runs over virtual frames only
(``horizon_s / dt``, 40 by default); everything inside is batched over ``[B, G]`` (and agents). Its
state is one ``RolloutState``; what it only reads is ``Branches``.

- Every branch keeps its own virtual ``Scene``: one agents buffer ``frames [B, G, N, H + T, F]`` holds
  the real history followed by the virtual frames, and the featurizer reads a sliding window
  ``[..., f : f + H, :]`` of it at frame ``f`` (a view, no copy per frame). The map is the real state's,
  shared by the G branches through broadcasting (``lanes [B, 1, L, P, 2]`` views). All lane queries
  run on ``straight_lanes(scene)``: straight lanes as their 2 end points instead of the export's 141
  resampled ones, the same geometry at ~1 % of the cost.
- A branch is *live* while its candidate is valid and its centre has not collided. A crashed centre is
  frozen (stopped where it collided) and its branch gets no more planner or predictor calls (its other
  agents go on along their last prediction or constant action): the return stops at the first
  collision, so nothing after it counts. Invalid branches (a candidate on a missing reference line, or
  a state without a centre agent, ``center = -1``) are simulated cheaply the same way and masked.

The steps (``ForwardSimulator`` methods of the same names):

0. ``_initial_state``: frame 0, branch g follows its own candidate g, its *reference*; the other
   agents hold their current controls; the t=0 prediction (if the paradigm predicts) is identical for
   the G branches of a state, so it is made once per state and broadcast.
   At every virtual step after t=0 (each ``replan_period``, the centre paradigm's), ``_virtual_step``
   featurizes all live branches once for:
1. ``_replan``: the re-planning paradigms call the planner once for all of them and select
   (``center.py``; candidates moved to the world frame with ``to_world``, block by block inside the
   planner call through its ``reduce``, so only each branch's chosen candidate is kept).
2. ``_repredict``: ``stepwise`` re-predicts every live branch from the same features. Agents outside
   the predictor's K neighbours fall back to constant action; their number is counted (``fallback``).
   Then, every frame:
3. ``_step_others`` (``others.py``; the AV is one): constant action, or the predictor's points.
4. ``_step_center``: PID + bicycle track the followed plan (the trajectory point index given to the PID
   being the frames since that plan was made, the PID windows kept across re-plans, as RIFT does);
   ``perfect_tracking`` puts the centre on the reference's points, ``trajectory_tracking`` tracks the
   reference for the whole horizon: neither calls the planner.
5. ``_collide``: the centre's oriented box against every other agent present (N pairs, not N^2), theirs
   inflated as RIFT inflates them under ``collision=rift`` (``collide.py``), bare under ``collision=contact``.
   After the loop:
6. ``centre_lane_terms``: the closest lane (with heading, highway-env's ``get_closest_lane_index``) of
   every centre frame gives off-road (``Vehicle.on_road`` semantics), the lane offsets and the speed limit.
7. ``_score``: ``score_centre`` (6 and 7, a module function: :mod:`forsim.fidelity` scores real futures with
   it too) gives ``RewardModel.step_reward`` per frame (speed, acceleration and yaw acceleration from the
   centre's states, the real frame before t=0 included, so the first frame's yaw acceleration is
   known) and the discounted return that stops at the first collision; then group-relative advantages
   over each state's valid candidates.

Output TensorDict ``[*S, G]`` (frames 1..T, i.e. after each of the T steps):

- ``center_states [*S, G, T, F]``, ``agents [*S, G, N, T, F]`` (every agent of the branch, the centre's
  row included), ``agent_valid [*S, G, N]`` (the other agents present, centre excluded);
- ``collision``, ``offroad [*S, G, T]`` bool; ``chosen [*S, G, R]`` int64, the candidate index followed
  from each virtual re-plan on (R = ceil(T / replan frames); entry 0 is the branch's own index);
  ``fallback [*S, G, R]`` int64, other agents moving by constant action in that virtual step although
  the paradigm predicts them (0 under ``constant_action``);
- ``reward [*S, G, T]``, ``returns``, ``advantages [*S, G]``, ``valid [*S, G]``.

``sim.stats`` holds the last call's counters: planner / predictor calls and rows, fallback agents, and
seconds spent featurizing, in the planner, the predictor and in total.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import logging
import math
import time
from collections.abc import Iterator

import torch
from tensordict import TensorDict, tensorclass
from torch import nn

from forsim.features import featurize, to_world
from forsim.reward import RewardModel, group_advantage, kinematics_from_states
from forsim.rollout.center import CenterParadigm
from forsim.rollout.collide import CONTACT, BoxInflation
from forsim.rollout.others import OthersParadigm, follow_points, held_action_step
from forsim.scene import (
    MAP_FIELDS,
    Scene,
    lane_terms,
    project_to_polyline,
    straight_lanes,
    valid_lanes_first,
    wrap_to_pi,
)
from forsim.scene import AgentFeature as AF
from forsim.sim import PIDController, PIDState, boxes_from_agents, boxes_intersect, step_agents

log = logging.getLogger(__name__)

LANE_CHUNK = 1 << 23  # (queries x lanes x points) per chunk of the lane projection: bounds its memory


@contextlib.contextmanager
def _frozen(*modules: nn.Module | None) -> Iterator[None]:
    """Eval mode and inference mode for the duration; each module's training flag restored after."""
    present = [m for m in modules if m is not None]
    modes = [m.training for m in present]
    try:
        for m in present:
            m.eval()
        with torch.inference_mode():
            yield
    finally:
        for m, mode in zip(present, modes, strict=True):
            m.train(mode)


def _branch_scene(scene: Scene, agents: torch.Tensor, agent_valid: torch.Tensor, t: torch.Tensor) -> Scene:
    """The virtual Scene of the branches: ``agents [B, G, N, H, F]`` (a window of the buffer),
    ``agent_valid [B, 1, N, H]``; everything else the real ``scene [B]``'s, as ``[B, 1, ...]`` views."""
    one = {name: getattr(scene, name).unsqueeze(1) for name in ("role", "cbv_slot", "agent_id", *MAP_FIELDS)}
    # The virtual agents keep their real routes: a re-plan continues ref 0 where the route goes.
    route = None if scene.agent_route is None else scene.agent_route.unsqueeze(1)
    return Scene(agents=agents, agent_valid=agent_valid, time=t, agent_route=route, batch_size=[], **one)


def world_candidates(features: TensorDict, planner_out: TensorDict) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Planner output ``trajectories [..., R, Nl, T, 6]`` (agent frame), ``logits``, ``valid [..., R, Nl]``
    -> candidates ``[..., G, T, 6]`` in the world frame (``features["origin"]``), ``logits`` and ``valid``
    ``[..., G]``; G = R x Nl flattened reference-major, the order the forward simulation indexes."""
    origin = features["origin"].unsqueeze(-2)  # [..., 1, 3]
    traj = to_world(planner_out["trajectories"].flatten(-4, -3), origin[..., :2], origin[..., 2])
    return traj, planner_out["logits"].flatten(-2), planner_out["valid"].flatten(-2)


@tensorclass
class Prediction:
    """The other agents' newest prediction of each branch, in the predictor's neighbour order and frame
    (the centre's at prediction time). Batch ``[B, 1]`` for the t=0 prediction, made once per state for
    its G branches, until the first re-prediction gives every branch its own (``[B, G]``).

    - ``points``  ``[B, G, K, Tp, 6]`` the K neighbours' points (agent frame), point k due k + 1 frames
      after the prediction was made;
    - ``origin``  ``[B, G, 3]`` that frame's pose in the world (x, y [m], yaw [rad]);
    - ``slot``    ``[B, G, N]`` int64 each scene agent's neighbour slot (0 if none);
    - ``covered`` ``[B, G, N]`` bool the agent is one of the predicted neighbours.
    """

    points: torch.Tensor
    origin: torch.Tensor
    slot: torch.Tensor
    covered: torch.Tensor

    @classmethod
    def of(cls, features: TensorDict, out: TensorDict, n_agents: int) -> Prediction:
        """From the predictor's ``out [A]`` on featurized rows ``features [A]`` of scenes with
        ``n_agents`` agents (batch ``[A]``)."""
        index = features["neighbor_index"]
        ok = out["valid"] & (index >= 0)
        A, K = index.shape
        at = torch.where(ok, index, n_agents)  # a spare column absorbs the missing neighbours
        slot = torch.zeros(A, n_agents + 1, dtype=torch.long, device=index.device)
        slot.scatter_(1, at, torch.arange(K, device=index.device).expand(A, K))
        covered = torch.zeros(A, n_agents + 1, dtype=torch.bool, device=index.device)
        covered.scatter_(1, at, ok)
        # origin is copied: a re-prediction writes into this prediction in place, and the features are the states'
        # own (the t=0 features also give the reference lane terms).
        return cls(points=out["trajectories"], origin=features["origin"].clone(), slot=slot[:, :n_agents],
                   covered=covered[:, :n_agents], batch_size=[A])

    def live(self, age: torch.Tensor) -> torch.Tensor:
        """``[B, G, N]`` bool: the agents moved by the prediction ``age [B, G]`` frames after it was
        made (covered, and the prediction not run out)."""
        return self.covered & (age < self.points.shape[-2])[..., None]

    def points_at(self, age: torch.Tensor) -> torch.Tensor:
        """``[B, G, N, 6]`` world-frame point of every scene agent due ``age [B, G]`` frames after the
        prediction was made (its last point once run out; meaningful where ``live``)."""
        B, G = age.shape
        points, origin, slot = self.points, self.origin, self.slot
        K, Tp = points.shape[2:4]
        # gather with expanded indices (take_along_dim broadcasts by copying: 2x slower here)
        index = age.clamp(max=Tp - 1).view(B, G, 1, 1, 1).expand(B, G, K, 1, 6)
        points = points.expand(B, G, K, Tp, 6).gather(3, index).squeeze(3)  # [B, G, K, 6]
        points = to_world(points, origin[..., :2], origin[..., 2])
        return points.gather(2, slot.unsqueeze(-1).expand(B, G, slot.shape[-1], 6))


@tensorclass
class RolloutState:
    """Everything the loop changes, batch ``[B]`` (real states). Dim 1 of every field is the state's
    G branches, or 1 where the G branches still share one value (the held controls until a prediction
    moves an agent, the t=0 prediction): kept unexpanded, so computed once per state, and by the same
    float kernels as ever (on expanded tensors torch takes other SIMD / scalar paths: other last bits).

    - ``frames``           ``[B, G, N, H + T, F]`` the real history then the virtual frames (frame f,
      0 = now, at index H - 1 + f);
    - ``plan``             ``[B, G, Tc, 6]`` world frame, the plan the centre tracks (its reference until
      a re-plan); ``plan_start [B, G]`` int64, the frame it was made at;
    - ``chosen``           ``[B, G, R]`` int64, the candidate index followed from each virtual step on;
    - ``controller``       ``PIDState [B, G]``, the centre's PID windows, kept across re-plans;
    - ``crashed``          ``[B, G]`` bool, the centre has collided; ``collision [B, G, T]`` per frame;
    - ``held_acc``, ``held_steer`` ``[B, 1 | G, N]`` [m/s^2], [rad]: every agent's last control, held
      under constant action;
    - ``fallback``         ``[B, G, R]`` int64, predicted agents moving by constant action, per virtual step;
    - ``prediction``       ``Prediction [B, 1 | G]`` (None without a predictor), made at frame
      ``prediction_start [B, G]`` int64.
    """

    frames: torch.Tensor
    plan: torch.Tensor
    plan_start: torch.Tensor
    chosen: torch.Tensor
    controller: PIDState
    crashed: torch.Tensor
    collision: torch.Tensor
    held_acc: torch.Tensor
    held_steer: torch.Tensor
    fallback: torch.Tensor
    prediction_start: torch.Tensor
    prediction: Prediction | None = None


@dataclasses.dataclass(frozen=True)
class Branches:
    """What the loop reads and never changes.

    - ``scene``: ``Scene [B]``, the real states on straight lanes;
    - ``center``: ``[B]`` int64, the centre agent's row (0 for a state without one);
    - ``center_row``: ``[B, G, 1, F]`` int64, gathers the centre's row of a frame ``[B, G, N, F]``;
    - ``frame_valid``: ``[B, 1, N, H + T]`` bool, presence per frame (the agents present now stay);
    - ``others_valid``: ``[B, 1, N]`` bool, the other agents present (centre excluded);
    - ``valid``: ``[B, G]`` bool, a valid candidate of a state with a centre agent;
    - ``references``: ``[B, G, Tc, 6]`` world frame, each branch's t=0 candidate, and their candidate
      indices ``reference_index [B, G]`` int64.
    """

    scene: Scene
    center: torch.Tensor
    center_row: torch.Tensor
    frame_valid: torch.Tensor
    others_valid: torch.Tensor
    valid: torch.Tensor
    references: torch.Tensor
    reference_index: torch.Tensor


class ForwardSimulator:
    """Batched forward simulation of B real states x G candidates (see the module docstring).

    Args:
        center: centre-agent paradigm (``cfg.rollout``); its ``replan_period`` is the virtual step.
        others: other-agent paradigm (``cfg.others``).
        planner: frozen ``Planner`` (or any module with its input / output format and its ``reduce``
            argument); may be None when the centre paradigm never re-plans and ``plan`` is not used.
        predictor: frozen ``Predictor``; may be None under ``constant_action``.
        reward: the ``RewardModel``.
        cfg_model: ``cfg.model`` (the featurizer's sizes).
        dt: virtual frame [s]; horizon_s: rollout length [s] (T = horizon_s / dt frames).
        controller: the centre's PID (default ``PIDController()``, RIFT's gains).
        lane_chunk: elements per chunk of the off-road / lane projection.
        collision: how the other agents' boxes grow in the collision check (``cfg.collision``,
            ``forsim.rollout.collide.BoxInflation``; default bare boxes, ``collide.CONTACT``).
    """

    def __init__(self, center: CenterParadigm, others: OthersParadigm, planner: nn.Module | None,
                 predictor: nn.Module | None, reward: RewardModel, cfg_model, dt: float = 0.1,
                 horizon_s: float = 4.0, controller: PIDController | None = None,
                 lane_chunk: int = LANE_CHUNK, collision: BoxInflation | None = None) -> None:
        self.center, self.others = center, others
        self.planner, self.predictor, self.reward = planner, predictor, reward
        self.cfg_model, self.dt = cfg_model, float(dt)
        self.frames = round(horizon_s / dt)
        self.period = round(center.replan_period / dt)
        if not math.isclose(self.frames * dt, horizon_s, abs_tol=1e-6) or self.frames < 1:
            raise ValueError(f"horizon_s={horizon_s} is not a positive multiple of dt={dt}")
        if not math.isclose(self.period * dt, center.replan_period, abs_tol=1e-6) or self.period < 1:
            raise ValueError(f"replan_period={center.replan_period} is not a positive multiple of dt={dt}")
        if center.replans and planner is None:
            raise ValueError(f"rollout={center.name} re-plans: it needs a planner")
        if others.uses_predictor and predictor is None:
            raise ValueError(f"others={others.name} needs a predictor")
        self.controller = controller or PIDController()
        self.lane_chunk = int(lane_chunk)
        self.collision = collision or CONTACT
        self.stats: dict[str, float] = {}

    @classmethod
    def from_cfg(cls, cfg, planner: nn.Module | None, predictor: nn.Module | None,
                 horizon_s: float | None = None) -> ForwardSimulator:
        """From the composed config: ``cfg.rollout``, ``cfg.others``, ``cfg.reward``, ``cfg.collision`` instantiated,
        ``cfg.model``, ``cfg.env.dt``; the horizon defaults to the planner's (``model.horizon`` frames)."""
        from hydra.utils import instantiate

        dt = float(cfg.env.dt)
        horizon_s = cfg.model.horizon * dt if horizon_s is None else horizon_s
        collision = instantiate(cfg.collision) if cfg.get("collision") is not None else None
        return cls(instantiate(cfg.rollout), instantiate(cfg.others), planner, predictor,
                   instantiate(cfg.reward), cfg.model, dt=dt, horizon_s=horizon_s, collision=collision)

    @property
    def n_replans(self) -> int:
        """R: virtual steps in the horizon (t=0 included)."""
        return math.ceil(self.frames / self.period)

    def __repr__(self) -> str:
        return (f"ForwardSimulator(center={self.center!r}, others={self.others!r}, frames={self.frames}, "
                f"replan_frames={self.period})")

    # --- public entry points ---------------------------------------------------------------------------

    def plan(self, scene: Scene, center: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The planner at the real states (what the old policy proposes at t=0).

        ``scene [*S]``, ``center [*S]`` -> ``candidates [*S, G, T, 6]`` (world frame), ``logits [*S, G]``,
        ``valid [*S, G]``, G = n_ref x n_lon flattened reference-major (as the forward simulation's
        re-plans index them)."""
        with _frozen(self.planner):
            feats = featurize(scene, center.clamp_min(0), self.cfg_model)
            return world_candidates(feats, self.planner(feats))

    def __call__(self, scene: Scene, center: torch.Tensor, candidates: torch.Tensor,
                 valid: torch.Tensor) -> TensorDict:
        """Forward-simulate every candidate of every state.

        Args:
            scene: ``Scene [*S]`` real states (any batch dims).
            center: ``[*S]`` int64 index of the centre agent (the CBV) in each scene, -1 for none.
            candidates: ``[*S, G, T, 6]`` its candidates in the world frame, planned at the real state.
            valid: ``[*S, G]`` bool.
        Returns:
            TensorDict ``[*S, G]`` (module docstring).
        """
        S = tuple(center.shape)
        G = candidates.shape[-3]
        B = math.prod(S)
        index = torch.arange(G, device=candidates.device).expand(B, G)
        out = self.rollout(scene.reshape(B), center.reshape(B), candidates.reshape(B, *candidates.shape[-3:]),
                           index, valid.reshape(B, G))
        return out.reshape(*S, G)

    # --- the simulation --------------------------------------------------------------------------------

    def rollout(self, scene: Scene, center: torch.Tensor, references: torch.Tensor,
                reference_index: torch.Tensor, valid: torch.Tensor) -> TensorDict:
        """The batched simulation on flat inputs: ``scene [B]``, ``center [B]``, branch references
        ``[B, G, Tc, 6]`` (world frame), their candidate indices ``reference_index [B, G]`` (what
        ``mode_consistent`` keeps) and ``valid [B, G]``. A single branch of a group is
        ``references[b:b+1, g:g+1]`` with ``reference_index = [[g]]``: advantages need the whole group."""
        if not self.center.physics and self.frames > references.shape[2]:
            raise ValueError(f"perfect tracking over {self.frames} frames needs candidates of >= {self.frames} "
                             f"points, got {references.shape[2]}")
        t_start = time.perf_counter()
        self.stats = dict(planner_calls=0, planner_rows=0, predictor_calls=0, predictor_rows=0,
                          featurize_s=0.0, planner_s=0.0, predictor_s=0.0)
        with _frozen(self.planner, self.predictor):
            branches = self._branches(scene, center, references, reference_index, valid)
            features = None
            if self.others.uses_predictor or self.reward.lane_terms == "reference":
                with self._timed("featurize_s"):
                    features = featurize(branches.scene, branches.center, self.cfg_model)
            state = self._initial_state(branches, features)
            history = scene.agents.shape[-2]
            for f in range(self.frames):
                if f % self.period == 0:
                    self._virtual_step(branches, state, f)
                frame = state.frames[:, :, :, history - 1 + f]  # [B, G, N, F] frame f
                next_frame = self._step_others(state, f, frame)
                next_frame = self._step_center(branches, state, f, frame, next_frame)
                state.frames[:, :, :, history + f] = next_frame
                self._collide(branches, state, f, next_frame)
            out = self._score(branches, state, features)
        self._log_stats(branches, state, t_start)
        return out

    def _branches(self, scene: Scene, center: torch.Tensor, references: torch.Tensor,
                  reference_index: torch.Tensor, valid: torch.Tensor) -> Branches:
        """The loop's fixed inputs (``Branches``) from ``rollout``'s."""
        B, G = valid.shape
        N, F = scene.agents.shape[-3], scene.agents.shape[-1]
        scene = straight_lanes(scene)
        c = center.clamp_min(0)
        has_center = (center >= 0) & scene.current_valid[torch.arange(B, device=c.device), c]
        not_center = torch.arange(N, device=c.device) != c[:, None]
        # Presence never changes in a branch: the agents present now stay, others stay absent.
        future_valid = scene.current_valid[..., None].expand(B, N, self.frames)
        return Branches(
            scene=scene, center=c, center_row=c.view(B, 1, 1, 1).expand(B, G, 1, F),
            frame_valid=torch.cat([scene.agent_valid, future_valid], -1)[:, None],
            others_valid=(scene.current_valid & not_center)[:, None],
            valid=valid.bool() & has_center[:, None], references=references, reference_index=reference_index,
        )

    # --- the steps ------------------------------------------------------------------------------------

    def _initial_state(self, branches: Branches, features: TensorDict | None) -> RolloutState:
        """0. Frame 0: every branch on its reference, the agents' current controls held, and the t=0
        prediction, made once per state (``[B, 1]``) from the states' ``features [B]`` if the other-agent
        paradigm predicts."""
        scene, references = branches.scene, branches.references
        B, G, Tc = references.shape[:3]
        N, H, F = scene.agents.shape[-3:]
        dev = references.device
        frames = scene.agents.new_empty((B, G, N, H + self.frames, F))
        frames[..., :H, :] = scene.agents.unsqueeze(1)
        chosen = torch.empty(B, G, self.n_replans, dtype=torch.long, device=dev)
        chosen[..., 0] = branches.reference_index
        state = RolloutState(
            frames=frames,
            plan=references.contiguous().clone() if self.center.replans else references,
            plan_start=torch.zeros(B, G, dtype=torch.long, device=dev),
            chosen=chosen,
            controller=self.controller.init_state((B, G), dtype=frames.dtype, device=dev),
            crashed=torch.zeros(B, G, dtype=torch.bool, device=dev),
            collision=torch.zeros(B, G, self.frames, dtype=torch.bool, device=dev),
            held_acc=self.others.held_acceleration(scene.current[..., AF.ACC]).unsqueeze(1),
            held_steer=scene.current[..., AF.STEER].unsqueeze(1),
            fallback=torch.zeros(B, G, self.n_replans, dtype=torch.long, device=dev),
            prediction_start=torch.zeros(B, G, dtype=torch.long, device=dev),
            batch_size=[B],
        )
        if self.others.uses_predictor:
            state.prediction = self._predict(features, N).unsqueeze(1)
        return state

    def _virtual_step(self, branches: Branches, state: RolloutState, f: int) -> None:
        """At frame ``f``, a multiple of the virtual step: after t=0, featurize the live branches once
        for 1. ``_replan`` and 2. ``_repredict`` (as the paradigms ask); count the fallback agents."""
        r = f // self.period
        if r > 0:
            state.chosen[..., r] = state.chosen[..., r - 1]
            replan = self.center.replans
            repredict = self.others.uses_predictor and self.others.repredicts
            if replan or repredict:
                rows = (branches.valid & ~state.crashed).flatten().nonzero().squeeze(-1)
                if rows.numel():
                    features = self._featurize_branches(branches, state, f, rows)
                    if replan:
                        self._replan(branches, state, f, features, rows)
                    if repredict:
                        self._repredict(state, f, features, rows)
        if self.others.uses_predictor:
            live = state.prediction.live(f - state.prediction_start)
            state.fallback[..., r] = (branches.others_valid & ~live).sum(-1)

    def _featurize_branches(self, branches: Branches, state: RolloutState, f: int,
                            rows: torch.Tensor) -> TensorDict:
        """The featurizer at frame ``f`` of the branches ``rows [A]`` (flat ``b * G + g``) -> ``[A]``."""
        B, G = branches.valid.shape
        H = branches.scene.agents.shape[-2]
        with self._timed("featurize_s"):
            scene = _branch_scene(branches.scene, state.frames[:, :, :, f:f + H], branches.frame_valid[..., f:f + H],
                                  branches.scene.time[:, None] + f * self.dt)
            return featurize(scene, branches.center[:, None].expand(B, G), self.cfg_model).reshape(-1)[rows]

    def _replan(self, branches: Branches, state: RolloutState, f: int, features: TensorDict,
                rows: torch.Tensor) -> None:
        """1. Re-plan: one planner call on the live branches ``rows [A]`` (``features [A]``), the centre
        paradigm's ``select`` applied per block inside it (``_follow``); each row's plan [Tc, 6] becomes
        the chosen candidate, made at frame ``f``."""
        B, G, Tc = branches.references.shape[:3]
        inputs = features.copy()
        inputs["reference"] = branches.references.reshape(B * G, Tc, 6)[rows]
        inputs["reference_index"] = branches.reference_index.reshape(-1)[rows]
        with self._timed("planner_s"):
            picked = self.planner(inputs, reduce=functools.partial(self._follow, elapsed=f))
        self.stats["planner_calls"] += 1
        self.stats["planner_rows"] += len(rows)
        state.plan.view(B * G, Tc, 6)[rows] = picked["plan"]
        state.plan_start.view(-1)[rows] = f
        state.chosen.view(B * G, -1)[rows, f // self.period] = picked["pick"]

    def _repredict(self, state: RolloutState, f: int, features: TensorDict, rows: torch.Tensor) -> None:
        """2. Re-predict: the predictor on the live branches ``rows [A]``; from the first re-prediction
        on every branch has its own prediction (``[B, G]``)."""
        B, G = state.prediction_start.shape
        new = self._predict(features, state.frames.shape[2])
        if state.prediction.batch_size[1] != G:
            state.prediction = state.prediction.expand(B, G).contiguous()
        state.prediction.view(-1)[rows] = new
        state.prediction_start.view(-1)[rows] = f

    def _step_others(self, state: RolloutState, f: int, frame: torch.Tensor) -> torch.Tensor:
        """3. The other agents' next frame ``[B, G, N, F]`` from ``frame [B, G, N, F]``: constant action
        (the held controls, bicycle), replaced by the prediction's point where one is live (whose
        controls are held from then on). The centre's row is overwritten by ``_step_center``."""
        next_frame = held_action_step(frame, state.held_acc, state.held_steer, self.dt)
        if not self.others.uses_predictor:
            return next_frame
        prediction, age = state.prediction, f - state.prediction_start
        live = prediction.live(age)
        moved = follow_points(frame, prediction.points_at(age), self.dt)
        state.held_acc = torch.where(live, moved[..., AF.ACC], state.held_acc)
        state.held_steer = torch.where(live, moved[..., AF.STEER], state.held_steer)
        return torch.where(live[..., None], moved, next_frame)

    def _step_center(self, branches: Branches, state: RolloutState, f: int, frame: torch.Tensor,
                     next_frame: torch.Tensor) -> torch.Tensor:
        """4. The centre's next frame, written into its row of ``next_frame [B, G, N, F]``: PID + bicycle
        tracking the plan (point index = frames since it was made), or the reference's point under
        perfect tracking; a crashed centre stays where it is, stopped."""
        center_now = frame.gather(2, branches.center_row).squeeze(2)  # [B, G, F]
        if self.center.physics:
            acc, steer, state.controller = self.controller(center_now, state.plan, f - state.plan_start,
                                                           state.controller, self.dt)
            center_next = step_agents(center_now, acc, steer, self.dt)
        else:
            center_next = follow_points(center_now, branches.references[:, :, f], self.dt)
        stopped = center_now.clone()
        stopped[..., [AF.SPEED, AF.ACC, AF.STEER]] = 0.0
        center_next = torch.where(state.crashed[..., None], stopped, center_next)
        return next_frame.scatter_(2, branches.center_row, center_next.unsqueeze(2))

    def _collide(self, branches: Branches, state: RolloutState, f: int, next_frame: torch.Tensor) -> None:
        """5. Collisions at frame ``f + 1`` (``next_frame [B, G, N, F]``): the centre's oriented box against
        every other agent present; a collided centre is crashed from then on."""
        boxes = boxes_from_agents(next_frame)  # [B, G, N, 5]
        center = boxes.gather(2, branches.center_row[..., :5])  # the centre's own box stays bare
        others = self.collision(boxes, next_frame[..., AF.SPEED], f, self.frames)
        hit = boxes_intersect(center, others) & branches.others_valid
        state.collision[..., f] = hit.any(-1)
        state.crashed |= state.collision[..., f]

    def _score(self, branches: Branches, state: RolloutState, features: TensorDict | None) -> TensorDict:
        """7. Reward per frame, returns and advantages of the finished branches; the output TensorDict
        ``[B, G]`` (module docstring). Under ``reward.lane_terms: reference`` d and theta are each candidate's
        against its own reference line (:func:`reference_lane_offsets`, from the t=0 ``features``)."""
        scene, c = branches.scene, branches.center
        B, G, N, _, F = state.frames.shape
        H = scene.agents.shape[-2]
        # Centre frames -1 .. T (the real frame before t=0 gives frame 1 its yaw acceleration).
        lo = max(H - 2, 0)
        track = state.frames[:, :, :, lo:].gather(2, c.view(B, 1, 1, 1, 1).expand(B, G, 1, H + self.frames - lo, F))
        offsets = None
        if self.reward.lane_terms == "reference":
            offsets = reference_lane_offsets(features, branches.references[:, :, :self.frames],
                                             branches.reference_index, int(self.cfg_model.n_lon))
        scored = score_centre(self.reward, scene, c, track.squeeze(2), state.collision, self.dt, self.lane_chunk,
                              offsets)
        return TensorDict(
            center_states=scored.pop("center_states"), agents=state.frames[:, :, :, H:],
            agent_valid=branches.others_valid.expand(B, G, N), collision=state.collision, chosen=state.chosen,
            fallback=state.fallback, **scored, advantages=group_advantage(scored["returns"], branches.valid),
            valid=branches.valid, batch_size=[B, G],
        )

    # --- pieces ---------------------------------------------------------------------------------------

    def _follow(self, feats: TensorDict, out: TensorDict, elapsed: int) -> TensorDict:
        """The centre paradigm's choice among one block of re-planned rows: ``feats [A]`` (with each
        row's ``reference [A, Tc, 6]`` and ``reference_index [A]``), the planner's ``out [A]`` ->
        ``plan [A, T, 6]`` (the chosen candidate, world frame) and its index ``pick [A]``."""
        cand, logits, cvalid = world_candidates(feats, out)
        pick = self.center.select(logits, cvalid, cand, feats["reference"], feats["reference_index"], elapsed)
        return TensorDict(plan=cand[torch.arange(len(pick), device=pick.device), pick], pick=pick,
                          batch_size=feats.batch_size)

    def _predict(self, features: TensorDict, n_agents: int) -> Prediction:
        """The predictor on featurized rows ``features [A]`` of scenes with ``n_agents`` agents."""
        with self._timed("predictor_s"):
            out = self.predictor(features)
        self.stats["predictor_calls"] += 1
        self.stats["predictor_rows"] += features.shape[0]
        return Prediction.of(features, out, n_agents)

    @contextlib.contextmanager
    def _timed(self, key: str) -> Iterator[None]:
        """Adds the seconds spent inside to ``self.stats[key]``."""
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.stats[key] += time.perf_counter() - t0

    def _log_stats(self, branches: Branches, state: RolloutState, t_start: float) -> None:
        B, G = branches.valid.shape
        n_fallback = int(state.fallback.sum())
        self.stats.update(fallback_agents=n_fallback, total_s=time.perf_counter() - t_start)
        if self.others.uses_predictor:
            n_all = int(branches.others_valid.sum()) * G * self.n_replans
            log.info("forward simulation %s+%s of %d x %d branches: %d planner calls, %d predictor calls, "
                     "%d of %d agent-steps fell back to constant action", self.center.name, self.others.name,
                     B, G, self.stats["planner_calls"], self.stats["predictor_calls"], n_fallback, n_all)


def centre_lane_terms(scene: Scene, states: torch.Tensor, lane_chunk: int = LANE_CHUNK):
    """6. Closest lane (with heading) of every centre frame ``states [B, G, T, F]`` of ``scene [B]``: lateral offset
    ``d`` [m], heading offset ``theta`` [rad], the lane's speed limit [m/s] and off-road (``Vehicle.on_road``),
    each ``[B, G, T]`` (``forsim.scene.lane_terms`` on the scene's valid lanes, in chunks of ``lane_chunk``
    elements)."""
    B = states.shape[0]
    xy = states[..., :2].reshape(B, -1, 2)
    yaw = states[..., AF.YAW].reshape(B, -1)
    terms = lane_terms(**valid_lanes_first(scene), xy=xy, yaw=yaw, max_elements=lane_chunk)
    return tuple(x.reshape(states.shape[:3]) for x in terms)


def reference_lane_offsets(features: TensorDict, candidates: torch.Tensor, candidate_index: torch.Tensor,
                           n_lon: int) -> tuple[torch.Tensor, torch.Tensor]:
    """RIFT's lane terms (``traj_evaluator.py`` ``get_ref_line_info``, docs/reference.md): each candidate's own
    planned points against its own reference line, not the rollout's states against the closest lane.

    Args:
        features: the featurizer's output ``[B]`` at the real states (``refs``: the reference lines in the centre's
            frame, ``ref_point_valid``, ``origin``).
        candidates: ``[B, G, T, 6]`` world frame; candidate_index: ``[B, G]`` int64 each one's index in its group
            (reference-major: its reference line is ``index // n_lon``).
    Returns:
        ``d`` [m] the signed lateral offset of each point from the reference line (highway-env's sign), and
        ``theta`` [rad] the point's heading minus the line's there (wrapped to [-pi, pi)), each ``[B, G, T]``;
        0 where the line has fewer than two points (an invalid candidate).
    """
    refs = features["refs"][..., :2]  # [B, R, P, 2] centre frame
    origin = features["origin"]
    padded = torch.cat([refs, refs.new_zeros(*refs.shape[:-1], 4)], -1)
    lines = to_world(padded, origin[:, None, :2], origin[:, None, 2])[..., :2]  # [B, R, P, 2]
    line = (candidate_index // n_lon).clamp(max=refs.shape[1] - 1)  # [B, G]
    B, G = line.shape
    rows = torch.arange(B, device=line.device)[:, None]
    polyline, valid = lines[rows, line], features["ref_point_valid"][rows, line]  # [B, G, P, 2], [B, G, P]
    _, d, heading = project_to_polyline(candidates[..., :2], polyline[:, :, None], valid[:, :, None])
    yaw = torch.atan2(candidates[..., 3], candidates[..., 2])
    found = torch.isfinite(d)
    return torch.where(found, d, 0.0), torch.where(found, wrap_to_pi(yaw - heading, "atan2"), 0.0)


def score_centre(reward: RewardModel, scene: Scene, center: torch.Tensor, track: torch.Tensor,
                 collision: torch.Tensor, dt: float, lane_chunk: int = LANE_CHUNK,
                 lane_offsets: tuple[torch.Tensor, torch.Tensor] | None = None) -> dict[str, torch.Tensor]:
    """6-7. The forward simulation's scoring of centre tracks: what a virtual branch earns, and what a real
    future earns under the same scorer (:mod:`forsim.fidelity` compares the two).

    Args:
        reward: the ``RewardModel``; scene: ``Scene [B]`` the real states (straight lanes: its lanes give the
            lane terms of every frame); center: ``[B]`` int64 the centre's row.
        track: ``[B, G, K, F]`` the centre's frames ending with frames 1..T: with ``K = T + 2`` it starts at the
            real frame before t=0 (frame -1, then 0), which gives frame 1 its yaw acceleration where the scene
            has it; with ``K = T + 1`` (a one-frame history) frame 1's yaw acceleration is 0.
        collision: ``[B, G, T]`` bool per frame; dt: the frame [s].
        lane_offsets: ``(d, theta)`` ``[B, G, T]`` to score instead of the track's offsets to its closest lane
            (``reward.lane_terms: reference``: :func:`reference_lane_offsets`); the speed limit and off-road stay
            the closest lane's.
    Returns:
        ``center_states [B, G, T, F]`` (frames 1..T), ``offroad``, ``reward [B, G, T]``, ``returns [B, G]`` (the
        discounted return that stops at the first collision).
    """
    B, T = track.shape[0], collision.shape[-1]
    if track.shape[2] == T + 1:
        track = torch.cat([track[:, :, :1], track], dim=2)
    speed, acc, yaw_acc = (x[..., 1:] for x in kinematics_from_states(track, dt))
    H = scene.agents.shape[-2]
    before = (scene.agent_valid[torch.arange(B, device=center.device), center, H - 2] if H >= 2
              else torch.zeros(B, dtype=torch.bool, device=center.device))
    yaw_acc[..., 0] = torch.where(before[:, None], yaw_acc[..., 0], 0.0)
    center_states = track[:, :, -T:]
    d, theta, v_max, offroad = centre_lane_terms(scene, center_states, lane_chunk)
    if lane_offsets is not None:
        d, theta = lane_offsets
    step = reward.step_reward(speed, acc, yaw_acc, d, theta, v_max, collision, offroad)
    return dict(center_states=center_states, offroad=offroad, reward=step, returns=reward.returns(step, collision))


def per_branch_rollout(sim: ForwardSimulator, scene: Scene, center: torch.Tensor, candidates: torch.Tensor,
                       valid: torch.Tensor) -> TensorDict:
    """The straightforward reference: one ``sim.rollout`` per branch in a Python loop (``[1, 1]`` each,
    so one planner / predictor call per branch and re-plan), then the group advantages per state.

    Same inputs and output as ``sim(scene, center, candidates, valid)`` with flat ``[B]`` states; for
    checking the batched simulator (equal outputs) and for timing it against the loop."""
    B, G = valid.shape
    stats: dict[str, float] = {}
    rows = []
    for b in range(B):
        branches = []
        for g in range(G):
            index = torch.full((1, 1), g, dtype=torch.long, device=candidates.device)
            branches.append(sim.rollout(scene[b:b + 1], center[b:b + 1], candidates[b:b + 1, g:g + 1], index,
                                        valid[b:b + 1, g:g + 1]))
            for key, value in sim.stats.items():
                stats[key] = stats.get(key, 0) + value
        rows.append(torch.cat(branches, dim=1))
    out = torch.cat(rows, dim=0)
    out["advantages"] = group_advantage(out["returns"], out["valid"])
    sim.stats = stats
    return out
