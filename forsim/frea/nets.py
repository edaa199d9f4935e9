"""The MLPs of FREA's networks (the feasibility model's ``Q_h`` and ``V_h``, the actor and the critic), in a
module of their own that imports only torch: :mod:`forsim.frea.feasibility` and :mod:`forsim.frea.policy` both
build them, and the feasibility stage drives the policy, so neither may hold them for the other."""

from __future__ import annotations

from collections.abc import Sequence

from torch import nn

__all__ = ["mlp"]


def mlp(d_in: int, hidden: Sequence[int], d_out: int) -> nn.Sequential:
    """``[..., d_in] -> Linear/ReLU per ``hidden`` width -> [..., d_out]``."""
    layers, d = [], d_in
    for h in hidden:
        layers += [nn.Linear(d, h), nn.ReLU()]
        d = h
    layers.append(nn.Linear(d, d_out))
    return nn.Sequential(*layers)
