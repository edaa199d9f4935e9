"""The scenarios the batched torch world models (``world=torch``; :mod:`forsim.envs.torch_world`), kept apart from
it so that config checks (``world=auto``'s choice, ``world=torch``'s problems) read them without importing torch or
highway-env: a run refused for a bad value exits in a second, not after ten of imports."""

# cfg.env.name: every scenario, and env=mix of them (each world plays its episode's scenario)
COVERED = ("highway", "merge", "roundabout", "intersection", "mix")
DTYPE_NAMES = ("float32", "float64")  # world.dtype
