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
epochs: 16              # passes over each iteration's rows (RIFT's 16; the rate per pass: conf/schedule/)
batch_size: ${budget.finetune.batch_size}  # rows per mini-batch: the budget's (small: 16 of about 256 rows, RIFT's 16
                        # mini-batches a pass; paper: RIFT's 256)
