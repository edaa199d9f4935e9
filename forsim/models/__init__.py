"""Neural networks: the Pluto-style planner (traffic policy) and the agent predictor.

Lazy, so that the rules of their sizes (:mod:`forsim.models.checks`) are read without importing torch."""

from __future__ import annotations

_EXPORTS = {"Planner": "planner", "ScoreHead": "planner", "to_agent": "planner", "to_world": "planner",
            "Predictor": "predictor", "predictor_loss": "predictor"}


def __getattr__(name: str):
    if name in _EXPORTS:
        from importlib import import_module

        return getattr(import_module(f"forsim.models.{_EXPORTS[name]}"), name)
    raise AttributeError(f"module 'forsim.models' has no attribute {name!r}")


__all__ = ["Planner", "Predictor", "ScoreHead", "predictor_loss", "to_agent", "to_world"]
