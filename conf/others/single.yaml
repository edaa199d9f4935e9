# One prediction at t=0, followed for the whole horizon.
name: single
_target_: forsim.rollout.others.SinglePrediction
held: rift              # what constant action holds (RIFT: near constant velocity; acceleration: the current one): forsim.rollout.others
