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
epochs: 16              # passes over each iteration's rows (RIFT's 16; the rate per pass: conf/schedule/)
batch_size: ${budget.finetune.batch_size}  # rows per mini-batch: the budget's (small: 16 of about 256 rows, RIFT's 16
                        # mini-batches a pass; paper: RIFT's 256)
