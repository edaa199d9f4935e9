# @package _global_
# Table I: one run per row (the experiment presets of forsim.rows, Table I) x seeds 0, 1, 2.
#   python -m forsim.run -m sweep=main [hydra.launcher.n_jobs=2]   (local, joblib; default one job per core)
#   python -m forsim.run -m sweep=main hydra/launcher=submitit_slurm ...      (SLURM, needs [cluster])
threads: 1              # one torch thread per job: parallel jobs share the cores
workers: 1              # and one process plays a job's driving logs and evaluation
defaults:
  - override /env: mix   # the scenario mix, as the paper's tables are over a town's routes (env=highway: one road)
  - override /hydra/launcher: joblib
hydra:
  sweep:
    dir: outputs/sweeps/main
    subdir: ${hydra.job.override_dirname}
  sweeper:
    params:
      experiment: ${forsim.presets:I}
      seed: 0,1,2
