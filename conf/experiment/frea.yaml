# @package _global_
# Table I row: FREA, pure RL (PPO from scratch) kept in the AV's largest feasible region.
defaults:
  - override /algo: frea
experiment: frea
