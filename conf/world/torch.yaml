# The real domain in batched torch (forsim.envs.torch_world): highway-env's IDM + MOBIL traffic, E worlds
# stepped as one tensor program on `device`; it covers env=highway (straight roads) only.
# Today the evaluation plays its episodes on it, `batch` at a time; the driving logs and the fine-tuning's
# collection still use highway-env (the same physics, tested equal).
name: torch
batch: 64               # E: worlds stepped at once (the evaluation plays min(batch, episodes) side by side)
dtype: float32          # the world's precision (float64 to compare with highway-env bit for bit)
