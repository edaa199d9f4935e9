# Other agents hold their current acceleration and steering; propagated by the bicycle.
name: constant_action
_target_: forsim.rollout.others.ConstantAction
held: rift              # what constant action holds (RIFT: near constant velocity; acceleration: the current one): forsim.rollout.others
