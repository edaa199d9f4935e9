# RIFT's stepwise dense reward (docs/reference.md); v_max is the lane's speed limit (CARLA: 20 m/s).
name: dense
_target_: forsim.reward.DenseRewardModel
gamma: 0.98
lane_terms: reference    # d, theta in the forward simulation: each candidate against its own reference line (RIFT); closest: the rollout against its closest lane
collision: -20.0          # plus -|v|
offroad: -5.0
comfort: -0.8             # x (1[|a| > comfort_acc] + 1[|yaw_acc| > comfort_yaw_acc])
comfort_acc: 4.0
comfort_yaw_acc: 4.0
lane_alignment: 0.5       # x (min(cos th, 0) + velocity_alignment min(v cos th, 0) + 0.25 (1 - |th| / (pi/2)))
velocity_alignment: 0.05
centering: -0.6           # x 1[cos th > 0.5] (|d| - 0.05 / exp(|d| - 0.5))
velocity: 0.1             # x max(cos th, 0) 1[velocity_min < |v| < v_max] |v|
velocity_min: 3.0
v_max: null               # [m/s] the velocity term's upper bound; null: the closest lane's speed limit (30 on the
                          # highway); RIFT's CARLA setting is 20: the ablation rows rift_vmax20, forsim_vmax20
time: -0.1                # x 1[|v| > 0 or |a| > 0]
