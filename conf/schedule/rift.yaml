# RIFT's learning protocol for every fine-tuner with a loss (forsim.schedule; docs/reference.md, "RIFT's learning
# protocol"): iteration r peaks at algo.optimizer.lr x round_decay^r (at least min_lr); within it, stepped once per
# epoch, a linear warm-up over warmup_epochs, then a half cosine down to cosine_floor x the peak; each iteration a
# fresh optimiser, as RIFT builds a new training engine per round.
name: rift
build:
  _target_: forsim.schedule.rift_schedule
  _partial_: true         # the trainer passes the optimiser, the iteration and algo.epochs
  warmup_epochs: 3        # RIFT's warmup_epochs
  cosine_floor: 0.9       # RIFT's min_lr = lr x cl_lr_decay: the cosine ends at 0.9 x the round's peak
  round_decay: 0.9        # RIFT's cl_lr_decay: each round's peak 0.9 x the last's
  min_lr: 1.0e-6          # RIFT's min_lr: the floor of a round's peak
fresh_optimizer: true     # a new optimiser (empty AdamW moments) each iteration
