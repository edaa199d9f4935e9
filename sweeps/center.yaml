# @package _global_
# Table II: centre-agent paradigms under RIFT's objective (the presets of forsim.rows, Table II) x seeds
# 0, 1, 2. perfect_tracking* and trajectory_tracking* bypass the policy in the virtual world, so, as in
# the paper, their other agents keep constant action; the re-planning paradigms use stepwise prediction.
# Its Trajectory Tracking* and Trajectory-Aligned rows are the rift and forsim presets of Table I.
#   python -m forsim.run -m sweep=center [hydra.launcher.n_jobs=2]   (joblib's default: one job per core)
threads: 1              # one torch thread per job: parallel jobs share the cores
workers: 1              # and one process plays a job's driving logs and evaluation
defaults:
  - override /env: mix   # the scenario mix, as the paper's tables are over a town's routes (env=highway: one road)
  - override /hydra/launcher: joblib
hydra:
  sweep:
    dir: outputs/sweeps/center
    subdir: ${hydra.job.override_dirname}
  sweeper:
    params:
      experiment: ${forsim.presets:II}
      seed: 0,1,2
