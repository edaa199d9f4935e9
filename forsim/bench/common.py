"""What the benchmarks share: timing, FLOP counting, the machine's matmul rate, synthetic and real states.

Library imports that pull in tensordict or highway-env stay inside the functions, so that
``python -m forsim.bench --help`` imports only torch.
"""

from __future__ import annotations

import math
import statistics
import time
from typing import TYPE_CHECKING

import torch

if TYPE_CHECKING:
    from forsim.scene import Scene


def set_threads(threads: int | None) -> None:
    """``torch.set_num_threads(threads)``; ``None`` or 0 keeps torch's default."""
    if threads:
        torch.set_num_threads(threads)


def timeit(fn, min_time: float = 2.0, min_reps: int = 3, max_reps: int = 50) -> float:
    """Seconds per call of ``fn()``: the best of at least ``min_reps`` calls and ``min_time`` seconds
    (after one warm-up call), like the matmul rate: on a shared machine the best is the least disturbed."""
    fn()
    times: list[float] = []
    while len(times) < min_reps or (sum(times) < min_time and len(times) < max_reps):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def matmul_rate(n: int = 2048) -> float:
    """This machine's fp32 matrix-multiply rate [FLOP/s]: best of several ``n x n`` ``torch.mm``."""
    a, b = torch.randn(n, n), torch.randn(n, n)
    torch.mm(a, b)
    best = math.inf
    for _ in range(5):
        t0 = time.perf_counter()
        torch.mm(a, b)
        best = min(best, time.perf_counter() - t0)
    return 2 * n**3 / best


def _register_cpu_sdpa_flops() -> None:
    # FlopCounterMode knows the CUDA attention kernels, not the CPU flash-attention one.
    from torch.utils import flop_counter

    op = torch.ops.aten._scaled_dot_product_flash_attention_for_cpu
    if op not in flop_counter.flop_registry:
        flop_counter.register_flop_formula(op, get_raw=True)(flop_counter.sdpa_flop)  # already shape-wrapped


def count_flops(fn) -> int:
    """FLOPs of the matmuls, convolutions and attention ``fn()`` runs."""
    from torch.utils.flop_counter import FlopCounterMode

    _register_cpu_sdpa_flops()
    with FlopCounterMode(display=False) as counter:
        fn()
    return counter.get_total_flops()


def synthetic_scenes(batch: int, env_cfg, generator: torch.Generator, dt: float = 0.1) -> tuple[Scene, torch.Tensor]:
    """``batch`` random straight-highway scenes at the Scene sizes of ``env_cfg`` (lanes along x,
    cropped around the AV; AV + ``vehicles_count`` vehicles at constant speed on random lanes) and a
    random non-AV centre agent per scene; ``dt`` [s] spaces the history frames.
    Returns (Scene ``[batch]``, centre ``[batch]``)."""
    from forsim.scene import MAX_BRANCHES, ROLE_AV, ROLE_BACKGROUND, ROLE_CBV, ROLE_PAD, AgentFeature, Scene

    sc, hw = env_cfg.scene, env_cfg.highway
    N, H, L = sc.max_agents, sc.history, sc.max_lanes
    n_lanes, width = min(hw.lanes_count, L), 4.0
    n_veh = min(hw.vehicles_count + 1, N)
    P = int(round((sc.crop_back + sc.crop_ahead) / sc.lane_spacing)) + 1

    def rand(*shape):
        return torch.rand(*shape, generator=generator)

    x_av = rand(batch) * 1000.0
    s = torch.arange(P) * sc.lane_spacing
    lanes = torch.zeros(batch, L, P, 2)
    lanes[:, :n_lanes, :, 0] = (x_av - sc.crop_back)[:, None, None] + s
    lanes[:, :n_lanes, :, 1] = torch.arange(n_lanes, dtype=torch.float32)[:, None] * width
    lane_valid = torch.arange(L) < n_lanes
    lane_idx = torch.arange(L)
    left = torch.where((lane_idx > 0) & lane_valid, lane_idx - 1, -1)
    right = torch.where(lane_idx < n_lanes - 1, lane_idx + 1, -1)

    lane_of = torch.randint(0, n_lanes, (batch, N), generator=generator)
    x = x_av[:, None] + (rand(batch, N) - 0.4) * 200.0
    x[:, 0] = x_av
    y = lane_of * width + (rand(batch, N) - 0.5) * 1.0
    yaw = (rand(batch, N) - 0.5) * 0.1
    v = 20.0 + rand(batch, N) * 10.0
    t = (torch.arange(H) - (H - 1)) * dt
    agents = torch.zeros(batch, N, H, len(AgentFeature))
    agents[..., AgentFeature.X] = x[..., None] + (v * torch.cos(yaw))[..., None] * t
    agents[..., AgentFeature.Y] = y[..., None] + (v * torch.sin(yaw))[..., None] * t
    agents[..., AgentFeature.YAW] = yaw[..., None]
    agents[..., AgentFeature.SPEED] = v[..., None]
    agents[..., AgentFeature.LENGTH] = 5.0
    agents[..., AgentFeature.WIDTH] = 2.0
    present = (torch.arange(N) < n_veh).expand(batch, N)
    agent_valid = present[..., None].expand(batch, N, H).clone()
    role = torch.where(present, ROLE_BACKGROUND, ROLE_PAD)
    role[:, 0] = ROLE_AV
    center = torch.randint(1, n_veh, (batch,), generator=generator)
    role.scatter_(1, center[:, None], ROLE_CBV)

    def per_lane(value, dtype=torch.float32):
        return torch.as_tensor(value, dtype=dtype).expand(batch, L).clone()

    scene = Scene(
        agents=agents, agent_valid=agent_valid, role=role, cbv_slot=torch.full((batch, N), -1),
        agent_id=torch.arange(N).expand(batch, N).clone(), lanes=lanes,
        lane_point_valid=lane_valid[:, None].expand(batch, L, P).clone(), lane_valid=per_lane(lane_valid, torch.bool),
        lane_width=per_lane(width), lane_speed_limit=per_lane(30.0), lane_left=per_lane(left, torch.int64),
        lane_right=per_lane(right, torch.int64), lane_successor=per_lane(-1, torch.int64),
        lane_branches=torch.full((batch, L, MAX_BRANCHES), -1),
        lane_s0=(x_av - sc.crop_back)[:, None].expand(batch, L).clone(), lane_length=per_lane(1e4),
        time=torch.zeros(batch), batch_size=[batch],
    )
    return scene, center


def real_states(env_cfg, n: int, seed: int = 0) -> tuple[Scene, torch.Tensor, float]:
    """``n`` real highway-env states from all-IDM episodes (``World``), one per decision step, the centre
    agent being the vehicle nearest to the AV; and the mean seconds of one decision step (``dt`` frames
    of ``decision_period``: ``World.step_frame`` each, then the ``Scene`` export).
    Returns (Scene ``[n]``, centre ``[n]``, seconds)."""
    from forsim.envs.mix import make_world

    world = make_world(env_cfg)
    scenes, seconds = [], []
    episode = 0
    while len(scenes) < n:
        world.reset(seed + episode)
        episode += 1
        while not world.done and len(scenes) < n:
            t0 = time.perf_counter()
            for _ in range(world.frames_per_decision):
                world.step_frame()
            scene = world.scene()
            seconds.append(time.perf_counter() - t0)
            if bool(scene.current_valid[1]):
                scenes.append(scene)
    return torch.stack(scenes), torch.ones(n, dtype=torch.long), statistics.fmean(seconds)
