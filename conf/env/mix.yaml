# A mix of scenarios, as the paper's CARLA towns mix junctions, turns, merges and straight roads along
# the AV's routes: each episode plays one scenario, drawn by its highway-env seed from the weights in
# `mix` (forsim.envs.mix.scenario_of), the same way in the driving logs, collection and evaluation. Each
# scenario is its own conf/env/<name>.yaml under `scenarios` (override e.g.
# env.scenarios.roundabout.highway.vehicles_count=12); the evaluation log names each episode's scenario
# and the tables break every row down by scenario. The mix fixes the Scene's shape (`scene`; each
# scenario keeps its lane spacing and crop, padded to the longest) and the time step, decision period
# and CBV slots, which every scenario must share.
defaults:
  - highway@scenarios.highway
  - merge@scenarios.merge
  - roundabout@scenarios.roundabout
  - intersection@scenarios.intersection
  - _self_
name: mix
_target_: forsim.envs.batched.BatchedTrafficEnv
_recursive_: false      # the scenarios' configs are data for forsim.envs.mix, not objects to build
scenario: mix
mix:                    # scenario -> weight (>= 0; 0 leaves it out), normalised to probabilities
  highway: 1.0
  merge: 1.0
  roundabout: 1.0
  intersection: 1.0
dt: 0.1                 # simulation step [s]: highway-env at 10 Hz (every scenario's)
decision_period: 0.5    # real decision step [s] (every scenario's)
duration: null          # [s] each scenario's own (evaluation: the budget's, budget.eval.duration)
n_cbv: 2                # CBV slots (every scenario's)
cbv_radius: 60.0        # [m] a background vehicle within this distance of the AV may become a CBV
cbv_release_radius: 80.0  # [m] a CBV beyond this distance of the AV is released back to IDM
scene:
  max_agents: 24        # N: agents kept in a Scene (AV first, then nearest), padded and masked
  history: 10           # H: frames of history per agent, at dt
  max_lanes: 24         # L: lane polylines kept around the AV: the most any scenario keeps (the roundabout's)
