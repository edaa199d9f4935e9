"""The real side of the fidelity measures: what the closed loop really did, and counterfactual real futures.

1. :func:`play` drives the closed-loop env with the greedy policy and stacks its steps as a collector would
   (``[E, S]``: E worlds side by side on ``world=torch``, or E highway-env episodes one after another).
2. :class:`Window` is such a batch (a fine-tuning iteration's collected one too), and gives
   :func:`real_collisions` (each (step, slot)'s CBV: did it collide within the horizon, at which decision step)
   and :func:`real_futures` (every agent's real future; fine-tuning's predictor targets too).
3. :func:`stage_a_rows`: one row per (step, occupied slot) whose horizon the window observed, with what Stage A
   compares: the executed candidate and the real future.
4. :func:`counterfactuals` (Stage B, ``world=torch`` only): copies of a real state (``BatchedTrafficEnv.clone``),
   one per (candidate, real reference); in each the CBV executes candidate g for one decision step, then
   - ``greedy``: the real policy re-plans greedily every decision step: the real Q^pi of g;
   - ``aligned``: it re-plans and follows the new candidate closest to g (``rollout=aligned``'s rule, in the real
     world);
   - ``tracking``: it tracks g for the whole horizon;
   the other CBV slots act greedily, the background by its own IDM/MOBIL. The CBV's real track is scored by
   :func:`forsim.rollout.forward.score_centre` on the state's lanes, as a virtual branch is.

Real collisions are known per decision step (the env reports a slot's collision per step): the time to a real
collision is that step's end, ``decision_period`` resolution; a real collision enters a realised return at its
step's last frame. Stage B needs the world's state tensors to copy: highway-env's ``World`` holds Python objects
(a road network, vehicle objects with their own generators) that ``copy.deepcopy`` would copy for every
candidate, so on ``world=highway_env`` only Stage A runs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs.utils import step_mdp

from forsim.envs.batched import GROUP
from forsim.features import featurize
from forsim.policy import scene_of
from forsim.rollout.center import CenterParadigm
from forsim.rollout.forward import reference_lane_offsets, score_centre
from forsim.scene import Scene, straight_lanes

REAL_MODES = ("greedy", "aligned", "tracking")  # Stage B's real references (module docstring)
AGENT_KEYS = ("mask", "agent_index", "vehicle_id", "candidates", "cand_valid", "action_index")  # a Window's slots


@dataclass
class Window:
    """A closed-loop batch ``[E, S]`` (E worlds or episodes, S decision steps each, time-ordered).

    - ``scenes``: ``Scene [E, S]`` the observations the policy acted on;
    - ``agents``: ``[E, S, n]`` per CBV slot: ``mask``, ``agent_index`` (its row in the scene), ``vehicle_id``,
      ``candidates [G, T, 6]`` (world frame), ``cand_valid [G]``, ``action_index`` (the executed candidate);
    - ``collision``: ``[E, S, n]`` bool, the slot's CBV collided during the step;
    - ``episode``: ``[E, S]`` int64, the episode of each step (a new one after a ``done``);
    - ``starts``: ``[E, S]`` bool, the steps whose rows are measured (the others only give earlier rows their
      futures);
    - ``frames``: frames per decision step.
    """

    scenes: Scene
    agents: TensorDict
    collision: torch.Tensor
    episode: torch.Tensor
    starts: torch.Tensor
    frames: int

    @classmethod
    def from_batch(cls, batch: TensorDictBase, frames: int, run_out: int | None = None) -> Window:
        """From a collector's batch ``[S]`` (one world) or ``[E, S]``: ``scene``, ``(agents, ...)``, ``(next, agents,
        collision)``, ``(next, done)``; each ``done`` starts a new episode, and every step is measured.

        ``run_out``: the batch of :func:`play`, whose worlds went on after an episode's end and whose last
        ``run_out`` steps are only the run-out of the rows before them: one continuous episode per world, rows
        measured from the steps before its first ``done`` and before the run-out. Every row then sees its whole
        horizon, a CBV that collided as well as one that did not, so no row is chosen by its outcome."""
        if batch.batch_dims == 1:
            batch = batch.unsqueeze(0)
        E, S = batch.batch_size
        done = batch["next", "done"].reshape(E, S)
        before = torch.cat([done.new_zeros(E, 1, dtype=torch.long), done[:, :-1].long().cumsum(1)], 1)
        if run_out is None:
            episode, starts = before, torch.ones(E, S, dtype=torch.bool, device=done.device)
        else:
            episode = torch.zeros_like(before)
            starts = (before == 0) & (torch.arange(S, device=done.device) < S - run_out)
        return cls(scenes=scene_of(batch), agents=batch[GROUP].select(*AGENT_KEYS), episode=episode, starts=starts,
                   collision=batch["next", GROUP, "collision"].reshape(E, S, -1), frames=int(frames))

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(self.agents.batch_size)


def real_futures(scenes: Scene, episode: torch.Tensor, frames: int, horizon: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The logged future of every agent of every collected step, from the later steps' histories.

    ``scenes [S]`` consecutive observations (``frames`` new history frames per step), ``episode [S]``
    their episode index. Returns ``future [S, N, horizon, F]`` (frames t + dt ... t + horizon dt of agent
    n of step t, matched by vehicle id in the same episode) and ``future_valid [S, N, horizon]``.
    """
    S, N, H, F = scenes.agents.shape
    future = scenes.agents.new_zeros(S, N, horizon, F)
    valid = scenes.agent_valid.new_zeros(S, N, horizon)
    ids = torch.where(scenes.agent_valid[..., -1], scenes.agent_id, -2)
    steps = torch.arange(S, device=episode.device)
    for j in range(1, math.ceil(horizon / frames) + 1):
        src = steps + j
        ok_step = src < S
        src = src.clamp(max=S - 1)
        same = ok_step & (episode[src] == episode)
        match = (ids[:, :, None] == scenes.agent_id[src][:, None, :]) & (ids[:, :, None] >= 0) & same[:, None, None]
        found = match.any(-1)  # [S, N]
        where = match.float().argmax(-1)  # [S, N] agent row at step t + j
        new = scenes.agents[src][steps[:, None], where][:, :, H - frames:]  # [S, N, frames, F]
        new_valid = scenes.agent_valid[src][steps[:, None], where][:, :, H - frames:] & found[..., None]
        lo, hi = (j - 1) * frames, min(j * frames, horizon)
        future[:, :, lo:hi] = new[:, :, : hi - lo]
        valid[:, :, lo:hi] = new_valid[:, :, : hi - lo]
    return future * valid[..., None], valid


def real_collisions(vehicle_id: torch.Tensor, collision: torch.Tensor, episode: torch.Tensor, frames: int,
                    horizon: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Whether each (step, slot)'s CBV collided within the next ``horizon`` frames, from one world's window.

    Args:
        vehicle_id, collision: ``[S, n]`` each slot's vehicle and whether it collided during the step.
        episode: ``[S]`` int64 the episode of each step; frames: frames per step; horizon: T frames.
    Returns:
        ``collision [S, n, T]`` bool, True at the last frame of the step in which the same vehicle, in the same slot
        and episode, collided (at most one frame per row); ``known [S, n]`` bool, the window saw the whole horizon
        or the collision: rows without it are left out. (A collector's window, cut at each episode's end, so keeps
        every real collision, but not the rows near an episode's end that did not collide: recall is unbiased,
        precision a little high. :func:`play`'s run-out gives every row its horizon.)
    """
    S, n = vehicle_id.shape
    J = math.ceil(horizon / frames)
    out = torch.zeros(S, n, horizon, dtype=torch.bool, device=collision.device)
    found = torch.zeros(S, n, dtype=torch.bool, device=collision.device)
    steps = torch.arange(S, device=collision.device)
    for k in range(J):
        src = (steps + k).clamp(max=S - 1)
        same = ((steps + k) < S) & (episode[src] == episode)
        hit = same[:, None] & collision[src] & (vehicle_id[src] == vehicle_id) & ~found
        out[..., min((k + 1) * frames, horizon) - 1] |= hit
        found |= hit
    last = steps + J - 1
    seen = (last < S) & (episode[last.clamp(max=S - 1)] == episode)
    return out, seen[:, None] | found


def stage_a_rows(window: Window, horizon: int) -> TensorDict:
    """One row ``[R]`` per (world, step, occupied slot) whose horizon the window saw (:func:`real_collisions`):
    ``scene`` (a Scene's fields), ``center`` (its row in the scene), ``candidates [G, T, 6]``, ``valid [G]``,
    ``executed``, the real ``future [N, T, F]`` and ``future_valid [N, T]`` of every scene agent, the real
    ``collision [T]``; and ``world``, ``step``, ``slot``."""
    E, S, n = window.shape
    a = window.agents
    parts = []
    for e in range(E):
        future, fvalid = real_futures(window.scenes[e], window.episode[e], window.frames, horizon)
        collision, known = real_collisions(a["vehicle_id"][e], window.collision[e], window.episode[e],
                                           window.frames, horizon)
        take = a["mask"][e] & (a["agent_index"][e] >= 0) & known & window.starts[e][:, None]
        step, slot = take.nonzero(as_tuple=True)
        if not len(step):
            continue
        parts.append(TensorDict(
            scene=window.scenes[e][step].to_tensordict(), center=a["agent_index"][e][step, slot],
            candidates=a["candidates"][e][step, slot], valid=a["cand_valid"][e][step, slot].bool(),
            executed=a["action_index"][e][step, slot], future=future[step], future_valid=fvalid[step],
            collision=collision[step, slot], world=torch.full_like(step, e), step=step, slot=slot,
            batch_size=[len(step)]))
    if not parts:
        raise ValueError("no (step, CBV) row saw a whole horizon: play longer episodes or more of them")
    return torch.cat(parts)


def centre_track(scene: Scene, center: torch.Tensor, future: torch.Tensor) -> torch.Tensor:
    """``[R, K, F]``: the centre's frames -1 and 0 from the scene's history (frame 0 only, with a one-frame history)
    followed by its ``future [R, T, F]``: the track :func:`score_centre` scores."""
    H = scene.agents.shape[-2]
    rows = torch.arange(len(center), device=center.device)
    past = scene.agents[rows, center, max(H - 2, 0):]
    return torch.cat([past, future.to(past.dtype)], 1)


def candidate_lane_offsets(reward, scene: Scene, center: torch.Tensor, candidates: torch.Tensor,
                           index: torch.Tensor, cfg_model) -> tuple[torch.Tensor, torch.Tensor] | None:
    """``reward.lane_terms: reference``: the lane terms of ``candidates [B, G', T, 6]`` (their indices ``index
    [B, G']`` in the group) against their own reference lines at ``scene [B]`` (as the forward simulation scores
    them, :func:`forsim.rollout.forward.reference_lane_offsets`): a real future executing a candidate is scored
    with that candidate's, as its virtual rollout is. None under ``closest``."""
    if reward.lane_terms != "reference":
        return None
    features = featurize(straight_lanes(scene), center, cfg_model)
    return reference_lane_offsets(features, candidates, index, int(cfg_model.n_lon))


def realised_returns(reward, scene: Scene, center: torch.Tensor, future: torch.Tensor, collision: torch.Tensor,
                     dt: float, lane_offsets: tuple[torch.Tensor, torch.Tensor] | None = None) -> torch.Tensor:
    """``[R]``: the return the real future of each row's centre earns under the forward simulation's scorer
    (``future [R, T, F]`` its frames 1..T, ``collision [R, T]``; ``scene [R]`` gives the lanes; ``lane_offsets``
    ``[R, 1, T]`` the executed candidate's, :func:`candidate_lane_offsets`)."""
    track = centre_track(scene, center, future)
    return score_centre(reward, straight_lanes(scene), center, track[:, None], collision[:, None], dt,
                        lane_offsets=lane_offsets)["returns"][:, 0]


# --- playing ------------------------------------------------------------------------------------------------


def play(env, policy, seeds: list[int], steps: int, on_state=None) -> TensorDict:
    """The greedy closed loop on ``seeds`` for ``steps`` decision steps each: a batch ``[E, S]`` (as a collector's,
    :meth:`Window.from_batch`), E = ``len(seeds)``.

    ``env`` (a ``BatchedTrafficEnv`` of E worlds, either world) plays the E episodes side by side, and calls
    ``on_state(step, env, td)`` before each step (``td``: the observation with the policy's outputs). The worlds go
    on stepping after an episode's end (the duration, the AV's crash): no reset, so the steps after it are the
    earlier rows' run-out (:meth:`Window.from_batch`)."""
    if len(seeds) != env.batch_size[0]:
        raise ValueError(f"{len(seeds)} seeds for {env.batch_size[0]} worlds")
    td = env.start(list(range(len(seeds))), seeds)
    return torch.stack(list(_steps(env, policy, td, steps, on_state)), 1)


def _steps(env, policy, td, steps: int, on_state):
    for t in range(steps):
        td = policy(td)
        if on_state is not None:
            on_state(t, env, td)
        out = env.step(td)
        yield out.select("scene", *((GROUP, k) for k in AGENT_KEYS), ("next", GROUP, "collision"),
                         ("next", "done")).clone()
        td = step_mdp(out)


# --- Stage B: counterfactual real futures -------------------------------------------------------------------


def shifted(plan: torch.Tensor, frames: int) -> torch.Tensor:
    """``plan [..., T, 6]`` advanced by ``frames`` points (its last point repeated at the end): what tracking the
    plan made ``frames`` frames ago asks of the PID now (point k of a plan is due k + 1 frames after it was made)."""
    if frames <= 0:
        return plan
    tail = plan[..., -1:, :].expand(*plan.shape[:-2], min(frames, plan.shape[-2]), plan.shape[-1])
    return torch.cat([plan[..., frames:, :], tail], -2)


def counterfactuals(env, td: TensorDictBase, worlds: torch.Tensor, slots: torch.Tensor, policy,
                    aligned: CenterParadigm, reward, horizon: int, cfg_model) -> dict[str, torch.Tensor]:
    """Stage B's real references for the CBVs in ``slots [P]`` of ``worlds [P]`` of a ``BatchedTrafficEnv`` at the
    state ``td`` (its observation with the greedy policy's outputs, before stepping).

    Returns ``returns [P, G]`` (the real Q^pi, mode ``greedy``), ``returns_aligned``, ``returns_tracking [P, G]``, the
    real ``collision [P, G, T]`` under Q^pi, and ``valid [P, G]``; invalid candidates are played too (their rows are
    masked by ``valid``)."""
    a = td[GROUP]
    cand = a["candidates"][worlds, slots]  # [P, G, T, 6]
    P, G = cand.shape[:2]
    M = len(REAL_MODES)
    frames, dt = env.frames, env.dt
    # copy c = (p, mode, g) of world worlds[p]
    p_of = torch.arange(P).repeat_interleave(M * G)
    mode_of = torch.arange(M).repeat_interleave(G).repeat(P)
    g_of = torch.arange(G).repeat(P * M)
    copies = env.clone(worlds[p_of])
    C = len(p_of)
    rows = torch.arange(C)
    slot, vehicle = slots[p_of], a["vehicle_id"][worlds, slots][p_of]
    reference = cand[p_of, g_of]  # [C, T, 6]
    action = a["action"][worlds[p_of]].clone()
    action[rows, slot] = reference
    tracks, collision = [], torch.zeros(C, horizon, dtype=torch.bool)
    crashed = copies.world.traffic.crashed[rows, vehicle].clone()
    obs = None
    for k in range(math.ceil(horizon / frames)):
        if k:
            obs = policy(obs)
            action = obs[GROUP, "action"].clone()
            own = copies.selector.slots[rows, slot] == vehicle  # the CBV still holds its slot
            pick = aligned.select(obs[GROUP, "logits"][rows, slot], obs[GROUP, "cand_valid"][rows, slot],
                                  obs[GROUP, "candidates"][rows, slot], reference, g_of, k * frames)
            plans = {"greedy": action[rows, slot], "aligned": obs[GROUP, "candidates"][rows, slot, pick],
                     "tracking": shifted(reference, k * frames)}
            mode_plan = torch.stack([plans[m] for m in REAL_MODES], 0)[mode_of, rows]
            action[rows, slot] = torch.where(own[:, None, None], mode_plan, action[rows, slot])
        step = TensorDict({GROUP: TensorDict(action=action, batch_size=action.shape[:2])}, batch_size=[C])
        out = copies.step(step)
        tracks.append(copies.world.vehicle_rows(vehicle, frames))
        now = copies.world.traffic.crashed[rows, vehicle]
        collision[:, min((k + 1) * frames, horizon) - 1] = now & ~crashed
        crashed = crashed | now
        obs = step_mdp(out)
    scene = scene_of(td)[worlds]
    center = a["agent_index"][worlds, slots]
    future = torch.cat(tracks, 1)[:, :horizon].reshape(P, M * G, horizon, -1)
    past = centre_track(scene, center, future.new_zeros(P, 0, future.shape[-1]))  # [P, 2, F]
    track = torch.cat([past[:, None].expand(P, M * G, *past.shape[1:]), future], 2)
    collision = collision.reshape(P, M * G, horizon)
    offsets = candidate_lane_offsets(reward, scene, center, cand[..., :horizon, :],
                                     torch.arange(G).expand(P, G), cfg_model)
    offsets = None if offsets is None else tuple(x.repeat(1, M, 1) for x in offsets)  # copy (mode, g): g's
    returns = score_centre(reward, straight_lanes(scene), center, track, collision, dt,
                           lane_offsets=offsets)["returns"].reshape(P, M, G)
    out = {"returns" if m == "greedy" else f"returns_{m}": returns[:, i] for i, m in enumerate(REAL_MODES)}
    out.update(collision=collision.reshape(P, M, G, horizon)[:, REAL_MODES.index("greedy")],
               valid=a["cand_valid"][worlds, slots].bool())
    return out
