# The virtual world's collision check as RIFT's trajectory evaluator makes it (forsim.rollout.collide,
# docs/reference.md): the other vehicles' boxes inflated, a moving one 2.2 x as long and 1.1 x as wide, growing to
# 1.43 x over the horizon's last quarter; the centre's box bare. A virtual collision is a close cut-in or tailgate.
_target_: forsim.rollout.collide.BoxInflation
name: rift
length_min: 2.0         # high_speed_min_extent_x_other_vehicle_lane_change (near_lane_change=True, RIFT's call)
length_growth: 1.2      # high_speed_min_extent_x_other_vehicle: x (frame / horizon)
width_min: 1.0          # high_speed_min_extent_y_other_vehicle
width_growth: 1.3       # high_speed_extent_y_factor_other_vehicle: x (frame / horizon)
ratio: 1.1              # bbox_inflation_ratio, on both after the above
slow_speed: 1.0         # [m/s] extent_other_vehicles_bbs_speed_threshold: a slower vehicle gets slow_factor
slow_factor: 1.0        # slow_speed_extent_factor_ego
