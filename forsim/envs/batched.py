"""The real traffic world as a TorchRL multi-agent environment: ``BatchedTrafficEnv``, ``E`` worlds, batch ``[E]``.

The world is a :class:`forsim.envs.worlds.Worlds`: :class:`forsim.envs.torch_world.TorchWorld` (``world=torch``,
highway-env's IDM + MOBIL as one batched tensor program) or :class:`forsim.envs.worlds.HighwayEnvWorlds`
(``world=highway_env``, ``E`` highway-env worlds stepped in turn, the reference). The AV and the background traffic
drive themselves; up to ``n_cbv`` critical background vehicles per world (CBVs, chosen by
:class:`forsim.envs.cbv.CBVSelector`; at junctions along the vehicles' routes) are driven by the traffic policy:
each decision step (``decision_period``, 5 frames at 10 Hz by default) the policy gives every CBV slot a world-frame
trajectory ``[T, 6]`` (``[x, y, cos, sin, vx, vy]``, point k due (k+1) dt after the decision), which the batched
PID (``forsim.sim.pid``) tracks at every frame.

Keys (``n`` = ``n_cbv`` slots, all per-slot entries under the group ``"agents"``, batch ``[E, n]``):

- observation: ``"scene"`` (the exported ``forsim.scene.Scene`` as a nested TensorDict, batch ``[E]``),
  ``("agents", "mask")`` ``[E, n]`` bool (slot holds a CBV), ``("agents", "agent_index")`` ``[E, n]`` (row of the
  slot's CBV in the Scene's agents, -1 if empty; the same as where ``scene.cbv_slot == slot``),
  ``("agents", "vehicle_id")`` ``[E, n]`` (the Scene's ``agent_id``, -1 if empty), and the step's info flags
  ``("agents", "collision" | "offroad")`` ``[E, n, 1]`` bool and ``("agents", "distance")`` ``[E, n, 1]`` metres
  travelled during the step by the slot's CBV (all zero after a reset);
- action: ``("agents", "action")`` ``[E, n, T, 6]`` float32, ignored for empty slots;
- reward: ``("agents", "reward")`` ``[E, n, 1]``: the reward model (``reward=dense`` or ``sparse``,
  ``forsim.reward``) on the executed transition, summed over the step's frames; a collision counts at the
  frame it happens, off-road at every frame spent off the road;
- done: ``("agents", "done" | "terminated" | "truncated")`` ``[E, n, 1]``: the slot was freed by this step
  (terminated: collision or off-road; truncated: left the AV's neighbourhood, or the episode ended while
  it was held); a freed slot is empty in the next observation and refilled on the step after. The episode's
  ``"done" | "terminated" | "truncated"`` ``[E, 1]``: terminated when the AV crashed; truncated at
  ``duration`` or when the AV reaches the end of the road.

Who drives the CBVs (``cbv_control``): ``"policy"`` (the default) as above; ``"idm"`` (``algo=idm``, the
reference row): the slots are chosen, observed and rewarded exactly as above, but no control override is
applied, so the world's own IDM/MOBIL drivers keep driving the CBVs and the action is ignored. Their rows
in the Scene still carry the CBV role and slot, so the metrics measure the same vehicles. ``"direct"``
(``algo=frea``): the action is ``("agents", "action") [E, n, 2]`` float32, each slot's ``(acceleration
[m/s^2], steering [rad])``, clipped to ``control_limits`` and applied unchanged at every frame of the decision
step (FREA's CARLA agent sets throttle/steer every 0.1 s tick; here the control is held for the decision period).

Episodes end world by world: a reset with ``"_reset" [E, 1]`` starts new episodes in those worlds only (the next
seeds of the env's seed counter, in world order). A per-slot done makes TorchRL's collectors call ``reset`` with
only ``("agents", "_reset")`` set: that leaves every world as it is and returns the current observation (TorchRL
keeps the data it already has, so the episodes simply go on). ``reset_worlds`` / ``start`` start chosen worlds on
chosen seeds (the evaluation's episodes). After a step, ``frame_on_road [E, frames, V]`` holds every vehicle's
``Vehicle.on_road`` (on its current lane, highway-env's) at each of the step's frames.

Seeding: after ``set_seed(s)`` the full resets use highway-env seeds ``s, s + 1, s + 2, ...`` (in world order),
so the same seed gives the same sequence of episodes and seed ranges (``forsim.demos.episode_seeds``) keep
training and evaluation scenarios apart.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Binary, Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from forsim.checks import check
from forsim.envs.cbv import FREE, MIN_PATH_SPEED, CBVSelector
from forsim.envs.checks import env_problems, torch_world_problems
from forsim.envs.torch_world import TorchWorld
from forsim.envs.worlds import Worlds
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


def make_batched_env(cfg, batch: int | None = None, world: str | None = None, **kwargs) -> BatchedTrafficEnv:
    """``BatchedTrafficEnv`` from a composed run config: ``cfg.env``'s keys and :func:`env_args` (``kwargs`` override
    them), ``batch`` worlds on ``cfg.device``, stepped by ``world`` (default ``cfg.world.name``): on ``"torch"`` a
    ``TorchWorld`` (default ``cfg.world.batch`` worlds, of ``cfg.world.dtype``); on ``"highway_env"`` as many
    highway-env worlds stepped in turn (``forsim.envs.worlds.HighwayEnvWorlds``, the reference; default one)."""
    from omegaconf import OmegaConf

    from forsim.envs.torch_world import DTYPES

    keys = OmegaConf.to_container(cfg.env, resolve=True)
    for hydra_key in ("_target_", "_recursive_"):
        keys.pop(hydra_key, None)
    keys.update(env_args(cfg, **kwargs))
    device = str(cfg.get("device", "cpu"))
    world = OmegaConf.select(cfg, "world.name") if world is None else world
    if world == "highway_env":
        from forsim.envs.worlds import HighwayEnvWorlds

        E = 1 if batch is None else int(batch)
        worlds = HighwayEnvWorlds(cfg.env, batch=E, duration=keys.get("duration"), device=device)
        return BatchedTrafficEnv(**keys, batch=E, device=device, dtype=worlds.dtype, world=worlds)
    check(torch_world_problems(cfg.world))
    return BatchedTrafficEnv(**keys, batch=int(cfg.world.batch if batch is None else batch), device=device,
                             dtype=DTYPES[cfg.world.dtype])


def env_args(cfg: Any, reward: Any = None, **kwargs) -> dict:
    """The arguments :func:`make_batched_env` adds to ``cfg.env``'s keys."""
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


class BatchedTrafficEnv(EnvBase):
    """``E`` worlds with PID-tracked or directly driven CBVs; see the module docstring for keys and semantics.

    Args (the keys of ``cfg.env``, plus): ``horizon`` T, trajectory points per action; ``reward``: the
    ``forsim.reward.RewardModel`` of the per-slot reward; ``seed``: the first seed of the episode-seed counter;
    ``pid``: a ``PIDController`` (RIFT gains); ``cbv_control``: ``"policy"``, ``"idm"`` or ``"direct"`` (module
    docstring); ``control_limits``: ``(acceleration [m/s^2], steering [rad])`` bounds of a direct action;
    ``cbv_routes``: choose CBVs by conflicts along the vehicles' routes too (junctions; ``forsim.envs.cbv``);
    ``mix``, ``scenarios``: ``env=mix``'s weights and scenario configs (``forsim.envs.mix``: each episode's
    scenario is drawn by its seed; ``duration`` None then leaves each scenario its own); ``batch`` E; ``device``;
    ``dtype``: the torch world's precision; ``world``: the :class:`forsim.envs.worlds.Worlds` to step (default a
    ``TorchWorld`` of ``E`` worlds, which refuses the scenarios it does not model).
    ``highway``, ``scene`` and ``reward`` have no defaults: :func:`make_batched_env` takes them from the run config.
    """

    def __init__(self, *, scene: Mapping, highway: Mapping | None = None, reward: RewardModel, batch: int = 16,
                 scenario: str = "highway", dt: float = 0.1, decision_period: float = 0.5,
                 duration: float | None = 40.0, n_cbv: int = 2, cbv_radius: float = 60.0,
                 cbv_release_radius: float = 80.0, horizon: int = 40, seed: int = 0, name: str | None = None,
                 pid: PIDController | None = None, cbv_control: str = "policy",
                 control_limits: tuple[float, float] = (3.0, 0.3), cbv_routes: bool = False,
                 mix: Mapping | None = None, scenarios: Mapping | None = None, device: str | torch.device = "cpu",
                 dtype: torch.dtype = torch.float32, world: Worlds | None = None):
        self._args = {k: v for k, v in locals().items() if k not in ("self", "__class__", "batch", "world")}
        check(env_problems(dict(dt=dt, decision_period=decision_period, duration=duration, n_cbv=n_cbv,
                                cbv_radius=cbv_radius, cbv_release_radius=cbv_release_radius, scene=scene, mix=mix,
                                scenarios=scenarios)))
        super().__init__(batch_size=torch.Size([batch]), device=device)
        if cbv_control not in CBV_CONTROLS:
            raise ValueError(f"cbv_control={cbv_control!r}: one of {CBV_CONTROLS}")
        self.cbv_control, self.name, self.cbv_routes = cbv_control, name or scenario, bool(cbv_routes)
        self.control_limits = torch.tensor([float(x) for x in control_limits], dtype=dtype, device=device)
        env_cfg = {"name": self.name, "scenario": scenario, "dt": dt, "decision_period": decision_period,
                   "duration": duration, "highway": to_plain(highway or {}), "scene": to_plain(scene),
                   "cbv_routes": bool(cbv_routes)}
        if mix is not None:  # env=mix: each world plays the scenario its episode's seed draws (forsim.envs.mix)
            env_cfg.update(mix=to_plain(mix), scenarios=to_plain(scenarios))
        self.env_cfg = {**env_cfg, "n_cbv": int(n_cbv)}  # the real domain's config (a forsim.envs.world.World's)
        self.E, self.n_cbv, self.horizon, self.dt = int(batch), int(n_cbv), int(horizon), float(dt)
        self.reward_model = reward
        if world is not None and world.E != self.E:
            raise ValueError(f"world of {world.E} worlds for batch={self.E}")
        self.world = world or TorchWorld(env_cfg, batch=self.E, device=device, dtype=dtype)
        self.frames = self.world.frames_per_decision
        self.selector = CBVSelector(self.E, self.n_cbv, float(cbv_radius), float(cbv_release_radius), device=device)
        self.pid = pid or PIDController()
        self._ctrl = self.pid.init_state((self.E, self.n_cbv), dtype=dtype, device=device)
        self._next_seed = int(seed)
        self._last: TensorDictBase | None = None
        self._carry_on = False
        if world is None or bool((self.world.seeds < 0).all()):  # a world with no episode yet starts seeds 0, 1, ...
            self.world.reset(list(range(self.E)))
        self._make_specs(self.world.scene(self.selector.slots))

    def clone(self, index: Sequence[int] | torch.Tensor) -> BatchedTrafficEnv:
        """A new env of ``len(index)`` worlds, world ``i`` a copy of world ``index[i]`` (repeats allowed) as it is
        now: the world's state (:meth:`TorchWorld.clone`), the CBV slots, their PID windows and the last
        observation. Stepped with the same actions, a copy follows its original bit for bit (tested); episodes the
        copy starts take the seeds after this env's next one."""
        index = torch.as_tensor(index, dtype=torch.int64, device=self.device).reshape(-1)
        new = BatchedTrafficEnv(**self._args, batch=len(index), world=self.world.clone(index))
        new.selector.slots = self.selector.slots[index]
        new._ctrl = self._ctrl[index]
        new._last = None if self._last is None else self._last[index]
        new._next_seed = self._next_seed
        return new

    # --- running episodes across collectors (forsim.finetune, collection=continuous) ---------------------

    def episodes_state(self) -> dict:
        """The worlds' running episodes as copies of tensors: the world's state and history, the drivers', the CBV
        slots, their PID windows, the last observation and the seed counter. :meth:`load_episodes_state` on an env
        of the same config makes it step on bit for bit as this one would (tested): a fine-tuning checkpoint keeps
        its collector's episodes with it."""
        w = self.world
        state = {f"world.{n}": getattr(w, n).clone() for n in (*w.STATE, *w.HISTORY)}
        if w.drivers is not None:
            state.update({f"drivers.{n}": getattr(w.drivers, n).clone() for n in w.drivers.STATE})
        state["world.host"] = w.host_state()  # the intersection's generators (its arrivals), the domain's
        state.update(slots=self.selector.slots.clone(), ctrl=self._ctrl.clone(), next_seed=self._next_seed,
                     last=None if self._last is None else self._last.clone())
        return state

    def load_episodes_state(self, state: Mapping) -> None:
        """Make this env's worlds those of :meth:`episodes_state` ``state`` (from an env of the same config and
        batch); the next reset without ``"_reset"`` goes on with them (:meth:`carry_on`)."""
        if tuple(state["slots"].shape) != tuple(self.selector.slots.shape):
            raise ValueError(f"episodes of {tuple(state['slots'].shape)} worlds x CBV slots cannot be loaded into "
                             f"an env of {tuple(self.selector.slots.shape)}: the checkpoint is of another batch")
        w = self.world
        for name in (*w.STATE, *w.HISTORY):
            setattr(w, name, state[f"world.{name}"].clone().to(self.device))
        if w.drivers is not None:
            for name in w.drivers.STATE:
                setattr(w.drivers, name, state[f"drivers.{name}"].clone().to(self.device))
        w.load_host_state(state["world.host"])
        self.selector.slots = state["slots"].clone().to(self.device)
        self._ctrl = state["ctrl"].clone().to(self.device)
        self._next_seed = int(state["next_seed"])
        self._last = None if state["last"] is None else state["last"].clone().to(self.device)
        self.carry_on()

    def carry_on(self) -> None:
        """Let the next full reset (one without ``"_reset"``, e.g. a new ``Collector``'s) return the worlds as they
        are, their episodes going on, instead of starting new ones; once. Nothing to carry on (no episode yet): a
        reset as usual."""
        self._carry_on = self._last is not None

    # --- specs ---------------------------------------------------------------------------------------

    def _make_specs(self, first: Scene) -> None:
        E, n, T = self.E, self.n_cbv, self.horizon
        n_agents = first.role.shape[-1]
        flag = Binary(shape=(E, n, 1), dtype=torch.bool)
        self.observation_spec = Composite(
            scene=_batched(scene_spec(first[0], n), E),
            agents=Composite(
                mask=Binary(shape=(E, n), dtype=torch.bool),
                agent_index=Bounded(-1, n_agents - 1, shape=(E, n), dtype=torch.int64),
                vehicle_id=Unbounded(shape=(E, n), dtype=torch.int64),
                collision=flag.clone(), offroad=flag.clone(),
                distance=Unbounded(shape=(E, n, 1), dtype=torch.float32),
                shape=(E, n),
            ),
            shape=(E,),
        )
        if self.cbv_control == "direct":
            limits = self.control_limits.float().expand(E, n, 2)
            action = Bounded(-limits, limits, shape=(E, n, 2), dtype=torch.float32)
        else:
            action = Unbounded(shape=(E, n, T, 6), dtype=torch.float32)
        self.action_spec = Composite(agents=Composite(action=action, shape=(E, n)), shape=(E,))
        self.reward_spec = Composite(
            agents=Composite(reward=Unbounded(shape=(E, n, 1), dtype=torch.float32), shape=(E, n)), shape=(E,))
        episode = Categorical(2, shape=(E, 1), dtype=torch.bool)
        self.done_spec = Composite(
            done=episode.clone(), terminated=episode.clone(), truncated=episode.clone(),
            agents=Composite(done=flag.clone(), terminated=flag.clone(), truncated=flag.clone(), shape=(E, n)),
            shape=(E,),
        )

    # --- seeding / reset -----------------------------------------------------------------------------

    def _set_seed(self, seed: int | None) -> None:
        self._next_seed = int(seed or 0)

    def reset_worlds(self, worlds: Sequence[int] | torch.Tensor, seeds: Sequence[int]) -> None:
        """Start new episodes in ``worlds`` on highway-env seeds ``seeds`` (their CBV slots emptied, then filled)."""
        worlds = torch.as_tensor(worlds, dtype=torch.int64, device=self.device).reshape(-1)
        if not len(worlds):
            return
        self.world.reset(seeds, worlds)
        self.selector.slots[worlds] = FREE
        self._ctrl.turn_errors[worlds] = 0.0
        self._ctrl.speed_errors[worlds] = 0.0
        mask = torch.zeros(self.E, dtype=torch.bool, device=self.device)
        mask[worlds] = True
        self._select(release=False, worlds=mask)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        root = None if tensordict is None else tensordict.get("_reset", None)
        if self._carry_on and root is None:  # carry_on(): a new collector goes on with the running episodes
            self._carry_on = False
            return self._going_on(episodes_too=True)
        if self._last is not None and tensordict is not None and (root is None or not bool(root.any())):
            return self._going_on(episodes_too=False)  # only freed CBV slots: the episodes go on
        worlds = list(range(self.E)) if root is None or self._last is None \
            else root.reshape(-1).nonzero()[:, 0].tolist()
        seeds = list(range(self._next_seed, self._next_seed + len(worlds)))
        self._next_seed += len(worlds)
        return self.start(worlds, seeds)

    def _going_on(self, episodes_too: bool) -> TensorDictBase:
        """The last observation with the CBV slots' done flags cleared (and the episodes' with ``episodes_too``): a
        reset that starts no episode."""
        out = self._last.clone()
        keys = [(GROUP, k) for k in ("done", "terminated", "truncated")]
        for key in keys + (["done", "terminated", "truncated"] if episodes_too else []):
            out.get(key).zero_()
        return out

    @property
    def next_seed(self) -> int:
        """The highway-env seed the next episode this env starts will take."""
        return self._next_seed

    def start(self, worlds: Sequence[int], seeds: Sequence[int]) -> TensorDictBase:
        """Start new episodes in ``worlds`` on highway-env seeds ``seeds``; returns every world's observation
        (the other worlds' last one, as they left it)."""
        self.reset_worlds(worlds, seeds)
        zero = torch.zeros(self.E, self.n_cbv, 1, dtype=torch.bool, device=self.device)
        out = self._observe(zero, zero, torch.zeros(self.E, self.n_cbv, 1, device=self.device))
        no = torch.zeros(self.E, 1, dtype=torch.bool, device=self.device)
        out.update(dones(no, no, zero, zero))
        if self._last is not None and len(worlds) < self.E:  # the other worlds keep their last observation
            keep = torch.ones(self.E, dtype=torch.bool, device=self.device)
            keep[list(worlds)] = False
            out[keep] = self._last[keep]
        self._last = out
        return out.clone()

    # --- step ----------------------------------------------------------------------------------------

    def _cbv_states(self) -> torch.Tensor:
        """``[E, n, 4]`` each CBV slot's vehicle (x, y, yaw, speed) (slot 0's, the AV's, where empty)."""
        t, slot = self.world.traffic, self.selector.slots.clamp(min=0)
        return torch.stack([getattr(t, k).gather(1, slot) for k in ("x", "y", "yaw", "speed")], -1)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        world, E, n = self.world, self.E, self.n_cbv
        slots = self.selector.slots.clone()
        held = slots != FREE
        plan = tensordict.get((GROUP, "action")).to(world.dtype)
        override = torch.zeros(E, world.capacity, dtype=torch.bool, device=self.device)
        if self.cbv_control != "idm":
            override.scatter_(1, torch.where(held, slots, 0), held)
            override[:, 0] = False  # the scatter of empty slots lands on the AV's column: never override it
        distance = torch.zeros(E, n, device=self.device, dtype=world.dtype)
        offroad = torch.zeros(E, n, dtype=torch.bool, device=self.device)
        states, crash_events, off_frames, on_road = [self._cbv_states()], [], [], []
        ctrl = self._ctrl
        if self.cbv_control == "direct":  # one command, clipped, held over the step's frames
            a, s = torch.maximum(torch.minimum(plan, self.control_limits), -self.control_limits).unbind(-1)
        for frame in range(self.frames):
            crashed_before = world.traffic.crashed.gather(1, slots.clamp(min=0))
            acc = torch.zeros(E, world.capacity, dtype=world.dtype, device=self.device)
            steer = torch.zeros_like(acc)
            if self.cbv_control == "policy":
                a, s, ctrl = self.pid(states[-1], plan, frame, ctrl, self.dt)
            if self.cbv_control != "idm":
                acc.scatter_(1, slots.clamp(min=0), torch.where(held, a, 0.0))
                steer.scatter_(1, slots.clamp(min=0), torch.where(held, s, 0.0))
            world.step_frame(acc, steer, override)
            states.append(self._cbv_states())
            distance += torch.where(held, (states[-1][..., :2] - states[-2][..., :2]).norm(dim=-1), 0.0)
            on_road.append(world.on_road())
            off_now = ~on_road[-1].gather(1, slots.clamp(min=0)) & held
            offroad |= off_now
            off_frames.append(off_now)
            crash_events.append(world.traffic.crashed.gather(1, slots.clamp(min=0)) & ~crashed_before & held)
        self._ctrl[held] = ctrl[held]  # the slots that drove keep their controller's new errors
        self.frame_on_road = torch.stack(on_road, 1)  # [E, frames, V]: the evaluation log's on_road
        collision = world.traffic.crashed.gather(1, slots.clamp(min=0)) & held
        av_crashed = world.traffic.crashed[:, 0]
        episode_done = world.done
        freed = self._select(release=True)
        terminated = freed & (collision | offroad)
        truncated = (freed & ~terminated) | (episode_done[:, None] & held & ~terminated)

        out = self._observe(collision[..., None], offroad[..., None], distance[..., None].float())
        frames = torch.stack(states, 2).float()  # [E, n, frames + 1, 4]
        scene = Scene.from_tensordict(out["scene"]).unsqueeze(1).expand(E, n)  # each slot its world's scene
        per_frame = transition_reward(self.reward_model, scene, frames, torch.stack(crash_events, -1),
                                      torch.stack(off_frames, -1), self.dt)
        reward = torch.where(held, per_frame.sum(-1), 0.0)[..., None].float()
        out.set((GROUP, "reward"), reward)
        out.update(dones(av_crashed[:, None], (episode_done & ~av_crashed)[:, None], terminated[..., None],
                         truncated[..., None]))
        self._last = out.exclude((GROUP, "reward"))
        return out

    # --- CBV slots and observation -------------------------------------------------------------------

    def _select(self, release: bool, worlds: torch.Tensor | None = None) -> torch.Tensor:
        """Release finished CBVs (if ``release``), then fill the other free slots (of ``worlds [E]``, default all);
        returns the slots freed ``[E, n]``."""
        t = self.world.traffic
        xy = t.xy
        on_road = self.world.on_road()
        freed = torch.zeros(self.E, self.n_cbv, dtype=torch.bool, device=self.device)
        if release:
            freed = self.selector.release(xy, t.alive, t.crashed, ~on_road)
        before = self.selector.slots.clone()
        vel = t.speed[..., None] * torch.stack((torch.cos(t.yaw), torch.sin(t.yaw)), -1)
        ref_yaw = self.world.av_lane_heading()
        available = t.alive & ~t.crashed & on_road
        available[:, 0] = False
        skip = freed if worlds is None else freed | ~worlds[:, None]
        routes = self.world.cbv_routes()  # [E]: the worlds whose scenario picks CBVs along the routes
        paths = self.world.route_paths(self.selector.horizon, PATH_STEP, MIN_PATH_SPEED) if bool(routes.any()) \
            else None
        slots = self.selector.fill(xy, vel, ref_yaw, available, skip, paths, routes=routes)
        self._ctrl = self.pid.reset(self._ctrl, slots != before)  # a new vehicle in a slot: a fresh controller
        return freed

    def _observe(self, collision: torch.Tensor, offroad: torch.Tensor, distance: torch.Tensor) -> TensorDict:
        slots = self.selector.slots
        held = slots != FREE
        scene = self.world.scene(slots)
        agent_index = torch.full((self.E, self.n_cbv), -1, dtype=torch.int64, device=self.device)
        rows = scene.cbv_slot >= 0  # [E, Na]
        e, r = rows.nonzero(as_tuple=True)
        agent_index[e, scene.cbv_slot[e, r]] = r
        agents = TensorDict(mask=held.clone(), agent_index=agent_index, vehicle_id=torch.where(held, slots, -1),
                            collision=collision, offroad=offroad, distance=distance, batch_size=(self.E, self.n_cbv))
        return TensorDict(scene=scene.to_tensordict(), agents=agents, batch_size=(self.E,))


def _batched(spec: Composite, batch: int) -> Composite:
    """A per-world Scene spec with the world dim in front."""
    return Composite({k: _expand(v, batch) for k, v in spec.items()}, shape=(batch,))


def _expand(spec, batch: int):
    if isinstance(spec, Bounded):
        return Bounded(spec.space.low.expand(batch, *spec.shape), spec.space.high.expand(batch, *spec.shape),
                       shape=(batch, *spec.shape), dtype=spec.dtype)
    return type(spec)(shape=(batch, *spec.shape), dtype=spec.dtype)


def dones(done_t, done_tr, slot_t, slot_tr) -> TensorDict:
    """Done entries from terminated/truncated flags: episode ``[E, 1]``, slots ``[E, n, 1]``."""
    return TensorDict(
        done=done_t | done_tr, terminated=done_t, truncated=done_tr,
        agents=TensorDict(done=slot_t | slot_tr, terminated=slot_t, truncated=slot_tr, batch_size=slot_t.shape[:-1]),
        batch_size=done_t.shape[:-1],
    )


def constant_velocity_action(tensordict: TensorDictBase, horizon: int, dt: float = 0.1) -> torch.Tensor:
    """A simple CBV plan: each slot's CBV keeps its current speed and heading.

    Args:
        tensordict: an observation of ``BatchedTrafficEnv`` (``"scene"``, ``("agents", "agent_index")``), batch
            ``[E]``; horizon: T points, ``dt`` [s] apart.
    Returns:
        ``[E, n, T, 6]`` world-frame trajectories (zeros for empty slots).
    """
    agents = tensordict.get(("scene", "agents"))[..., -1, :]  # [E, Na, F]
    index = tensordict.get((GROUP, "agent_index"))  # [E, n]
    cur = agents.gather(-2, index.clamp(min=0)[..., None].expand(*index.shape, agents.shape[-1]))  # [E, n, F]
    t = dt * torch.arange(1, horizon + 1, dtype=cur.dtype, device=cur.device)
    yaw, v = cur[..., AgentFeature.YAW, None], cur[..., AgentFeature.SPEED, None]  # [E, n, 1]
    cos, sin = torch.cos(yaw).expand(*yaw.shape[:-1], horizon), torch.sin(yaw).expand(*yaw.shape[:-1], horizon)
    x = cur[..., AgentFeature.X, None] + v * cos * t
    y = cur[..., AgentFeature.Y, None] + v * sin * t
    plan = torch.stack([x, y, cos, sin, v * cos, v * sin], dim=-1)
    return plan * (index >= 0)[..., None, None]
