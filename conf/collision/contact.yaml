# The virtual world's collision check on bare boxes (5 x 2 m): a virtual collision is contact, as in the real world.
_target_: forsim.rollout.collide.BoxInflation
name: contact
length_min: 1.0
length_growth: 0.0
width_min: 1.0
width_growth: 0.0
ratio: 1.0
slow_speed: 1.0
slow_factor: 1.0
