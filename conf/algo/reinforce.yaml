# REINFORCE: -log pi(executed candidate) x discounted dense return (torchrl's reward2go), mean baseline.
defaults:
  - /reward@step_reward: dense   # reward of the executed real step in ("next", "reward")
  - _self_
name: reinforce
recipe: finetune        # forsim.recipes: driving logs, pre-training, fine-tuning, evaluation
act: sample
loss:
  _target_: forsim.algos.reinforce.REINFORCELoss
  _partial_: true       # the trainer passes the policy
  gamma: 0.98
  baseline: mean        # mini-batch mean return (or none)
optimizer:
  _target_: torch.optim.AdamW
  _partial_: true
  lr: 1.0e-4
  weight_decay: 1.0e-5
max_grad_norm: 0.5
epochs: 16              # passes over each iteration's rows (RIFT's 16; the rate per pass: conf/schedule/)
batch_size: ${budget.finetune.batch_size}  # rows per mini-batch: the budget's (small: 16 of about 256 rows, RIFT's 16
                        # mini-batches a pass; paper: RIFT's 256)
