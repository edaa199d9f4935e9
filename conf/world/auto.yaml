# The default real domain: the batched torch world (world=torch, its settings below) where it models the
# scenario (forsim.envs.torch_world.COVERED: env=highway|merge), highway-env itself (world=highway_env) elsewhere
# (env=roundabout|intersection|mix). `name` resolves to the world chosen; pick one with world=torch|highway_env.
defaults:
  - torch
  - _self_
name: ${forsim.world:${env.name}}
