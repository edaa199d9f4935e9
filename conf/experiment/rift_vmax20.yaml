# @package _global_
# Table I ablation row (not in the paper): RIFT-Pluto with RIFT's CARLA bound of the velocity reward, 20 m/s,
# instead of the lane's speed limit (30 m/s on the highway): docs/reference.md.
defaults:
  - override /algo: rift
  - override /rollout: trajectory_tracking
  - override /others: constant_action
reward:
  v_max: 20.0
experiment: rift_vmax20
