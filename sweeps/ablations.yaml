# @package _global_
# The ablation rows of Tables I-III (forsim.rows, ablation=True: settings the paper fixes, varied; today
# IL pre-trained on logs of the closed-loop world's own drivers, demos=matched, and RIFT's and ForSim's rows
# with RIFT's CARLA bound of the velocity reward, reward.v_max=20) x seeds 0, 1, 2. Their
# tables: python -m forsim.tables outputs/sweeps/main outputs/sweeps/ablations.
#   python -m forsim.run -m sweep=ablations [hydra.launcher.n_jobs=2]
threads: 1              # one torch thread per job: parallel jobs share the cores
workers: 1              # and one process plays a job's driving logs and evaluation
defaults:
  - override /env: mix   # the scenario mix, as the paper's tables are over a town's routes (env=highway: one road)
  - override /hydra/launcher: joblib
hydra:
  sweep:
    dir: outputs/sweeps/ablations
    subdir: ${hydra.job.override_dirname}
  sweeper:
    params:
      experiment: ${forsim.ablations:I,II,III}
      seed: 0,1,2
