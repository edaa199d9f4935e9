# The real domain in batched torch (forsim.envs.torch_world): highway-env's IDM + MOBIL traffic, E worlds
# stepped as one tensor program on `device`; it covers every scenario (straight, sine and circular lanes, the
# merge's obstacle, routes, the intersection's priority rules) and env=mix.
# The driving logs (either demos domain) and the evaluation run on it, `batch` episodes at a time, and the
# fine-tuning collects from budget.finetune.torch_worlds worlds at once.
name: torch
batch: 256              # E: worlds stepped at once (the logs and the evaluation play min(batch, episodes) side by side):
                        # budget=small's 200 evaluation episodes in one round (a step of 200 worlds costs about one
                        # of 64: 58 s for the 200 against 112 s in rounds of 64)
dtype: float32          # the world's precision (float64 to compare with highway-env bit for bit)
