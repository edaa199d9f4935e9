# Cluster scale: the paper's model size and longer data, fine-tuning and evaluation.
defaults:
  - override /model@_global_.model: paper
name: paper
demos:
  episodes: 400
  duration: 40.0
pretrain:
  epochs: 60
  batch_size: 512
  patience: 6
  predictor_epochs: 240   # the predictor's, trained after the planner (forsim.pretrain.fit_predictor)
  predictor_patience: 24
  val_fraction: 0.1
  lr: 1.0e-3
  radius: 60.0            # [m] only vehicles this close to the AV are samples (CBVs are)
finetune:
  iterations: 100
  steps_per_iteration: 2048
  torch_worlds: 64        # worlds collected from at once, on either world (steps_per_iteration / this each)
  batch_size: 256            # rows per fine-tuning mini-batch (algo.batch_size): RIFT's 256 (its buffer of 4,096
                          # is about one iteration's rows here: 2048 steps x 2 CBV slots)
probe:                   # held-out states on which fine-tuning's movement is measured (forsim.probe)
  episodes: 16
  duration: 40.0          # [s] per probe episode
  states: 4096            # at most this many (state, vehicle) pairs
eval:
  # episodes per world (forsim.by_world), the first ones of the run seed's evaluation seeds; a number given
  # (budget.eval.episodes=N) holds on either world. world=torch plays its episodes side by side.
  episodes: "${forsim.by_world:{highway_env: 200, torch: 1000}}"
  duration: 40.0
frea:                    # algo=frea's own stages (forsim.frea)
  feasibility:
    steps: 50000          # decision steps of AV transitions logged for the feasibility model
    updates: 200000       # Q_h / V_h optimiser steps (batch 1024)
  iterations: 400
  steps_per_iteration: 2048  # FREA's buffer: 2048 transitions
  torch:                  # on world=torch (forsim.frea.feasibility.frea_budget): these replace the keys above
    worlds: 64            # worlds collected from at once (the logs and each iteration's steps shared by them)
