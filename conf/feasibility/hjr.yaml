# FREA's feasibility model (frea/feasibility/HJ_Reachability.py, config/HJR.yaml): the AV's Hamilton-Jacobi
# reachability value V_h learned offline from logged AV transitions; LFR = {s : V_h(s) <= 0}.
# How much data and how many updates: budget.frea.feasibility.
name: hjr
delta: 0.1              # [m] the constraint is violated when the AV's box is this close to a neighbour's
neighbours: 3           # ... of one of the AV's this many nearest vehicles
unsafe: 18.0            # h where violated (FREA's M: 18 for delta 0.1 m)
safe: -1.0              # h elsewhere
state_neighbours: 2     # V_h / Q_h state: the AV and its 2 nearest vehicles, 6 numbers each (18)
radius: 25.0            # [m] logged transitions are kept when a vehicle is this close to the AV
hidden: [64, 64]        # Q_h (twin) and V_h MLP widths
init_safe: true         # output biases start at `safe` (forsim.frea.feasibility.FeasibilityModel); false: torch's init, as FREA
gamma: 0.98
tau: 0.005              # Polyak step of the target Q_h
expectile: 0.9          # weight of V_h above the target Q_h (0.1 below)
batch_size: 1024
max_grad_norm: 0.5
data_seed: 0            # logged episodes come from this run seed's training range (not the run's seed: shared)
optimizer:
  _target_: torch.optim.Adam
  _partial_: true       # the trainer passes the parameters (Q_h's and V_h's each get one)
  lr: 3.0e-4            # decayed linearly to 0 over the updates
  eps: 1.0e-5
