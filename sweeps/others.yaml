# @package _global_
# Table III: other-agent paradigms with the aligned centre rollout under RIFT's objective (the presets of
# forsim.rows, Table III) x seeds 0, 1, 2. Its Stepwise row is the forsim preset of Table I.
#   python -m forsim.run -m sweep=others [hydra.launcher.n_jobs=2]   (joblib's default: one job per core)
threads: 1              # one torch thread per job: parallel jobs share the cores
workers: 1              # and one process plays a job's driving logs and evaluation
defaults:
  - override /env: mix   # the scenario mix, as the paper's tables are over a town's routes (env=highway: one road)
  - override /hydra/launcher: joblib
hydra:
  sweep:
    dir: outputs/sweeps/others
    subdir: ${hydra.job.override_dirname}
  sweeper:
    params:
      experiment: ${forsim.presets:III}
      seed: 0,1,2
