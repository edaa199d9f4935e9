"""The real traffic world as a TorchRL multi-agent environment.

``TrafficEnv`` wraps a ``forsim.envs.world.World`` (highway-env, stepped frame by frame). The AV and the
background traffic drive themselves (highway-env IDM + MOBIL); up to ``n_cbv`` critical background
vehicles (CBVs, chosen by ``forsim.envs.cbv.CBVSelector``) are driven by the traffic policy: each decision
step (``decision_period``, 5 frames at 10 Hz by default) the policy gives every CBV slot a world-frame
trajectory ``[T, 6]`` (``[x, y, cos, sin, vx, vy]``, point k due (k+1) dt after the decision), which our
batched PID (``forsim.sim.pid``) tracks at every frame, highway-env integrating the bicycle itself.

Keys (``n`` = ``n_cbv`` slots, all per-slot entries under the group ``"agents"``, batch ``[n]``):

- observation: ``"scene"`` (the exported ``forsim.scene.Scene`` as a nested TensorDict, no batch dims),
  ``("agents", "mask")`` ``[n]`` bool (slot holds a CBV), ``("agents", "agent_index")`` ``[n]`` (row of the
  slot's CBV in the Scene's agents, -1 if empty; the same as where ``scene.cbv_slot == slot``),
  ``("agents", "vehicle_id")`` ``[n]`` (the Scene's ``agent_id``, -1 if empty), and the step's info flags
  ``("agents", "collision" | "offroad")`` ``[n, 1]`` bool and ``("agents", "distance")`` ``[n, 1]`` metres
  travelled during the step by the slot's CBV (all zero after a reset);
- action: ``("agents", "action")`` ``[n, T, 6]`` float32, ignored for empty slots;
- reward: ``("agents", "reward")`` ``[n, 1]``: the reward model (``reward=dense`` or ``sparse``,
  ``forsim.reward``) on the executed transition, summed over the step's frames; a collision counts at the
  frame it happens, off-road at every frame spent off the road;
- done: ``("agents", "done" | "terminated" | "truncated")`` ``[n, 1]``: the slot was freed by this step
  (terminated: collision or off-road; truncated: left the AV's neighbourhood, or the episode ended while
  it was held); a freed slot is empty in the next observation and refilled on the step after. The episode
  ``"done" | "terminated" | "truncated"`` ``[1]``: terminated when the AV crashed; truncated at
  ``duration`` or when the AV reaches the end of the road.

Who drives the CBVs (``cbv_control``): ``"policy"`` (the default) as above; ``"idm"`` (``algo=idm``, the
reference row): the slots are chosen, observed and rewarded exactly as above, but no control override is
applied, so the world's own IDM/MOBIL drivers keep driving the CBVs and the action is ignored. Their rows
in the Scene still carry the CBV role and slot, so the metrics measure the same vehicles. ``"direct"``
(``algo=frea``): the action is ``("agents", "action") [n, 2]`` float32, each slot's ``(acceleration [m/s^2],
steering [rad])``, clipped to ``control_limits`` and applied unchanged at every frame of the decision step
(FREA's CARLA agent sets throttle/steer every 0.1 s tick; here the control is held for the decision period).

A per-slot done makes TorchRL's collectors call ``reset`` with ``"_reset"`` False and
``("agents", "_reset")`` True; that partial reset leaves the world as it is and returns the current
observation (TorchRL then keeps the data it already has, so the episode simply goes on).

Seeding: after ``set_seed(s)`` the full resets use highway-env seeds ``s, s + 1, s + 2, ...``, so the same
seed gives the same sequence of episodes and seed ranges (``forsim.demos.episode_seeds``) keep training and
evaluation scenarios apart.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Binary, Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from forsim.checks import check
from forsim.envs.cbv import FREE, MIN_PATH_SPEED, CBVSelector
from forsim.envs.checks import env_problems
from forsim.envs.mix import make_world
from forsim.plain import to_plain
from forsim.reward import RewardModel, transition_reward
from forsim.scene import ROLE_AV, ROLE_BACKGROUND, ROLE_CBV, ROLE_PAD, AgentFeature, Scene
from forsim.sim.pid import PIDController

# The env's multi-agent group: every CBV slot's keys live under ("agents", ...) with batch [n_cbv].
GROUP = "agents"
# Who drives the CBVs: the traffic policy's trajectories (PID-tracked), the world's own IDM/MOBIL, or the
# policy's (acceleration, steering) directly.
CBV_CONTROLS = ("policy", "idm", "direct")
PATH_STEP = 0.5  # [s] between the points of the route paths that CBV selection compares at junctions


def scene_spec(scene: Scene, n_cbv: int) -> Composite:
    """Spec of a Scene exported as a TensorDict (shapes and dtypes read from ``scene``)."""
    td = scene.to_tensordict()
    n_lanes = scene.lane_valid.shape[-1]
    bounds = {
        "role": (ROLE_PAD, max(ROLE_AV, ROLE_CBV, ROLE_BACKGROUND)),
        "cbv_slot": (-1, n_cbv - 1),
        "lane_left": (-1, n_lanes - 1),
        "lane_right": (-1, n_lanes - 1),
        "lane_successor": (-1, n_lanes - 1),
        "lane_branches": (-1, n_lanes - 1),
        "agent_route": (-1, n_lanes - 1),
    }
    specs = {}
    for key, value in td.items():
        if value.dtype == torch.bool:
            specs[key] = Binary(shape=value.shape, dtype=torch.bool)
        elif key in bounds:
            specs[key] = Bounded(*bounds[key], shape=value.shape, dtype=value.dtype)
        else:
            specs[key] = Unbounded(shape=value.shape, dtype=value.dtype)
    return Composite(specs, shape=())


def make_env(cfg: Any, reward: Any = None, **kwargs) -> TrafficEnv:
    """``TrafficEnv`` from a composed run config: ``cfg.env`` with ``T = cfg.model.horizon``, the run's seed,
    the reward model ``reward`` (a reward config or ``RewardModel``; default ``cfg.reward``) and who drives
    the CBVs (``cfg.algo.cbv_control``; an algo that does not say: the policy) with, for direct control,
    ``cfg.algo.control_limits`` (``acceleration`` [m/s^2], ``steering`` [rad])."""
    from hydra.utils import instantiate

    return instantiate(cfg.env, **env_args(cfg, reward, **kwargs), _convert_="all")


def env_args(cfg: Any, reward: Any = None, **kwargs) -> dict:
    """The arguments :func:`make_env` adds to ``cfg.env``'s keys (and ``forsim.envs.batched.make_batched_env``)."""
    from hydra.utils import instantiate
    from omegaconf import OmegaConf

    reward = cfg.get("reward") if reward is None else reward
    if reward is not None and not isinstance(reward, RewardModel):
        reward = instantiate(reward)
    args = {"horizon": int(cfg.model.horizon), "seed": int(cfg.get("seed", 0)), "reward": reward,
            "cbv_control": OmegaConf.select(cfg, "algo.cbv_control", default="policy")}
    limits = OmegaConf.select(cfg, "algo.control_limits", default=None)
    if limits is not None:
        args["control_limits"] = (float(limits.acceleration), float(limits.steering))
    args.update(kwargs)
    return args


class TrafficEnv(EnvBase):
    """highway-env with PID-tracked CBVs; see the module docstring for keys and semantics.

    Args (the keys of ``cfg.env``, plus): ``horizon`` T, trajectory points per action;
    ``reward``: the ``forsim.reward.RewardModel`` of the per-slot reward;
    ``seed``: initial seed of the episode-seed generator; ``pid``: a ``PIDController`` (RIFT gains);
    ``cbv_control``: ``"policy"``, ``"idm"`` or ``"direct"`` (module docstring); ``control_limits``:
    ``(acceleration [m/s^2], steering [rad])`` bounds of a direct action; ``cbv_routes``: choose CBVs by
    conflicts along the vehicles' routes too (junctions; ``forsim.envs.cbv``); ``mix``, ``scenarios``:
    ``env=mix``'s weights and scenario configs (``forsim.envs.mix``: each episode's scenario is drawn by its
    seed; ``duration`` None then leaves each scenario its own).
    ``highway``, ``scene`` and ``reward`` have no defaults: :func:`make_env` takes them from the run config.
    """

    def __init__(
        self,
        *,
        scene: Mapping,
        highway: Mapping | None = None,
        reward: RewardModel,
        scenario: str = "highway",
        dt: float = 0.1,
        decision_period: float = 0.5,
        duration: float | None = 40.0,
        n_cbv: int = 2,
        cbv_radius: float = 60.0,
        cbv_release_radius: float = 80.0,
        horizon: int = 40,
        seed: int = 0,
        name: str | None = None,
        pid: PIDController | None = None,
        cbv_control: str = "policy",
        control_limits: tuple[float, float] = (3.0, 0.3),
        cbv_routes: bool = False,
        mix: Mapping | None = None,
        scenarios: Mapping | None = None,
    ):
        check(env_problems(dict(dt=dt, decision_period=decision_period, duration=duration, n_cbv=n_cbv,
                                cbv_radius=cbv_radius, cbv_release_radius=cbv_release_radius, scene=scene, mix=mix,
                                scenarios=scenarios)))
        super().__init__(batch_size=torch.Size([]))
        if horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {horizon}")
        if cbv_control not in CBV_CONTROLS:
            raise ValueError(f"cbv_control={cbv_control!r}: one of {CBV_CONTROLS}")
        self.cbv_control = cbv_control
        self.control_limits = torch.tensor([float(x) for x in control_limits], dtype=torch.float64)
        self.name = name or scenario
        self.env_cfg = {
            "name": self.name, "scenario": scenario, "dt": dt, "decision_period": decision_period,
            "duration": duration, "n_cbv": n_cbv, "cbv_routes": bool(cbv_routes), "highway": to_plain(highway or {}),
            "scene": to_plain(scene),
        }
        if mix is not None:
            self.env_cfg.update(mix=to_plain(mix), scenarios=to_plain(scenarios))
        self.n_cbv, self.horizon, self.dt = int(n_cbv), int(horizon), float(dt)
        self.reward_model = reward
        self.world = make_world(self.env_cfg, duration=duration)
        self.frames = self.world.frames_per_decision
        self.selector = CBVSelector(self.n_cbv, float(cbv_radius), float(cbv_release_radius))
        self.pid = pid or PIDController()
        self._ctrl = self.pid.init_state((self.n_cbv,), dtype=torch.float64)
        self._last: TensorDictBase | None = None
        self.episode_seed: int | None = None  # highway-env seed of the current episode
        self._set_seed(seed)
        self.scene_time = 0.0  # seconds spent in the Scene export, for the benchmark
        self._make_specs(self.world.reset(0))

    # --- specs ---------------------------------------------------------------------------------------

    def _make_specs(self, first: Scene) -> None:
        n, T = self.n_cbv, self.horizon
        n_agents = first.role.shape[-1]
        flag = Binary(shape=(n, 1), dtype=torch.bool)
        self.observation_spec = Composite(
            scene=scene_spec(first, n),
            agents=Composite(
                mask=Binary(shape=(n,), dtype=torch.bool),
                agent_index=Bounded(-1, n_agents - 1, shape=(n,), dtype=torch.int64),
                vehicle_id=Unbounded(shape=(n,), dtype=torch.int64),
                collision=flag.clone(),
                offroad=flag.clone(),
                distance=Unbounded(shape=(n, 1), dtype=torch.float32),
                shape=(n,),
            ),
        )
        if self.cbv_control == "direct":
            limits = self.control_limits.float().expand(n, 2)
            action = Bounded(-limits, limits, shape=(n, 2), dtype=torch.float32)
        else:
            action = Unbounded(shape=(n, T, 6), dtype=torch.float32)
        self.action_spec = Composite(agents=Composite(action=action, shape=(n,)))
        self.reward_spec = Composite(
            agents=Composite(reward=Unbounded(shape=(n, 1), dtype=torch.float32), shape=(n,))
        )
        episode = Categorical(2, shape=(1,), dtype=torch.bool)
        self.done_spec = Composite(
            done=episode.clone(), terminated=episode.clone(), truncated=episode.clone(),
            agents=Composite(done=flag.clone(), terminated=flag.clone(), truncated=flag.clone(), shape=(n,)),
        )

    # --- seeding / reset -----------------------------------------------------------------------------

    def _set_seed(self, seed: int | None) -> None:
        self._next_seed = int(seed or 0)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        if self._last is not None and _only_slots_reset(tensordict):
            out = self._last.clone()
            for key in ("done", "terminated", "truncated"):
                out.get((GROUP, key)).zero_()
            return out
        self.episode_seed = self._next_seed
        self._next_seed += 1
        self.world.reset(self.episode_seed)
        self.selector.reset()
        self._ctrl.turn_errors.zero_()
        self._ctrl.speed_errors.zero_()
        self._select(release=False)
        zero_flag = torch.zeros(self.n_cbv, 1, dtype=torch.bool)
        out = self._observe(zero_flag, zero_flag, torch.zeros(self.n_cbv, 1))
        out.update(dones(torch.zeros(1, dtype=torch.bool), torch.zeros(1, dtype=torch.bool), zero_flag, zero_flag))
        self._last = out
        return out.clone()

    # --- step ----------------------------------------------------------------------------------------

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        world, n = self.world, self.n_cbv
        slots = self.selector.slots.copy()
        active = np.flatnonzero(slots != FREE)
        by_id = dict(zip(world.ids().tolist(), world.vehicles, strict=True))
        cbvs = [by_id[int(slots[k])] for k in active]
        plan = tensordict.get((GROUP, "action"))[torch.as_tensor(active)].to(torch.float64)
        ctrl = self._ctrl[torch.as_tensor(active)]

        distance = np.zeros(n)
        offroad = np.zeros(n, bool)
        # Per frame, for the reward of the executed transition: CBV states [frames + 1, a, 4], crash
        # events and off-road flags [frames, a].
        states, crash_event, off_frame = [], np.zeros((self.frames, len(cbvs)), bool), []
        for frame in range(self.frames):
            if len(cbvs):
                before = np.array([v.position for v in cbvs])
                crashed_before = np.array([v.crashed for v in cbvs], bool)
                state = torch.from_numpy(
                    np.array([(v.position[0], v.position[1], v.heading, v.speed) for v in cbvs])
                )
                states.append(state)
                if self.cbv_control == "policy":
                    acc, steer, ctrl = self.pid(state, plan, frame, ctrl, self.dt)
                elif self.cbv_control == "direct":
                    limits = self.control_limits
                    acc, steer = torch.maximum(torch.minimum(plan, limits), -limits).unbind(-1)
                if self.cbv_control != "idm":
                    world.step_frame(dict(zip(slots[active].tolist(), zip(acc.tolist(), steer.tolist(), strict=True),
                                              strict=True)))
                else:
                    world.step_frame()  # no override: the CBVs' own IDM/MOBIL drive them
                distance[active] += np.linalg.norm(np.array([v.position for v in cbvs]) - before, axis=-1)
                off_now = ~np.array([v.on_road for v in cbvs], bool)
                offroad[active] |= off_now
                off_frame.append(off_now)
                crash_event[frame] = np.array([v.crashed for v in cbvs], bool) & ~crashed_before
            else:
                world.step_frame()
        if len(cbvs):
            states.append(torch.from_numpy(
                np.array([(v.position[0], v.position[1], v.heading, v.speed) for v in cbvs])))
        if len(cbvs):
            self._ctrl[torch.as_tensor(active)] = ctrl
        collision = np.zeros(n, bool)
        collision[active] = [v.crashed for v in cbvs]

        av_crashed = bool(world.av.crashed)
        episode_done = world.done
        freed = self._select(release=True)
        terminated = freed & (collision | offroad)
        truncated = freed & ~terminated
        if episode_done:
            truncated |= (slots != FREE) & ~terminated

        col = torch.from_numpy(collision[:, None])
        off = torch.from_numpy(offroad[:, None])
        out = self._observe(col, off, torch.from_numpy(distance[:, None].astype(np.float32)))
        reward = torch.zeros(n, 1)
        if len(cbvs):
            # The reward model on the executed transition, frame by frame, summed over the step.
            frames = torch.stack(states, dim=1).float()  # [a, frames + 1, 4]
            per_frame = transition_reward(
                self.reward_model, Scene.from_tensordict(out["scene"]), frames,
                torch.from_numpy(crash_event.T.copy()), torch.from_numpy(np.stack(off_frame, 1)), self.dt)
            reward[torch.as_tensor(active), 0] = per_frame.sum(-1)
        out.set((GROUP, "reward"), reward)
        out.update(
            dones(
                torch.tensor([av_crashed]),
                torch.tensor([episode_done and not av_crashed]),
                torch.from_numpy(terminated[:, None]),
                torch.from_numpy(truncated[:, None]),
            )
        )
        self._last = out.exclude((GROUP, "reward"))
        return out

    # --- CBV slots and observation -------------------------------------------------------------------

    def _select(self, release: bool) -> np.ndarray:
        """Release finished CBVs (if ``release``), then fill the other free slots; returns the freed ones."""
        world = self.world
        ids, rows = world.state()
        crashed, on_road = world.crashed(), world.on_road()
        xy = rows[:, [AgentFeature.X, AgentFeature.Y]].astype(np.float64)
        yaw, speed = rows[:, AgentFeature.YAW], rows[:, AgentFeature.SPEED]
        vel = speed[:, None] * np.stack([np.cos(yaw), np.sin(yaw)], -1)
        av = int(np.flatnonzero(ids == 0)[0])
        freed = np.zeros(self.n_cbv, bool)
        if release:
            freed = self.selector.release(xy[av], ids, xy, crashed, ~on_road)
        before = self.selector.slots.copy()
        lane = world.av.lane
        ref_yaw = lane.heading_at(lane.local_coordinates(world.av.position)[0])
        available = (ids != 0) & ~crashed & on_road
        paths = None
        if world.cbv_routes:  # junctions: conflicts along the vehicles' routes (forsim.envs.cbv)
            paths = world.route_paths(ids, self.selector.horizon, PATH_STEP, MIN_PATH_SPEED)
        slots = self.selector.fill(xy[av], ref_yaw, vel[av], ids, xy, vel, available, skip=freed, paths=paths,
                                   av_path=None if paths is None else paths[av], path_step=PATH_STEP)
        self._ctrl = self.pid.reset(self._ctrl, torch.from_numpy(slots != before))  # a new vehicle: a fresh controller
        # A released CBV gets no override in the next frame: World.step_frame hands it back to its IDM,
        # re-targeting the lane it is in.
        return freed

    def _observe(self, collision: torch.Tensor, offroad: torch.Tensor, distance: torch.Tensor) -> TensorDict:
        slots = self.selector.slots
        held = slots != FREE
        t0 = time.perf_counter()
        scene = self.world.scene({int(v): k for k, v in enumerate(slots) if v != FREE})
        self.scene_time += time.perf_counter() - t0
        cbv_slot = scene.cbv_slot.numpy()
        agent_index = np.full(self.n_cbv, -1, np.int64)
        rows = np.flatnonzero(cbv_slot >= 0)
        agent_index[cbv_slot[rows]] = rows
        agents = TensorDict(
            mask=torch.from_numpy(held.copy()),
            agent_index=torch.from_numpy(agent_index),
            vehicle_id=torch.from_numpy(np.where(held, slots, -1)),
            collision=collision,
            offroad=offroad,
            distance=distance,
            batch_size=(self.n_cbv,),
        )
        return TensorDict(scene=scene.to_tensordict(), agents=agents, batch_size=())


def dones(done_t, done_tr, slot_t, slot_tr) -> TensorDict:
    """Done entries from terminated/truncated flags: episode ``[*E, 1]``, slots ``[*E, n, 1]`` (``*E``: none for
    ``TrafficEnv``, the world dim for ``BatchedTrafficEnv``)."""
    return TensorDict(
        done=done_t | done_tr, terminated=done_t, truncated=done_tr,
        agents=TensorDict(done=slot_t | slot_tr, terminated=slot_t, truncated=slot_tr, batch_size=slot_t.shape[:-1]),
        batch_size=done_t.shape[:-1],
    )


def _only_slots_reset(tensordict: TensorDictBase | None) -> bool:
    """True for a reset call that only asks to clear per-slot dones (the episode goes on)."""
    if tensordict is None:
        return False
    root = tensordict.get("_reset", None)
    if root is not None:
        return not bool(root.any())
    return tensordict.get((GROUP, "_reset"), None) is not None


def constant_velocity_action(tensordict: TensorDictBase, horizon: int, dt: float = 0.1) -> torch.Tensor:
    """A simple CBV plan: each slot's CBV keeps its current speed and heading.

    Args:
        tensordict: an observation of ``TrafficEnv`` (``"scene"``, ``("agents", "agent_index")``).
    Returns:
        ``[n, T, 6]`` world-frame trajectories (zeros for empty slots).
    """
    agents = tensordict.get(("scene", "agents"))[..., -1, :]  # [N, F]
    index = tensordict.get((GROUP, "agent_index"))
    cur = agents[index.clamp(min=0)]  # [n, F]
    t = dt * torch.arange(1, horizon + 1, dtype=cur.dtype)
    cos, sin = torch.cos(cur[:, AgentFeature.YAW]), torch.sin(cur[:, AgentFeature.YAW])
    v = cur[:, AgentFeature.SPEED]
    x = cur[:, AgentFeature.X, None] + (v * cos)[:, None] * t
    y = cur[:, AgentFeature.Y, None] + (v * sin)[:, None] * t
    ones = torch.ones_like(x)
    plan = torch.stack([x, y, cos[:, None] * ones, sin[:, None] * ones, (v * cos)[:, None] * ones,
                        (v * sin)[:, None] * ones], dim=-1)
    return plan * (index >= 0)[:, None, None]
