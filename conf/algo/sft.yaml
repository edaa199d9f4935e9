# SFT: cross-entropy to the candidate closest to a rule-based (IDM + MOBIL) teacher's plan.
defaults:
  - /teacher@teacher: idm_mobil
  - _self_
name: sft
recipe: finetune        # forsim.recipes: driving logs, pre-training, fine-tuning, evaluation
act: greedy
loss:
  _target_: forsim.algos.sft.SFTLoss
  _partial_: true       # the trainer passes the policy
optimizer:
  _target_: torch.optim.AdamW
  _partial_: true
  lr: 1.0e-4
  weight_decay: 1.0e-5
max_grad_norm: 0.5
epochs: 8               # passes over each iteration's rows
batch_size: 32          # rows per mini-batch (optimiser steps per iteration: epochs x rows / batch_size)
