"""The real domain: the worlds (``world``: highway-env's; ``torch_world``: the batched one; ``worlds``: both behind one
interface), the CBV choice (``cbv``) and the TorchRL env over either (``batched``)."""

from __future__ import annotations


def __getattr__(name: str):
    # Lazy, so that `forsim.envs.cbv` and `forsim.envs.world` do not pull in TorchRL.
    if name in ("BatchedTrafficEnv", "make_batched_env", "constant_velocity_action"):
        from forsim.envs import batched

        return getattr(batched, name)
    raise AttributeError(f"module 'forsim.envs' has no attribute {name!r}")


__all__ = ["BatchedTrafficEnv", "constant_velocity_action", "make_batched_env"]
