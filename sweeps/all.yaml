# @package _global_
# Tables I, II and III at once: every distinct configuration of their rows once, the ablation rows
# included (16 presets; the ForSim run is also Table II's Trajectory-Aligned and Table III's Stepwise
# row, RIFT's also Table II's Trajectory Tracking*) x seeds 0, 1, 2, in one folder: python -m forsim.tables outputs/sweeps/all.
#   python -m forsim.run -m sweep=all [hydra.launcher.n_jobs=2]
threads: 1              # one torch thread per job: parallel jobs share the cores
workers: 1              # and one process plays a job's driving logs and evaluation
defaults:
  - override /env: mix   # the scenario mix, as the paper's tables are over a town's routes (env=highway: one road)
  - override /hydra/launcher: joblib
hydra:
  sweep:
    dir: outputs/sweeps/all
    subdir: ${hydra.job.override_dirname}
  sweeper:
    params:
      experiment: ${forsim.presets:I,II,III},${forsim.ablations:I,II,III}
      seed: 0,1,2
