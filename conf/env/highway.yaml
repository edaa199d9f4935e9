# highway-env `highway-v0`: a straight multi-lane road with IDM/MOBIL background traffic.
name: highway
_target_: forsim.envs.batched.BatchedTrafficEnv
scenario: highway
dt: 0.1                 # simulation step [s]: highway-env at 10 Hz
decision_period: 0.5    # real decision step [s]; a multiple of dt (the policy acts at 2 Hz)
duration: 40.0          # episode length [s]
n_cbv: 2                # CBV slots (critical background vehicles driven by the traffic policy)
cbv_radius: 60.0        # [m] a background vehicle within this distance of the AV may become a CBV
cbv_release_radius: 80.0  # [m] a CBV beyond this distance of the AV is released back to IDM
highway:                # passed to highway-env's configure() (CARLA's RIFT towns -> highway-env roads)
  lanes_count: 4
  vehicles_count: 20
  vehicles_density: 1.0
  initial_lane_id: null
  ego_spacing: 2
scene:
  max_agents: 24        # N: agents kept in a Scene (AV first, then nearest), padded and masked
  history: 10           # H: frames of history per agent, at dt
  max_lanes: 8          # L: lane polylines kept around the AV
  lane_spacing: 2.0     # [m] between resampled lane points
  crop_back: 80.0       # [m] of lane kept behind the AV
  crop_ahead: 200.0     # [m] of lane kept ahead of the AV
