# The default real domain: the batched torch world (world=torch, its settings below) where it models the
# scenario (forsim.envs.coverage.COVERED: every scenario, env=mix included), highway-env itself (world=highway_env)
# elsewhere. `name` resolves to the world chosen; pick one with world=torch|highway_env.
defaults:
  - torch
  - _self_
name: ${forsim.world:${env.name}}
