# @package _global_
# Table I ablation row (not in the paper): ForSim-Pluto with RIFT's CARLA bound of the velocity reward, 20 m/s,
# instead of the lane's speed limit (30 m/s on the highway): docs/reference.md.
defaults:
  - override /algo: rift
  - override /rollout: aligned
  - override /others: stepwise
reward:
  v_max: 20.0
experiment: forsim_vmax20
