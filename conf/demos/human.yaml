# Driving logs from another domain (the default): a driver population unlike the closed-loop world's,
# on other roads, as a planner trained on nuPlan logs meets CARLA's traffic. Only the logs come from here:
# collection and evaluation keep cfg.env and highway-env's own drivers.
#
# Every episode draws its road, then every vehicle (the logged AV included) becomes a
# forsim.envs.world.HumanDriver with its own parameters, all drawn independently, deterministic per
# episode seed. A distribution is {dist: uniform, low, high}, {dist: normal, mean, std, low, high} (a
# normal truncated to [low, high]), {dist: integers, low, high} (ends included) or {dist: choice, values};
# a plain number is a constant.
#
# Sources. "T&K": Treiber & Kesting, Traffic Flow Dynamics (Springer 2013), the IDM's typical parameters
# for cars on highways (v0 = 120 km/h, T = 1.0 s, s0 = 2 m, a = 1.0 m/s^2, b = 1.5 m/s^2, delta = 4).
# "THH": Treiber, Hennecke & Helbing, Phys. Rev. E 62 (2000), the IDM's original highway parameters
# (T = 1.6 s, s0 = 2 m, a = 0.73 m/s^2, b = 1.67 m/s^2). "MOBIL": Kesting, Treiber & Helbing,
# Transportation Research Record 1999 (2007). "HDM": Treiber, Kesting & Helbing, Physica A 360 (2006),
# the Human Driver Model (IDM with a reaction time). "world": the closed-loop world's drivers
# (highway-env's IDMVehicle and its spawn speeds). Where no source is named the value is our own choice,
# with the reason given. The IDM exponent delta stays highway-env's 4 (T&K, THH); not drawn.
name: human

# highway-env config keys of the logged roads, per scenario (cfg.env.name; under env=mix, each episode's
# scenario), drawn per episode. The evaluation's values are in conf/env/<scenario>.yaml.
road:
  highway:
    lanes_count:          # [lanes] our choice: never the evaluation's 4, narrower and wider roads
      dist: choice
      values: [2, 3, 5]
    vehicles_count:       # [vehicles] our choice: around the evaluation's 20, from light to heavy traffic
      dist: integers
      low: 10
      high: 40
    vehicles_density:     # [] highway-env's spawn density (spacing x 1/density); our choice around the evaluation's 1.0
      dist: uniform
      low: 0.6
      high: 2.0
  merge:
    lanes_count:          # [lanes] our choice: never the evaluation's 2
      dist: choice
      values: [1, 3]
    vehicles_count:       # [vehicles] our choice: around the evaluation's 12
      dist: integers
      low: 6
      high: 24
    before_merge_length:  # [m] of highway before the ramp converges (highway-env's 150); our choice
      dist: uniform
      low: 80.0
      high: 220.0
  roundabout:
    roundabout_radius:    # [m] of the inner ring lane: our choice, never the evaluation's 20
      dist: choice
      values: [16, 24, 28]
    roundabout_lanes:     # [lanes] of the ring: our choice, one or the evaluation's two
      dist: choice
      values: [1, 2]
    vehicles_count:       # [vehicles] our choice: around the evaluation's 8
      dist: integers
      low: 4
      high: 14
  intersection:           # the junction's geometry is fixed in highway-env: only its traffic is drawn
    initial_vehicle_count:  # [vehicles] at reset: our choice around the evaluation's 10
      dist: integers
      low: 5
      high: 15
    spawn_probability:    # [] per approach after each decision step: our choice around the evaluation's 0.6
      dist: uniform
      low: 0.3
      high: 0.9
    destination:          # the AV's exit: our choice, any of the three (the evaluation's: o1, a left turn)
      dist: choice
      values: [o1, o2, o3]

# Per-driver IDM / MOBIL parameters (forsim.envs.world.DRIVER_PARAMETERS).
drivers:
  desired_speed:        # [m/s] IDM v0. T&K's 120 km/h (33 m/s) is above these roads' 30 m/s limit, which
    dist: normal        # highway-env's IDM never exceeds (it caps v0 there): truncated at the limit. Mean and
    mean: 27.0          # spread our choice, faster than the world's drivers (v0 = spawn speed, 21-24 m/s)
    std: 2.5
    low: 20.0
    high: 30.0
  time_headway:         # [s] IDM T: centred between T&K's 1.0 s and THH's 1.6 s (world: 1.5 s for all).
    dist: normal        # Spread our choice; the lower bound our choice too, above the longest reaction time
    mean: 1.3           # below, so that a late driver still keeps some time to react
    std: 0.3
    low: 0.9
    high: 2.2
  minimum_gap:          # [m] IDM s0, bumper to bumper: T&K's and THH's 2 m (world: 5 m). Spread our choice
    dist: normal
    mean: 2.0
    std: 0.5
    low: 1.0
    high: 3.5
  max_acceleration:     # [m/s^2] IDM a: T&K's 1.0 (THH: 0.73; world: 3.0). Spread our choice
    dist: normal
    mean: 1.0
    std: 0.3
    low: 0.5
    high: 2.0
  comfortable_deceleration:  # [m/s^2] IDM b: T&K's 1.5 (THH: 1.67; world: 5.0). Spread our choice
    dist: normal
    mean: 1.5
    std: 0.4
    low: 0.8
    high: 3.0
  politeness:           # [] MOBIL p: MOBIL's range of realistic values, 0 (egoistic, the world's) to 0.5
    dist: uniform
    low: 0.0
    high: 0.5
  lane_change_threshold:  # [m/s^2] MOBIL's minimum acceleration gain: our choice around MOBIL's 0.1 and the
    dist: uniform         # world's 0.2
    low: 0.05
    high: 0.4
  reaction_time:        # [s] HDM's reaction time (applied at the 0.1 s frame resolution). Range our choice:
    dist: uniform       # human reaction times of a few tenths of a second, below the shortest time headway
    low: 0.3
    high: 0.8
  lateral_wander:       # [m] standard deviation of the lane-keeping wander (an Ornstein-Uhlenbeck target
    dist: uniform       # offset from the lane centre). Our choice, of the order of the ~0.2 m standard
    low: 0.05           # deviation of lateral position usually reported for sober highway driving
    high: 0.3
  wander_time: 3.0      # [s] correlation time of that wander: our choice (a slow drift, not a shake)
