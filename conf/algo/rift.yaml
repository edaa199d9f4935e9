# RIFT: group-relative advantages over every candidate, per-candidate ratio, dual clip, no KL.
# Nodes with _target_ are built by the trainer (forsim.finetune): the loss from the planner, the
# optimizer from the loss's parameters (both _partial_); the other keys drive the loop.
name: rift
recipe: finetune        # forsim.run: driving logs, pre-training, fine-tuning, evaluation (forsim.recipes)
act: greedy             # acting rule in collection: greedy (highest score) or sample
loss:
  _target_: forsim.algos.rift.RIFTLoss
  _partial_: true       # the trainer passes the policy
  clip_epsilon: 0.2
  dual_clip: 3.0
optimizer:
  _target_: torch.optim.AdamW
  _partial_: true       # the trainer passes the parameters
  lr: 1.0e-4
  weight_decay: 1.0e-5
max_grad_norm: 0.5
epochs: 8               # passes over each iteration's rows
batch_size: 32          # rows per mini-batch (optimiser steps per iteration: epochs x rows / batch_size)
