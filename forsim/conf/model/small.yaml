# Pluto-style planner and predictor, laptop size: G = n_ref x n_lon = 12 candidates per CBV.
name: small
d_model: 64
n_heads: 4
encoder_layers: 2
decoder_layers: 2
n_ref: 3                # reference lines: current lane, left and right neighbours
n_lon: 4                # learnable longitudinal queries
horizon: 40             # T: trajectory points at dt (4 s)
n_neighbors: 16         # K nearest agents in the centre agent's input
n_lanes: 8              # M nearest lane polylines in the centre agent's input
lane_points: 20         # points per featurized lane polyline
lane_spacing: 5.0       # [m] between featurized lane points
ref_points: 40          # points per featurized reference line
ref_spacing: 5.0        # [m] between reference-line points
lateral_tau: 0.8        # [s] lateral offset decay of the candidates' anchors (a neighbour's line: a lane change)
dropout: 0.0
