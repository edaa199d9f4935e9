# PPO: torchrl ClipPPOLoss on the executed (sampled) candidate, value MLP on the planner embedding,
# torchrl's GAE for the advantages.
defaults:
  - /reward@step_reward: dense   # reward of the executed real step in ("next", "reward")
  - _self_
name: ppo
recipe: finetune        # forsim.recipes: driving logs, pre-training, fine-tuning, evaluation
act: sample             # CBVs sample their candidate; the batch keeps its log-probability
loss:
  _target_: forsim.algos.ppo.PPOLoss
  _partial_: true       # the trainer passes the policy
  clip_epsilon: 0.2
  entropy_coef: 0.01
  critic_coef: 1.0
  loss_critic_type: smooth_l1
  gamma: 0.98
  lmbda: 0.98
  value_hidden: [256, 256]
optimizer:
  _target_: torch.optim.AdamW
  _partial_: true       # the trainer passes the parameters (score head and value net)
  lr: 1.0e-4
  weight_decay: 1.0e-5
max_grad_norm: 0.5
epochs: 16              # passes over each iteration's rows (RIFT's 16; the rate per pass: conf/schedule/)
batch_size: ${budget.finetune.batch_size}  # rows per mini-batch: the budget's (small: 16 of about 256 rows, RIFT's 16
                        # mini-batches a pass; paper: RIFT's 256)
