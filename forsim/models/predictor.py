"""Agent predictor: horizon-T trajectories of the K neighbours of a centre agent, one call for all.

Same featurized input as the planner (:func:`forsim.features.featurize`) and the same encoder design
(its own weights and sizes: ``model.predictor`` in the config). Each neighbour's encoded token goes
through an MLP that predicts its trajectory in the neighbour's own current frame (a residual on
constant-velocity motion), which is then moved to the centre agent's frame. Output TensorDict (batch
``[...]``): ``trajectories [..., K, T, 6]`` (``[x, y, cos, sin, vx, vy]``, centre-agent frame, 0 for
missing neighbours) and ``valid [..., K]``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from tensordict import TensorDict
from torch import nn

from forsim.checks import check
from forsim.features import AgentInput, to_world
from forsim.models.checks import predictor_problems
from forsim.models.planner import SceneEncoder, TrajectoryHead, blocked_forward, constant_velocity, trim_padding

__all__ = ["Predictor", "predictor_loss"]


class Predictor(nn.Module):
    def __init__(self, d_model: int = 64, n_heads: int = 4, encoder_layers: int = 2, horizon: int = 40,
                 dt: float = 0.1, dropout: float = 0.0, history_frames: int = 10, ffn_ratio: int = 4):
        sizes = dict(d_model=d_model, n_heads=n_heads, encoder_layers=encoder_layers, ffn_ratio=ffn_ratio)
        check(predictor_problems(sizes, shared=dict(horizon=horizon, history_frames=history_frames)))
        super().__init__()
        self.d_model, self.horizon, self.dt = d_model, horizon, dt
        self.encoder = SceneEncoder(d_model, n_heads, encoder_layers, dropout, history_frames, ffn_ratio)
        self.head = TrajectoryHead(d_model, horizon)

    @classmethod
    def from_cfg(cls, cfg_model, dt: float = 0.1) -> Predictor:
        sizes = cfg_model.predictor
        return cls(d_model=sizes.d_model, n_heads=sizes.n_heads, encoder_layers=sizes.encoder_layers,
                   horizon=cfg_model.horizon, dt=dt, dropout=cfg_model.get("dropout", 0.0),
                   history_frames=cfg_model.history_frames, ffn_ratio=sizes.ffn_ratio)

    def forward(self, features: TensorDict) -> TensorDict:
        return blocked_forward(self._forward, features, self.d_model)

    def _forward(self, f: TensorDict) -> TensorDict:
        K_all = f["neighbors"].shape[1]
        f = trim_padding(f)
        tokens, _ = self.encoder(f)
        K = f["neighbors"].shape[1]
        now = f["neighbors"][:, :, -1]  # [B, K, F] current frame, centre frame
        # Signed speed along its heading (velocity = heading * speed in the features).
        speed = now[..., AgentInput.VX] * now[..., AgentInput.COS] + now[..., AgentInput.VY] * now[..., AgentInput.SIN]
        local = self.head(tokens[:, 1 : 1 + K], constant_velocity(speed, self.horizon, self.dt))  # [B, K, T, 6]
        yaw = torch.atan2(now[..., AgentInput.SIN], now[..., AgentInput.COS])
        traj = to_world(local, now[..., AgentInput.X : AgentInput.Y + 1], yaw)
        valid = f["neighbor_mask"]
        traj = traj.masked_fill(~valid[..., None, None], 0.0)
        if K < K_all:  # neighbour slots that were padding in every row: back as missing
            traj = F.pad(traj, (0, 0, 0, 0, 0, K_all - K))
            valid = F.pad(valid, (0, K_all - K))
        return TensorDict(trajectories=traj, valid=valid, batch_size=f.batch_size)


def _masked_mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    mask = mask.expand_as(x)
    return torch.where(mask, x, 0.0).sum() / mask.sum().clamp_min(1)


def predictor_loss(pred: torch.Tensor, target: torch.Tensor, valid: torch.Tensor, dt: float,
                   w_anchor: float = 1.0, w_kin: float = 0.5, w_smooth: float = 0.5) -> TensorDict:
    """The paper's composite predictor loss (Eq. pred_loss).

    ``pred [..., K, T, 6]`` predicted points ``[x, y, cos, sin, vx, vy]``; ``target [..., K, Tf, 6]``
    ground truth of the first Tf <= T steps with ``valid [..., K, Tf]``; ``dt`` [s] between points.

    - anchor: SmoothL1 (beta 1) of ``pred[..., :Tf, :]`` against ``target``, averaged over the valid
      (point, feature) entries;
    - kin: SmoothL1 of the predicted velocity ``v_t`` against the central difference of the predicted
      positions ``(p_{t+1} - p_{t-1}) / (2 dt)`` for ``t = 1 .. T-2``, averaged over the entries;
    - smooth: ``|v_{t+1} - v_t|_1`` averaged over t plus ``|dv_{t+1} - dv_t|_1`` averaged over t;
    kin and smooth are taken over the agents with at least one valid target step.
    Returns TensorDict(loss, loss_anchor, loss_kin, loss_smooth), scalars.
    """
    Tf = target.shape[-2]
    anchor = F.smooth_l1_loss(pred[..., :Tf, :], target, reduction="none")
    loss_anchor = _masked_mean(anchor, valid[..., None])
    agent = valid.any(-1)[..., None, None]  # [..., K, 1, 1]
    p, v = pred[..., :2], pred[..., 4:6]
    central = (p[..., 2:, :] - p[..., :-2, :]) / (2 * dt)
    loss_kin = _masked_mean(F.smooth_l1_loss(v[..., 1:-1, :], central, reduction="none"), agent)
    dv = v[..., 1:, :] - v[..., :-1, :]
    d2v = dv[..., 1:, :] - dv[..., :-1, :]
    loss_smooth = (_masked_mean(dv.abs().sum(-1, keepdim=True), agent)
                   + _masked_mean(d2v.abs().sum(-1, keepdim=True), agent))
    loss = w_anchor * loss_anchor + w_kin * loss_kin + w_smooth * loss_smooth
    return TensorDict(loss=loss, loss_anchor=loss_anchor, loss_kin=loss_kin, loss_smooth=loss_smooth)
