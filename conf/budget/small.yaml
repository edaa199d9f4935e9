# Minutes on a laptop CPU: shows real behaviour (the default).
name: small
demos:
  episodes: 40
  duration: 40.0
pretrain:
  epochs: 8
  batch_size: 256
  patience: 3
  predictor_epochs: 32    # the predictor's, trained after the planner (forsim.pretrain.fit_predictor): 4 x the
                          # planner's; held-out ADE 0.70 of constant velocity's on env=mix (0.94 at 8, beside
                          # the planner: python -m forsim.bench predictor; docs/reference.md)
  predictor_patience: 12
  val_fraction: 0.1
  lr: 1.0e-3
  radius: 60.0            # [m] only vehicles this close to the AV are samples (CBVs are)
finetune:
  iterations: 8
  steps_per_iteration: 128
  torch_worlds: 16        # worlds collected from at once, on either world (steps_per_iteration / this each)
  batch_size: 16             # rows per fine-tuning mini-batch (algo.batch_size): about 256 rows an iteration
                          # in 16, RIFT's 16 mini-batches a pass over its 4,096-row buffer (256 x 16)
probe:                   # held-out states on which fine-tuning's movement is measured (forsim.probe)
  episodes: 4
  duration: 20.0          # [s] per probe episode
  states: 512             # at most this many (state, vehicle) pairs
eval:
  # episodes per world (forsim.by_world), the first ones of the run seed's evaluation seeds; a number given
  # (budget.eval.episodes=N) holds on either world. world=torch plays its episodes side by side. Shared by every
  # row of a seed (the same evaluation seeds): paired comparisons.
  episodes: "${forsim.by_world:{highway_env: 50, torch: 200}}"
  duration: 40.0
frea:                    # algo=frea's own stages (forsim.frea): what is left of ~10 min once the evaluation above ran (highway-env)
  feasibility:
    steps: 300            # decision steps of AV transitions logged for the feasibility model
    updates: 1000         # Q_h / V_h optimiser steps (batch 1024)
  iterations: 4
  steps_per_iteration: 256  # decision steps collected per PPO iteration (FREA's buffer: 2048 transitions)
  torch:                  # on world=torch (forsim.frea.feasibility.frea_budget): these replace the keys above
    worlds: 32            # worlds collected from at once (the logs and each iteration's steps shared by them):
                          # 32 x 64 steps, so a window (32 s from a fresh episode) covers most of an episode
    feasibility:
      steps: 4096
      updates: 2000
    iterations: 24
    steps_per_iteration: 2048  # FREA's buffer
