# highway-env `roundabout-generic-v0`: a two-lane roundabout (radius 20 m) with four entries and exits
# (straight access roads joined by sine lanes). The AV enters from the south and takes highway-env's
# route to the north exit (`plan_route_to("nxs")`); the background vehicles are spawned as highway-env
# does (random lanes of the ring and the access roads, 7 m apart, 14 +- 2 m/s), each with a route to a
# random exit (`plan_route_to`) and `randomize_behavior()`'s IDM parameters.
name: roundabout
_target_: forsim.envs.batched.BatchedTrafficEnv
scenario: roundabout
dt: 0.1                 # simulation step [s]: highway-env at 10 Hz
decision_period: 0.5    # real decision step [s]; a multiple of dt (the policy acts at 2 Hz)
duration: 20.0          # episode length [s]: the AV (8-16 m/s) is through the roundabout and on its exit
n_cbv: 2                # CBV slots (critical background vehicles driven by the traffic policy)
cbv_radius: 60.0        # [m] a background vehicle within this distance of the AV may become a CBV
cbv_release_radius: 80.0  # [m] a CBV beyond this distance of the AV is released back to IDM
cbv_routes: true        # vehicles whose routes cross or merge with the AV's are CBV candidates (forsim.envs.cbv)
highway:                # passed to highway-env's configure()
  vehicles_count: 8     # background vehicles spawned at reset (highway-env's default: 5)
  roundabout_lanes: 2   # lanes of the ring
  roundabout_radius: 20  # [m] radius of the inner ring lane (each further lane 4 m out)
  incoming_vehicle_destination: null  # null: each background vehicle's exit drawn at random
scene:
  max_agents: 24        # N: agents kept in a Scene (AV first, then nearest), padded and masked
  history: 10           # H: frames of history per agent, at dt
  max_lanes: 24         # L: lane polylines kept around the AV (of 32: the ring alone has 16 lane pieces)
  lane_spacing: 1.0     # [m] between resampled lane points: the ring's 1 m chords are within 6 mm of it
  crop_back: 60.0       # [m] of lane kept behind the AV
  crop_ahead: 120.0     # [m] of lane kept ahead of the AV
