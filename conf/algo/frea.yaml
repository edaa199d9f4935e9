# FREA (Chen et al., CoRL 2024): a CBV policy trained from scratch with PPO, adversarial towards the AV but
# kept inside the AV's largest feasible region by an offline HJ-reachability value (forsim.frea). Its own
# stages (forsim.frea: feasibility, PPO) replace the driving logs, pre-training and fine-tuning.
defaults:
  - /feasibility@feasibility: hjr
  - _self_
name: frea
recipe: frea            # forsim.run: forsim.frea's own stages (feasibility, PPO from scratch), then the evaluation
cbv_control: direct     # forsim.envs.batched: the CBVs act through (acceleration, steering), not the PID tracker
control_limits:         # action u in R^2 -> control clip(u * limit, -limit, limit)
  acceleration: 3.0     # [m/s^2]
  steering: 0.3         # [rad]
feasibility_mode: adv   # adv: FREA's advantage switch | rs: reward shaping | none: plain adversarial PPO
shaping_scale: 8.0      # rs: r - clamp(V_h(s'), 0, scale) / scale where V_h(s') > 0
goal_distance: 8.0      # [m] the AV's goal point, ahead of it along its route
reward:                 # forsim.frea.reward.FREAReward
  progress_clip: 1.0    # [m] clip of d_t - d_{t+1}
  goal_radius: 2.0      # [m] the CBV reached the goal
  goal_bonus: 15.0
  collision_penalty: 15.0  # the CBV hit anything but the AV
  av_contact: 0.5       # [m] a CBV crash counts as with the AV when their boxes are this close (and the AV crashed)
policy:
  hidden: [256, 256]    # actor and critic MLPs (24 -> 256 -> 256 -> out, ReLU)
  log_std_init: 0.0     # state-independent log-std of the Gaussian
gae:
  gamma: 0.98
  lmbda: 0.98
loss:
  _target_: torchrl.objectives.ClipPPOLoss
  _partial_: true       # the trainer passes the actor and critic
  clip_epsilon: 0.2
  entropy_coeff: 0.01
  critic_coeff: 1.0
  loss_critic_type: smooth_l1
  normalize_advantage: false  # the advantages are normalised before the switch (forsim.frea.switch)
optimizer:
  _target_: torch.optim.Adam
  _partial_: true       # the trainer passes the actor's and critic's parameters
  lr: 3.0e-4            # decayed linearly to 0 over budget.frea.iterations
  eps: 1.0e-5
max_grad_norm: 0.5      # actor and critic clipped apart
epochs: 4               # passes over each iteration's rows (FREA: 4 x 2048 / 256 = 32 mini-batches)
batch_size: 256         # rows per mini-batch
