"""forsim: ForSim stepwise closed-loop forward simulation and its baselines on highway-env."""

# Before anything of forsim imports torch: libgomp reads its wait policy once, when torch loads it
# (forsim.threads). Light: no torch here.
from forsim.threads import apply_env_policy as _apply_env_policy

_apply_env_policy()

__version__ = "0.1.0"
