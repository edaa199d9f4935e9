# Re-predicted from the branch's virtual state at every virtual step (rollout.replan_period) and
# followed until the next one.
name: stepwise
_target_: forsim.rollout.others.StepwisePrediction
held: rift              # what constant action holds (RIFT: near constant velocity; acceleration: the current one): forsim.rollout.others
