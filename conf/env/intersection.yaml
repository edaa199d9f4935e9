# highway-env `intersection-v0`: a four-way junction of two-way roads (100 m approaches, 4 m lanes,
# 10 m/s limits). The horizontal road has priority (highway-env's lane priorities: 3 for its straight
# lanes and right turns, 2 for its left turns, 1 and 0 for the vertical road's), enforced by its
# RegulatedRoad. The AV comes from the south (60 m into the approach, at the speed limit) with a route
# to `destination`; background vehicles are spawned at the approaches with routes through the junction
# and `randomize_behavior()` (10 at reset, then after every decision step with `spawn_probability`),
# and removed once they have left it.
name: intersection
_target_: forsim.envs.batched.BatchedTrafficEnv
scenario: intersection
dt: 0.1                 # simulation step [s]: highway-env at 10 Hz
decision_period: 0.5    # real decision step [s]; a multiple of dt (the policy acts at 2 Hz)
duration: 15.0          # episode length [s]: the AV (<= 10 m/s) is through the junction and on its exit
n_cbv: 2                # CBV slots (critical background vehicles driven by the traffic policy)
cbv_radius: 60.0        # [m] a background vehicle within this distance of the AV may become a CBV
cbv_release_radius: 80.0  # [m] a CBV beyond this distance of the AV is released back to IDM
cbv_routes: true        # vehicles whose routes cross or merge with the AV's are CBV candidates (forsim.envs.cbv)
highway:                # passed to highway-env's configure()
  initial_vehicle_count: 10  # background vehicles spawned at reset (then 3 s of simulation)
  spawn_probability: 0.6     # chance of a new vehicle at an approach after each decision step
  destination: o1            # the AV's exit: o1 west (a left turn), o2 north (straight), o3 east (right)
  # highway-env sets its IDM constants (jam distance 7 m, accelerations 6 / -3 m/s^2) on the class it
  # spawns: a subclass of IDMVehicle keeps that change to this world.
  other_vehicles_type: forsim.envs.world.JunctionIDMVehicle
scene:
  max_agents: 24        # N: agents kept in a Scene (AV first, then nearest), padded and masked
  history: 10           # H: frames of history per agent, at dt
  max_lanes: 20         # L: lane polylines kept around the AV: all 20 (approaches, exits, 12 turns and straights)
  lane_spacing: 1.0     # [m] between resampled lane points: 1 m chords of the 9 m right turns are within 14 mm
  crop_back: 60.0       # [m] of lane kept behind the AV
  crop_ahead: 100.0     # [m] of lane kept ahead of the AV
