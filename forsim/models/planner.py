"""Pluto-style multimodal planner: scene encoder, lateral x longitudinal query decoder, scoring head.

Input: the TensorDict of :func:`forsim.features.featurize` (any batch dims ``[...]``), in the centre
agent's frame. Output (same batch dims):

- ``trajectories`` ``[..., R, Nl, T, 6]`` candidate trajectories ``[x, y, cos, sin, vx, vy]`` in the
  agent frame (R = n_ref reference lines, Nl = n_lon longitudinal modes, T = horizon at ``dt``), each a
  learned residual on its anchor: along reference line r at the constant acceleration ``lon_accel[k]``
  (:func:`anchor_trajectories`; the accelerations are fitted to the logs by pre-training), so the
  lateral x longitudinal modes mean the same thing before and after training;
- ``logits`` ``[..., R, Nl]`` candidate scores, ``-1e8`` for candidates on a missing reference line;
- ``valid`` ``[..., R, Nl]`` bool, the candidate's reference line exists;
- ``query`` ``[..., R, Nl, D]`` decoder output, the scoring head's input (fine-tuning may re-score
  cached queries with ``planner.score_head`` alone);
- ``embedding`` ``[..., D]`` pooled scene embedding (value networks).

Shapes inside the modules use a single flattened batch dim ``B``; a forward pass runs over blocks of
scenes (``BLOCK_ELEMENTS``), which changes nothing but peak memory and speed. The scoring head is a
separate module (``planner.score_head``), so fine-tuning can optimise its parameters alone.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from tensordict import TensorDict
from torch import nn

from forsim.checks import check
from forsim.features import AGENT_FEATURES, LANE_ATTRS, LANE_FEATURES, AgentInput, to_agent, to_world
from forsim.models.checks import planner_problems

__all__ = [
    "MASKED_LOGIT",
    "AgentEncoder",
    "PolylineEncoder",
    "SceneEncoder",
    "ScoreHead",
    "TrajectoryHead",
    "Planner",
    "along_track",
    "anchor_trajectories",
    "constant_velocity",
    "trim_padding",
    "to_agent",
    "to_world",
]

MASKED_LOGIT = -1e8

# Fixed input scales (SI features -> O(1) network inputs): positions and speeds / 20, sizes and
# controls by their typical magnitude. Outputs are scaled back by OUT_SCALE.
_AGENT_SCALE = (1 / 20, 1 / 20, 1.0, 1.0, 1 / 20, 1 / 20, 1 / 5, 1 / 2, 1 / 5, 1.0)
_LANE_SCALE = (1 / 20, 1 / 20, 1.0, 1.0)
_ATTR_SCALE = (1 / 4, 1 / 30)  # lane width [m], speed limit [m/s]
# [m] and [m/s] per unit of the trajectory heads' position / velocity residuals: the anchors leave
# corrections of decimetres to a few metres, and one Adam step moves an output by ~lr x the hidden
# width units, so a coarser scale would make every step jitter the candidates by decimetres.
OUT_SCALE = 1.0


def mlp(d_in: int, d_hidden: int, d_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(d_in, d_hidden), nn.ReLU(inplace=True), nn.Linear(d_hidden, d_out))


def _mask_relu_max(h: torch.Tensor, valid: torch.Tensor, dim: int) -> torch.Tensor:
    """``relu(h)`` max-pooled over ``dim`` among ``valid`` entries (``valid`` is ``h``'s shape without
    its last dim), 0 where none is valid. Works in place on ``h``, which must be a fresh activation
    that nothing else saved for backward (a Linear output): zeroing (a multiply, much faster than a
    broadcast ``masked_fill_``) then ReLU keeps autograd right and avoids copies of the largest
    tensors of the model."""
    return h.mul_(valid.unsqueeze(-1).to(h.dtype)).relu_().amax(dim)


# A forward pass runs over blocks of scenes whose largest activations (the per-point ones) hold at
# most this many elements (4 MiB of fp32): the same result, bounded peak memory for the thousands of
# virtual branches, and working sets that stay in cache and in the allocator's reusable memory
# instead of fresh pages for every layer (large batches otherwise run ~20% slower per scene).
# blocked_forward counts the neighbours' history frames as points too, although the stacked-history
# agent encoder keeps no D-wide activation per frame: a conservative bound (blocks of ~100 planner
# rows), measured as fast as blocks twice that size.
BLOCK_ELEMENTS = 1 << 20


def blocked_forward(forward, features: TensorDict, d_model: int, reduce=None) -> TensorDict:
    """``forward(f)`` on ``features`` (any batch dims) flattened to ``[B]`` and split into blocks of
    scenes; with ``reduce``, each block's output is replaced by ``reduce(f_block, out_block)`` (a
    TensorDict ``[b]``) before the blocks are joined. The result has ``features``' batch dims."""
    batch = features.batch_size
    f = features.reshape(-1) if features.batch_dims != 1 else features
    points = max(f["neighbors"].shape[1:3].numel(), f["lanes"].shape[1:3].numel(), f["refs"].shape[1:3].numel())
    block = max(1, BLOCK_ELEMENTS // ((points + 1) * d_model))

    def run(part: TensorDict) -> TensorDict:
        out = forward(part)
        return out if reduce is None else reduce(part, out)

    # With autograd on (training), every block's activations are kept for the backward pass: blocks would
    # bound no memory, and joining them costs ~10% of a pre-training step (0.54 s against 0.62 s per 256 samples).
    one = f.shape[0] <= block or torch.is_grad_enabled()
    out = run(f) if one else torch.cat([run(part) for part in f.split(block)])
    return out.reshape(batch)


# Per column group: the mask whose columns may be all padding, and the features sharing those columns.
_TRIM = (
    ("neighbor_mask", ("neighbors", "neighbor_valid", "neighbor_index"), 1),
    ("lane_mask", ("lanes", "lane_point_valid", "lane_attr", "lane_index"), 1),
    ("lane_point_valid", ("lanes",), 2),
    ("ref_point_valid", ("refs",), 2),
)


def trim_padding(f: TensorDict) -> TensorDict:
    """``f [B]`` without the trailing neighbour, lane and point columns that are padding in every row.

    Every encoder masks padding out of its pooling and attention, so the outputs for what is present
    are the same; but a highway scene fills, e.g., 4 of ``n_lanes = 8`` lane slots, and the padding
    would cost as much as the lanes. Reference lines are kept (their queries are the decoder's)."""
    if f.shape[0] == 0:
        return f
    out = dict(f.items())
    for mask_key, keys, dim in _TRIM:
        mask = out[mask_key]
        used = mask.flatten(0, dim - 1).any(0)  # [columns]
        n = int(used.nonzero().max()) + 1 if used.any() else 1
        if n == mask.shape[dim]:
            continue
        for k in (mask_key, *keys):
            out[k] = out[k].narrow(dim, 0, n)
    return TensorDict(out, batch_size=f.batch_size)


class AgentEncoder(nn.Module):
    """Temporal agent encoder: an MLP on the agent's newest ``frames`` frames stacked in time order
    (per frame its features and a valid flag, missing frames zeroed), then an MLP.
    ``[B, A, H, AGENT_FEATURES]``, ``[B, A, H]`` -> ``[B, A, D]``; a history shorter than ``frames``
    counts as missing frames before the oldest.

    One wide matmul per agent instead of a per-frame MLP pooled over time: the frame order is in the
    weights, and the virtual world calls this on every branch at every re-plan, where the per-frame
    activations (``H`` times as many) cost most of the encoder."""

    def __init__(self, d_model: int, frames: int):
        super().__init__()
        self.frames = frames
        self.register_buffer("scale", torch.tensor(_AGENT_SCALE), persistent=False)
        self.history = mlp(frames * (AGENT_FEATURES + 1), d_model, d_model)
        self.out = mlp(d_model, d_model, d_model)

    def forward(self, x: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        H = x.shape[-2]
        if H >= self.frames:
            x, valid = x[..., H - self.frames:, :], valid[..., H - self.frames:]
        else:
            x, valid = F.pad(x, (0, 0, self.frames - H, 0)), F.pad(valid, (self.frames - H, 0))
        flag = valid.unsqueeze(-1).to(x.dtype)
        x = torch.cat([x * self.scale * flag, flag], dim=-1).flatten(-2)  # [B, A, frames * (F + 1)]
        return self.out(self.history(x))


class PolylineEncoder(nn.Module):
    """PointNet-style polyline encoder (two stages: per-point MLP, max-pool, per-point MLP on
    [point, pooled], max-pool) plus the polyline's attributes.
    ``[B, M, P, LANE_FEATURES]``, ``[B, M, P]``, ``[B, M, LANE_ATTRS]`` -> ``[B, M, D]``."""

    def __init__(self, d_model: int):
        super().__init__()
        self.register_buffer("scale", torch.tensor(_LANE_SCALE), persistent=False)
        self.register_buffer("attr_scale", torch.tensor(_ATTR_SCALE), persistent=False)
        self.point = mlp(LANE_FEATURES, d_model, d_model)
        # Linear([point, pooled]) split in two, so the pooled half (and the bias) runs once per polyline.
        self.local = nn.Linear(d_model, d_model, bias=False)
        self.pooled = nn.Linear(d_model, d_model)
        self.second = nn.Linear(d_model, d_model)
        self.attr = nn.Linear(LANE_ATTRS, d_model)
        self.out = mlp(d_model, d_model, d_model)

    def forward(self, x: torch.Tensor, valid: torch.Tensor, attr: torch.Tensor) -> torch.Tensor:
        h = self.point(x * self.scale)
        g = _mask_relu_max(h, valid, dim=-2)
        h = self.local(h).add_(self.pooled(g).unsqueeze(-2)).relu_()
        g = _mask_relu_max(self.second(h), valid, dim=-2)
        return self.out(g + self.attr(attr * self.attr_scale))


class Attention(nn.Module):
    """Multi-head attention by ``scaled_dot_product_attention``: self-attention on ``x [B, L, D]``
    (``ctx`` None; one fused q/k/v projection) or cross-attention to ``ctx [B, Lk, D]``, with a key
    mask ``[B, Lk]`` (True = attend)."""

    def __init__(self, d_model: int, n_heads: int, dropout: float = 0.0, cross: bool = False):
        super().__init__()
        assert d_model % n_heads == 0, "d_model must be a multiple of n_heads"
        self.n_heads, self.dropout = n_heads, dropout
        if cross:
            self.q = nn.Linear(d_model, d_model)
            self.kv = nn.Linear(d_model, 2 * d_model)
        else:
            self.qkv = nn.Linear(d_model, 3 * d_model)
        self.o = nn.Linear(d_model, d_model)

    def forward(self, x: torch.Tensor, ctx: torch.Tensor | None = None,
                key_mask: torch.Tensor | None = None) -> torch.Tensor:
        B, Lq, D = x.shape
        h = self.n_heads
        if ctx is None:
            q, k, v = self.qkv(x).view(B, Lq, 3, h, D // h).permute(2, 0, 3, 1, 4)
        else:
            q = self.q(x).view(B, Lq, h, D // h).transpose(1, 2)
            k, v = self.kv(ctx).view(B, ctx.shape[1], 2, h, D // h).permute(2, 0, 3, 1, 4)
        mask = None if key_mask is None else key_mask[:, None, None, :]
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=mask,
                                             dropout_p=self.dropout if self.training else 0.0)
        return self.o(out.transpose(1, 2).reshape(B, Lq, D))

    def axial(self, x: torch.Tensor, dim: int, key_mask: torch.Tensor | None = None) -> torch.Tensor:
        """Self-attention along one short axis ``dim`` of ``x [B, ..., D]`` (every other axis a batch
        axis), ``key_mask`` broadcastable to the scores ``[B, ..., Lq, Lk, ..., heads]`` (query axis
        ``dim``, key axis ``dim + 1``; True = attend). The same attention as ``forward`` on ``x`` moved
        to ``[B', L, D]``, without the moves: for the decoder's 3 references and 4 modes,
        ``scaled_dot_product_attention``'s cost per (row, head) and the transposes dominate, and
        broadcast products are ~1.5x faster."""
        h = self.n_heads
        dh = x.shape[-1] // h
        q, k, v = self.qkv(x).unflatten(-1, (3, h, dh)).unbind(-3)  # [B, ..., h, dh] each
        s = (q.unsqueeze(dim + 1) * k.unsqueeze(dim)).sum(-1).mul_(dh ** -0.5)
        if key_mask is not None:
            s = s.masked_fill(~key_mask, -torch.inf)
        p = F.dropout(s.softmax(dim + 1), self.dropout, self.training)
        return self.o((p.unsqueeze(-1) * v.unsqueeze(dim)).sum(dim + 1).flatten(-2))


class EncoderLayer(nn.Module):
    """Pre-norm Transformer encoder layer (FFN hidden width ``ffn_ratio * D``): ``[B, L, D]``, key mask
    ``[B, L]`` -> ``[B, L, D]``."""

    def __init__(self, d_model: int, n_heads: int, dropout: float = 0.0, ffn_ratio: int = 4):
        super().__init__()
        self.norm1, self.norm2 = nn.LayerNorm(d_model), nn.LayerNorm(d_model)
        self.attn = Attention(d_model, n_heads, dropout)
        self.ffn = mlp(d_model, ffn_ratio * d_model, d_model)
        self.drop = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        y = self.norm1(x)
        x = x + self.drop(self.attn(y, key_mask=mask))
        return x + self.drop(self.ffn(self.norm2(x)))


class SceneEncoder(nn.Module):
    """Agents (centre + K neighbours, one temporal encoder) and lanes -> typed tokens -> Transformer.

    Returns ``tokens [B, 1 + K + M, D]`` (centre first, then neighbours, then lanes) and their mask
    ``[B, 1 + K + M]``; the centre token is always valid, so no attention row is empty."""

    def __init__(self, d_model: int, n_heads: int, n_layers: int, dropout: float = 0.0, history_frames: int = 10,
                 ffn_ratio: int = 4):
        super().__init__()
        self.agent = AgentEncoder(d_model, history_frames)
        self.lane = PolylineEncoder(d_model)
        self.type_emb = nn.Parameter(torch.randn(3, d_model) * 0.02)  # centre, neighbour, lane
        self.layers = nn.ModuleList(EncoderLayer(d_model, n_heads, dropout, ffn_ratio) for _ in range(n_layers))
        self.norm = nn.LayerNorm(d_model)

    def forward(self, f: TensorDict) -> tuple[torch.Tensor, torch.Tensor]:
        agents = torch.cat([f["agent"].unsqueeze(-3), f["neighbors"]], dim=-3)
        agent_valid = torch.cat([f["agent_valid"].unsqueeze(-2), f["neighbor_valid"]], dim=-2)
        a = self.agent(agents, agent_valid)
        a[:, :1] += self.type_emb[0]
        a[:, 1:] += self.type_emb[1]
        lanes = self.lane(f["lanes"], f["lane_point_valid"], f["lane_attr"]) + self.type_emb[2]
        x = torch.cat([a, lanes], dim=1)
        center_valid = torch.ones_like(f["neighbor_mask"][:, :1])
        mask = torch.cat([center_valid, f["neighbor_mask"], f["lane_mask"]], dim=1)
        for layer in self.layers:
            x = layer(x, mask)
        return self.norm(x), mask


class DecoderLayer(nn.Module):
    """Pluto decoder layer on queries ``[B, R, Nl, D]``: self-attention across reference lines
    (per mode), across modes (per reference line), cross-attention to the scene tokens, FFN."""

    def __init__(self, d_model: int, n_heads: int, dropout: float = 0.0, ffn_ratio: int = 4):
        super().__init__()
        self.norms = nn.ModuleList(nn.LayerNorm(d_model) for _ in range(4))
        self.ref_attn = Attention(d_model, n_heads, dropout)
        self.mode_attn = Attention(d_model, n_heads, dropout)
        self.cross_attn = Attention(d_model, n_heads, dropout, cross=True)
        self.ffn = mlp(d_model, ffn_ratio * d_model, d_model)
        self.drop = nn.Dropout(dropout)

    def forward(self, q: torch.Tensor, ref_mask: torch.Tensor, tokens: torch.Tensor,
                token_mask: torch.Tensor) -> torch.Tensor:
        B, R, Nl, D = q.shape
        q = q + self.drop(self.ref_attn.axial(self.norms[0](q), 1, ref_mask[:, None, :, None, None]))
        q = q + self.drop(self.mode_attn.axial(self.norms[1](q), 2))
        y = self.norms[2](q).reshape(B, R * Nl, D)
        q = q + self.drop(self.cross_attn(y, tokens, token_mask)).view(B, R, Nl, D)
        return q + self.drop(self.ffn(self.norms[3](q)))


class ScoreHead(nn.Module):
    """RIFT's ``pi_head``: Linear-LN-ReLU-Linear, one logit per candidate, ``-1e8`` where invalid.
    ``[..., D]``, ``[...]`` -> ``[...]``."""

    def __init__(self, d_model: int):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(d_model, d_model), nn.LayerNorm(d_model), nn.ReLU(),
                                 nn.Linear(d_model, 1))

    def forward(self, query: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        return self.net(query).squeeze(-1).masked_fill(~valid, MASKED_LOGIT)


def constant_velocity(speed: torch.Tensor, horizon: int, dt: float) -> torch.Tensor:
    """Constant-velocity motion along the x axis of the agent's own frame: ``speed [...]`` [m/s] ->
    points ``[..., T, 6]`` ``[v t, 0, 1, 0, v, 0]`` at ``t = dt .. T dt``."""
    t = torch.arange(1, horizon + 1, dtype=speed.dtype, device=speed.device) * dt
    per_speed = torch.zeros(horizon, 6, dtype=speed.dtype, device=speed.device)  # [t, 0, 0, 0, 1, 0]
    per_speed[:, 0], per_speed[:, 4] = t, 1.0
    fixed = torch.zeros(horizon, 6, dtype=speed.dtype, device=speed.device)  # [0, 0, 1, 0, 0, 0]
    fixed[:, 2] = 1.0
    return torch.addcmul(fixed, speed[..., None, None], per_speed)  # one pass over the output


def along_track(speed: torch.Tensor, accel: torch.Tensor, horizon: int, dt: float) -> torch.Tensor:
    """Distance travelled ``[B, A, T]`` at ``t = dt .. T dt`` from ``speed [B]`` [m/s] at constant
    acceleration ``accel [A]`` [m/s^2], the speed kept >= 0 (trapezoidal steps; a vehicle rolling
    backwards, which highway-env allows after hard braking, starts from 0)."""
    t = torch.arange(1, horizon + 1, dtype=speed.dtype, device=speed.device) * dt
    speed = speed.clamp_min(0.0)
    v = (speed[:, None, None] + accel[:, None] * t).clamp_min(0.0)  # [B, A, T]
    v_prev = torch.cat([speed[:, None, None].expand(*v.shape[:2], 1), v[..., :-1]], dim=-1)
    return torch.cumsum((v + v_prev) * (0.5 * dt), dim=-1)


def anchor_trajectories(refs: torch.Tensor, ref_point_valid: torch.Tensor, ref_mask: torch.Tensor,
                        speed: torch.Tensor, accel: torch.Tensor, horizon: int, dt: float, spacing: float,
                        lateral_tau: float) -> torch.Tensor:
    """Each candidate's anchor: along reference line r, at constant acceleration ``accel[k]``.

    refs ``[B, R, P, 4]`` (points ``x, y`` and unit directions, agent frame, ``spacing`` metres apart from
    the agent's projection on the line), ``ref_point_valid [B, R, P]``, ``ref_mask [B, R]``; speed ``[B]``
    [m/s]; accel ``[Nl]`` [m/s^2]. Returns points ``[B, R, Nl, T, 6]`` ``[x, y, cos, sin, vx, vy]``.

    The distance along the line follows ``v(t) = max(v0 + a t, 0)``; the lateral offset from the line
    decays as ``exp(-t / lateral_tau)`` (highway-env's lateral controller is first order, tau 0.6 s,
    behind a 0.2 s heading lag), so a neighbour's reference line is a lane change. Velocities and
    headings are the finite differences of the positions. A missing line is replaced by the agent's own
    axis driven at constant speed: constant-velocity motion (from standstill if rolling backwards).
    Points and directions are complex numbers inside (one multiply places a point on the line).
    """
    B, R, P, _ = refs.shape
    t = torch.arange(1, horizon + 1, dtype=refs.dtype, device=refs.device) * dt  # [T]
    present = ref_mask[..., None, None]
    s = torch.where(present, along_track(speed, accel, horizon, dt)[:, None],
                    along_track(speed, accel.new_zeros(1), horizon, dt)[:, None])  # [B, R, Nl, T]
    point = torch.arange(P, device=refs.device)
    axis = torch.zeros(P, 4, dtype=refs.dtype, device=refs.device)  # [j * spacing, 0, 1, 0]
    axis[:, 0], axis[:, 2] = point * spacing, 1.0
    refs = torch.where(present, refs, axis)
    ref_point_valid = ref_point_valid | ~ref_mask[..., None]
    # The line's valid points (a neighbouring lane may start ahead of the agent or end within the
    # window): positions before the first or past the last extend it straight.
    first = torch.where(ref_point_valid, point, P - 1).amin(-1)  # [B, R]
    last = torch.where(ref_point_valid, point, 0).amax(-1)
    j = (s / spacing).floor().long()
    j = torch.maximum(torch.minimum(j, last[..., None, None]), first[..., None, None])  # [B, R, Nl, T]
    Nl = j.shape[2]
    at = refs.gather(2, j.reshape(B, R, Nl * horizon, 1).expand(-1, -1, -1, 4))
    at = torch.view_as_complex(at.view(B, R, Nl, horizon, 2, 2))  # [..., T, 2]: the line's point, direction
    p0 = refs.gather(2, first[..., None, None].expand(-1, -1, 1, 4)).squeeze(2)  # [B, R, 4]
    offset = p0[..., 0] * p0[..., 3] - p0[..., 1] * p0[..., 2]  # [B, R] the agent's side of the line (left +)
    along = torch.complex(s - j * spacing, offset[..., None, None] * torch.exp(-t / lateral_tau))
    pos = at[..., 0] + at[..., 1] * along  # [B, R, Nl, T]
    vel = torch.diff(pos, dim=-1, prepend=pos.new_zeros(*pos.shape[:-1], 1)) / dt
    norm = torch.hypot(vel.real, vel.imag)  # (complex abs is ~5x slower on CPU)
    heading = torch.where(norm > 1e-3, vel / norm.clamp_min(1e-3), at[..., 1])
    return torch.view_as_real(torch.stack([pos, heading, vel], dim=-1)).flatten(-2)


class TrajectoryHead(nn.Module):
    """MLP -> ``[..., T, 6]`` in the agent's own frame, as a residual (``OUT_SCALE`` metres or m/s per
    unit) on a base trajectory ``[..., T, 6]``; cos/sin normalised."""

    def __init__(self, d_model: int, horizon: int):
        super().__init__()
        self.horizon = horizon
        self.net = mlp(d_model, 2 * d_model, horizon * 6)
        # Start as the base motion exactly: a default-initialised last layer would add noise where the
        # base is within decimetres on highway traffic.
        nn.init.zeros_(self.net[-1].weight)
        nn.init.zeros_(self.net[-1].bias)
        self.register_buffer("out_scale", torch.tensor([OUT_SCALE, OUT_SCALE, 1.0, 1.0, OUT_SCALE, OUT_SCALE]),
                             persistent=False)

    def forward(self, x: torch.Tensor, base: torch.Tensor) -> torch.Tensor:
        raw = self.net(x).unflatten(-1, (self.horizon, 6))
        traj = torch.addcmul(base, raw, self.out_scale)
        heading = traj[..., 2:4]
        unit = heading / torch.hypot(heading[..., :1], heading[..., 1:]).clamp_min(1e-6)  # 1.5x vector_norm's speed
        if torch.is_grad_enabled() and traj.requires_grad:  # autograd keeps `heading` for the norm's backward
            return torch.cat([traj[..., :2], unit, traj[..., 4:]], dim=-1)
        heading.copy_(unit)  # inference (the forward simulation): in place, no second copy of every point
        return traj


def default_lon_accel(n_lon: int) -> torch.Tensor:
    """Longitudinal anchors [m/s^2] before pre-training fits them to the logs: braking to mild acceleration."""
    return torch.zeros(1) if n_lon == 1 else torch.linspace(-2.0, 1.0, n_lon)


class Planner(nn.Module):
    """Pluto-style planner (see the module docstring for inputs and outputs). Sizes as in
    ``conf/model/*.yaml`` (``history_frames``: the newest frames of each agent's history the encoder
    reads; ``ffn_ratio``: the Transformer layers' FFN width over D); ``dt`` [s] between trajectory
    points, ``ref_spacing`` [m] between reference-line points and ``lateral_tau`` [s] shape the anchors
    (:func:`anchor_trajectories`)."""

    def __init__(self, d_model: int = 64, n_heads: int = 4, encoder_layers: int = 2, decoder_layers: int = 2,
                 n_ref: int = 3, n_lon: int = 4, horizon: int = 40, dt: float = 0.1, dropout: float = 0.0,
                 ref_spacing: float = 5.0, lateral_tau: float = 0.8, history_frames: int = 10,
                 ffn_ratio: int = 4):
        check(planner_problems(dict(d_model=d_model, n_heads=n_heads, encoder_layers=encoder_layers,
                                    decoder_layers=decoder_layers, n_ref=n_ref, n_lon=n_lon, horizon=horizon,
                                    history_frames=history_frames, ffn_ratio=ffn_ratio, ref_spacing=ref_spacing)))
        super().__init__()
        self.d_model, self.n_ref, self.n_lon, self.horizon = d_model, n_ref, n_lon, horizon
        self.dt, self.ref_spacing, self.lateral_tau = dt, ref_spacing, lateral_tau
        # Each longitudinal mode's anchor acceleration [m/s^2]; pre-training fits them to the logs
        # (``forsim.pretrain.fit_lon_accel``) and they travel with the weights.
        self.register_buffer("lon_accel", default_lon_accel(n_lon))
        self.encoder = SceneEncoder(d_model, n_heads, encoder_layers, dropout, history_frames, ffn_ratio)
        self.ref_encoder = PolylineEncoder(d_model)
        self.lon_queries = nn.Parameter(torch.randn(n_lon, d_model) / math.sqrt(d_model))
        self.decoder = nn.ModuleList(DecoderLayer(d_model, n_heads, dropout, ffn_ratio)
                                     for _ in range(decoder_layers))
        self.norm = nn.LayerNorm(d_model)
        self.trajectory_head = TrajectoryHead(d_model, horizon)
        self.score_head = ScoreHead(d_model)

    @classmethod
    def from_cfg(cls, cfg_model, dt: float = 0.1) -> Planner:
        return cls(d_model=cfg_model.d_model, n_heads=cfg_model.n_heads, encoder_layers=cfg_model.encoder_layers,
                   decoder_layers=cfg_model.decoder_layers, n_ref=cfg_model.n_ref, n_lon=cfg_model.n_lon,
                   horizon=cfg_model.horizon, dt=dt, dropout=cfg_model.get("dropout", 0.0),
                   ref_spacing=cfg_model.ref_spacing, lateral_tau=cfg_model.get("lateral_tau", 0.8),
                   history_frames=cfg_model.history_frames, ffn_ratio=cfg_model.ffn_ratio)

    def forward(self, features: TensorDict, reduce=None) -> TensorDict:
        """The outputs for ``features``; ``reduce``, optional, maps each block's ``(features, outputs)``
        to what is kept of it (the forward simulation keeps each branch's selected candidate, so the
        candidates of thousands of branches never exist all at once)."""
        return blocked_forward(self._forward, features, self.d_model, reduce)

    def anchors(self, f: TensorDict) -> torch.Tensor:
        """The candidates' anchor trajectories ``[B, R, Nl, T, 6]`` (see :func:`anchor_trajectories`)."""
        speed = f["agent"][:, -1, AgentInput.VX]  # centre's current speed in its own frame
        return anchor_trajectories(f["refs"], f["ref_point_valid"], f["ref_mask"], speed, self.lon_accel,
                                   self.horizon, self.dt, self.ref_spacing, self.lateral_tau)

    def _forward(self, f: TensorDict) -> TensorDict:
        f = trim_padding(f)
        tokens, token_mask = self.encoder(f)
        ref_mask = f["ref_mask"]
        assert ref_mask.shape[-1] == self.n_ref, f"features have {ref_mask.shape[-1]} references, model {self.n_ref}"
        lat = self.ref_encoder(f["refs"], f["ref_point_valid"], f["ref_attr"])
        q = lat.unsqueeze(2) + self.lon_queries
        # A row with no valid reference at all would attend to nothing: let it attend to all (its
        # outputs are masked anyway).
        attend = ref_mask | ~ref_mask.any(-1, keepdim=True)
        for layer in self.decoder:
            q = layer(q, attend, tokens, token_mask)
        q = self.norm(q)
        valid = ref_mask.unsqueeze(-1).expand(-1, -1, self.n_lon).contiguous()
        traj = self.trajectory_head(q, self.anchors(f))
        emb = tokens.masked_fill(~token_mask.unsqueeze(-1), -torch.inf).amax(1)
        return TensorDict(trajectories=traj, logits=self.score_head(q, valid), valid=valid, query=q, embedding=emb,
                          batch_size=f.batch_size)
