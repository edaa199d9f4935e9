# The real domain in batched torch (forsim.envs.torch_world): highway-env's IDM + MOBIL traffic, E worlds
# stepped as one tensor program on `device`; it covers env=highway and env=merge (straight and sine lanes, the
# merge's obstacle), not the junctions.
# The driving logs (either demos domain) and the evaluation run on it, `batch` episodes at a time, and the
# fine-tuning collects from budget.finetune.torch_worlds worlds at once.
name: torch
batch: 64               # E: worlds stepped at once (the logs and the evaluation play min(batch, episodes) side by side)
dtype: float32          # the world's precision (float64 to compare with highway-env bit for bit)
