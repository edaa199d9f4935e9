# RIFT's sparse infraction reward: a penalty per frame in collision and per frame off the road.
name: sparse
_target_: forsim.reward.SparseRewardModel
gamma: 0.98
lane_terms: reference    # d, theta in the forward simulation: each candidate against its own reference line (RIFT); closest: the rollout against its closest lane
collision: -15.0
offroad: -15.0
