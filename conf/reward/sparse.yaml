# RIFT's sparse infraction reward: a penalty per frame in collision and per frame off the road.
name: sparse
_target_: forsim.reward.SparseRewardModel
gamma: 0.98
collision: -15.0
offroad: -15.0
