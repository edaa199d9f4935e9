# Seconds: for tests and smoke checks. Numbers are deliberately too small to learn anything.
name: tiny
demos:
  episodes: 2
  duration: 8.0           # [s] per logged episode
pretrain:
  epochs: 2
  batch_size: 64
  patience: 2
  predictor_epochs: 2     # the predictor's, trained after the planner (forsim.pretrain.fit_predictor)
  predictor_patience: 2
  val_fraction: 0.2
  lr: 1.0e-3
  radius: 60.0            # [m] only vehicles this close to the AV are samples (CBVs are)
finetune:
  iterations: 1
  steps_per_iteration: 8  # real decision steps collected per iteration
  torch_worlds: 2         # worlds collected from at once, on either world (steps_per_iteration / this each)
  batch_size: 16             # rows per fine-tuning mini-batch (algo.batch_size reads it)
probe:                   # held-out states on which fine-tuning's movement is measured (forsim.probe)
  episodes: 1
  duration: 4.0           # [s] per probe episode
  states: 64              # at most this many (state, vehicle) pairs
eval:
  # episodes per world (forsim.by_world), the first ones of the run seed's evaluation seeds; a number given
  # (budget.eval.episodes=N) holds on either world. world=torch plays its episodes side by side.
  episodes: "${forsim.by_world:{highway_env: 1, torch: 2}}"
  duration: 8.0
frea:                    # algo=frea's own stages (forsim.frea)
  feasibility:
    steps: 24             # decision steps of AV transitions logged for the feasibility model
    updates: 20           # Q_h / V_h optimiser steps
  iterations: 1
  steps_per_iteration: 16 # decision steps collected per PPO iteration
  torch:                  # on world=torch (forsim.frea.feasibility.frea_budget): these replace the keys above
    worlds: 2             # worlds collected from at once (the logs and each iteration's steps shared by them)
