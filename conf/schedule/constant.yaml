# The optimiser's own rate (algo.optimizer.lr) in every epoch of every iteration, one optimiser kept across the
# iterations (its moments in the checkpoint): forsim's protocol before RIFT's.
name: constant
build:
  _target_: forsim.schedule.constant_schedule
  _partial_: true         # the trainer passes the optimiser, the iteration and algo.epochs
fresh_optimizer: false
