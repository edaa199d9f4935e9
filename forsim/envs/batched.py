"""``E`` traffic worlds as one TorchRL environment (``world=torch``): ``BatchedTrafficEnv``, batch ``[E]``.

The same keys and semantics as :class:`forsim.envs.highway.TrafficEnv` (its module docstring), with a leading
world dim: ``"scene"`` a Scene with batch ``[E]``, ``("agents", ...)`` ``[E, n]``, the episode's
``"done" | "terminated" | "truncated"`` ``[E, 1]``. The world is :class:`forsim.envs.torch_world.TorchWorld`
(highway-env's IDM + MOBIL in batched torch); CBV selection is :class:`BatchedCBVSelector` (the rules of
:mod:`forsim.envs.cbv` over every world at once; at junctions, along the vehicles' routes); the CBVs track their
plans with the same batched PID (``cbv_control="policy"``), or take the action ``("agents", "action") [E, n, 2]``
(acceleration [m/s^2], steering [rad]), clipped to ``control_limits`` and held for the decision step
(``cbv_control="direct"``, ``TrafficEnv``'s).

Episodes end world by world: a reset with ``"_reset" [E, 1]`` starts new episodes in those worlds only (the
next seeds of the env's seed counter, in world order), and one with only ``("agents", "_reset")`` set leaves
every world as it is (freed CBV slots are refilled a step later, as in ``TrafficEnv``). ``reset_worlds``
starts chosen worlds on chosen seeds (the evaluation's episodes). After a step, ``frame_on_road [E, frames, V]``
holds every vehicle's ``Vehicle.on_road`` (on its current lane, highway-env's) at each of the step's frames.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Binary, Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from forsim.checks import check
from forsim.envs.cbv import CONFLICT_RADIUS, FREE, MIN_PATH_SPEED
from forsim.envs.checks import env_problems, torch_world_problems
from forsim.envs.highway import GROUP, PATH_STEP, dones, scene_spec
from forsim.envs.torch_world import TorchWorld
from forsim.envs.worlds import Worlds
from forsim.plain import to_plain
from forsim.reward import RewardModel, transition_reward
from forsim.scene import Scene
from forsim.sim.pid import PIDController

# Who drives the CBVs on the batched world: the policy's trajectories (PID-tracked), the world's IDM/MOBIL, or a
# policy's (acceleration, steering) directly (algo=frea): forsim.envs.highway.CBV_CONTROLS, all of them.
BATCHED_CONTROLS = ("policy", "idm", "direct")


class BatchedCBVSelector:
    """:class:`forsim.envs.cbv.CBVSelector` over ``E`` worlds at once: ``slots [E, n]`` vehicle slots held, ``FREE``
    where empty. Eligibility, criticality score (at junctions: the paths' conflicts and closest approach), release
    and fill order are those of :mod:`forsim.envs.cbv` (its module docstring)."""

    def __init__(self, batch: int, n_cbv: int, radius: float, release_radius: float, lane_width: float = 4.0,
                 horizon: float = 5.0, dist_scale: float = 10.0, time_scale: float = 2.0, device="cpu"):
        if release_radius < radius:
            raise ValueError(f"cbv_release_radius ({release_radius}) must be >= cbv_radius ({radius})")
        self.n_cbv, self.radius, self.release_radius, self.lane_width = n_cbv, radius, release_radius, lane_width
        self.horizon, self.dist_scale, self.time_scale = horizon, dist_scale, time_scale
        self.slots = torch.full((batch, n_cbv), FREE, dtype=torch.int64, device=device)

    def release(self, xy: torch.Tensor, alive: torch.Tensor, crashed: torch.Tensor,
                offroad: torch.Tensor) -> torch.Tensor:
        """Free the slots whose CBV left the AV's neighbourhood (``> release_radius``), crashed, went off the road
        or vanished. ``xy [E, N, 2]`` (slot 0 the AV), the flags ``[E, N]``. Returns ``[E, n]`` bool: freed now."""
        held = self.slots != FREE
        slot = self.slots.clamp(min=0)
        far = (xy.gather(1, slot[..., None].expand(-1, -1, 2)) - xy[:, :1]).norm(dim=-1) > self.release_radius
        bad = (~alive | crashed | offroad).gather(1, slot) | far
        freed = held & bad
        self.slots[freed] = FREE
        return freed

    def fill(self, xy: torch.Tensor, vel: torch.Tensor, ref_yaw: torch.Tensor, available: torch.Tensor,
             skip: torch.Tensor, paths: torch.Tensor | None = None, path_step: float = PATH_STEP,
             routes: torch.Tensor | None = None) -> torch.Tensor:
        """Give the free slots (but ``skip [E, n]``) to the most critical eligible vehicles not yet held, lowest
        free slot first. ``xy, vel [E, N, 2]``; ``ref_yaw [E]`` the heading of the AV's lane; ``available [E, N]``
        (background, not crashed, on the road); at junctions ``paths [E, N, K, 2]`` every vehicle's path along its
        route (the AV's first), points ``path_step`` [s] apart (``TorchWorld.route_paths``), read in the worlds
        ``routes [E]`` (default all; ``env=mix``: the junctions). Returns ``slots``."""
        E, N = available.shape
        rel, rel_vel = xy - xy[:, :1], vel - vel[:, :1]
        c, s = torch.cos(ref_yaw)[:, None], torch.sin(ref_yaw)[:, None]
        lon, lat = rel[..., 0] * c + rel[..., 1] * s, -rel[..., 0] * s + rel[..., 1] * c
        same = lat.abs() < 0.5 * self.lane_width
        adjacent = ~same & (lat.abs() < 1.5 * self.lane_width)
        near = torch.hypot(lon, lat) <= self.radius
        ok = available & near & ((same & (lon > 0)) | adjacent)
        along = None if paths is None else (torch.ones_like(ref_yaw, dtype=torch.bool) if routes is None
                                            else routes)[:, None]  # [E, 1]
        if paths is not None:  # CBVSelector.fill's junction rule: routes that meet, not from behind in the AV's lane
            av_path = paths[:, :1]  # [E, 1, K, 2]
            meet = (paths[:, :, :, None] - av_path[:, :, None]).norm(dim=-1).amin((2, 3)) < CONFLICT_RADIUS
            ok |= along & available & near & ~(same & (lon <= 0)) & meet
        held = torch.zeros(E, N + 1, dtype=torch.bool, device=ok.device)
        held.scatter_(1, torch.where(self.slots >= 0, self.slots, N), True)
        ok &= ~held[:, :N]
        vv = (rel_vel * rel_vel).sum(-1)
        t_ca = (-(rel * rel_vel).sum(-1) / vv.clamp(min=1e-9)).clamp(0.0, self.horizon)
        d_ca = (rel + rel_vel * t_ca[..., None]).norm(dim=-1)
        if paths is not None:  # path_criticality: the closest approach along the paths, and its time
            gap = (paths - av_path).norm(dim=-1)  # [E, N, K]
            d_path, k = gap.min(-1)
            d_ca = torch.where(along, d_path.to(d_ca.dtype), d_ca)
            t_ca = torch.where(along, k.to(t_ca.dtype) * path_step, t_ca)
        score = torch.where(ok, torch.exp(-d_ca / self.dist_scale - t_ca / self.time_scale), -1.0)
        ranked = torch.sort(-score.double(), dim=1, stable=True).indices  # most critical first
        n_ok = ok.sum(1, keepdim=True)
        free = (self.slots == FREE) & ~skip
        rank = free.long().cumsum(1) - 1  # the r-th free slot takes the r-th candidate
        take = free & (rank < n_ok)
        chosen = ranked.gather(1, rank.clamp(min=0, max=N - 1))
        self.slots = torch.where(take, chosen, self.slots)
        return self.slots


def make_batched_env(cfg, batch: int | None = None, **kwargs) -> BatchedTrafficEnv:
    """``BatchedTrafficEnv`` from a composed run config: ``cfg.env``'s keys and ``forsim.envs.highway.env_args``,
    ``batch`` worlds on ``cfg.device``. On ``world=torch`` a ``TorchWorld`` (default ``cfg.world.batch`` worlds, of
    ``cfg.world.dtype``); on ``world=highway_env`` as many highway-env worlds stepped in turn
    (``forsim.envs.worlds.HighwayEnvWorlds``, the reference; default one)."""
    from omegaconf import OmegaConf

    from forsim.envs.highway import env_args
    from forsim.envs.torch_world import DTYPES

    keys = OmegaConf.to_container(cfg.env, resolve=True)
    for hydra_key in ("_target_", "_recursive_"):
        keys.pop(hydra_key, None)
    keys.update(env_args(cfg, **kwargs))
    device = str(cfg.get("device", "cpu"))
    if OmegaConf.select(cfg, "world.name") == "highway_env":
        from forsim.envs.worlds import HighwayEnvWorlds

        E = 1 if batch is None else int(batch)
        worlds = HighwayEnvWorlds(cfg.env, batch=E, duration=keys.get("duration"), device=device)
        return BatchedTrafficEnv(**keys, batch=E, device=device, dtype=worlds.dtype, world=worlds)
    check(torch_world_problems(cfg.world))
    return BatchedTrafficEnv(**keys, batch=int(cfg.world.batch if batch is None else batch), device=device,
                             dtype=DTYPES[cfg.world.dtype])


class BatchedTrafficEnv(EnvBase):
    """``E`` worlds with PID-tracked or directly driven CBVs (module docstring). Args: those of ``TrafficEnv``
    (``cfg.env``'s keys, ``horizon``, ``reward``, ``seed``, ``pid``, ``cbv_control``, ``control_limits``) and
    ``batch`` E, ``device``, ``dtype`` (the world's precision). The scenarios outside
    ``forsim.envs.coverage.COVERED`` (the intersection) and ``env=mix`` are refused."""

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
        if cbv_control not in BATCHED_CONTROLS:
            raise ValueError(f"cbv_control={cbv_control!r}: one of {BATCHED_CONTROLS}")
        self.cbv_control, self.name, self.cbv_routes = cbv_control, name or scenario, bool(cbv_routes)
        self.control_limits = torch.tensor([float(x) for x in control_limits], dtype=dtype, device=device)
        env_cfg = {"name": self.name, "scenario": scenario, "dt": dt, "decision_period": decision_period,
                   "duration": duration, "highway": to_plain(highway or {}), "scene": to_plain(scene),
                   "cbv_routes": bool(cbv_routes)}
        if mix is not None:  # env=mix: each world plays the scenario its episode's seed draws (forsim.envs.mix)
            env_cfg.update(mix=to_plain(mix), scenarios=to_plain(scenarios))
        self.E, self.n_cbv, self.horizon, self.dt = int(batch), int(n_cbv), int(horizon), float(dt)
        self.reward_model = reward
        if world is not None and world.E != self.E:
            raise ValueError(f"world of {world.E} worlds for batch={self.E}")
        self.world = world or TorchWorld(env_cfg, batch=self.E, device=device, dtype=dtype)
        self.frames = self.world.frames_per_decision
        self.selector = BatchedCBVSelector(self.E, self.n_cbv, float(cbv_radius), float(cbv_release_radius),
                                           device=device)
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
