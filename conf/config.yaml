# forsim: the default run is ForSim (RIFT fine-tuning + aligned centre rollout + stepwise
# prediction of the other agents) on the highway scenario at the `small` budget.
defaults:
  - _self_                 # first: the groups and presets below override these keys
  - env: highway
  - world: auto            # who steps the real domain: torch (batched) where it covers env (every scenario), else highway_env
  - model: small
  - algo: rift
  - rollout: aligned
  - others: stepwise
  - collision: rift        # the virtual collision check: RIFT's inflated boxes of the other agents (contact: bare boxes)
  - reward: dense
  - schedule: rift         # the fine-tuners' learning rate: RIFT's warm-up cosine per iteration, decayed x 0.9 a round (constant: algo.optimizer.lr)
  - budget: small
  - demos: human          # whose driving logs pre-train the policy (human: another domain; matched: the world's)
  - metrics: default
  - experiment: null   # a preset of conf/experiment/ (rows of Tables I-III, forsim.rows), e.g. experiment=forsim
  - sweep: null        # a multirun of sweeps/ (main, center, others, all): -m sweep=main
  - override hydra/job_logging: forsim

seed: 0
# The name of the experiment preset (conf/experiment/, a row of the paper's tables), if one is used.
experiment: null
# Where the models, the forward simulation and the batched world (world=torch) run: cpu, cuda or cuda:N
# (forsim.device; a device this machine lacks is a config error).
device: cpu
# Shared caches (driving logs, pre-trained weights), keyed by a hash of the config that made
# them. Relative paths are taken from the directory the command is launched in; the
# FORSIM_CACHE environment variable overrides it.
cache_dir: ${oc.env:FORSIM_CACHE,outputs/cache}
# Torch intra-op threads; null: forsim's policy (forsim.threads.default_threads): OMP_NUM_THREADS if set,
# else half the cores this process may use (1 to 4), so a second run beside it does not oversubscribe them.
threads: null
# Processes that play the driving logs' and the evaluation's episodes (the same results for any number);
# null: one per core. At most one per 8 episodes (forsim.demos.EPISODES_PER_WORKER): a process takes seconds to start.
workers: null
# A pre-trained checkpoint (forsim.pretrain) to use instead of the cached/pre-trained one.
pretrain_checkpoint: null
# How fine-tuning collects on the batched world (forsim.finetune): continuous, its episodes go on across the
# iterations as RIFT collects across its rounds (the checkpoint keeps them, so a resumed run is exact); fresh,
# each iteration starts new episodes from seeds of its own. world=highway_env always starts afresh.
collection: continuous

hydra:
  # Each attempt's composed config goes to a folder of its own; forsim.rundir makes it the run's .hydra/
  # only once the folder accepts the command (a refused command leaves a finished run's record as it was).
  output_subdir: .hydra-pending-${forsim.pid:}
  callbacks:
    sweep_summary:
      _target_: forsim.run.SweepSummary   # a sweep with failed jobs lists them and exits non-zero
  run:
    dir: outputs/runs/${now:%Y-%m-%d}/${now:%H-%M-%S}_${algo.name}_${rollout.name}_${others.name}_s${seed}
  sweep:
    dir: outputs/multirun/${now:%Y-%m-%d}/${now:%H-%M-%S}
    subdir: ${hydra.job.num}_${hydra.job.override_dirname}
  job:
    config:
      override_dirname:
        exclude_keys: [sweep, cache_dir, threads, workers, hydra.launcher.n_jobs, hydra/launcher]
  help:
    app_name: forsim
    header: |
      forsim: ForSim stepwise forward simulation and its baselines (RIFT, GRPO, PPO, REINFORCE,
      SFT, RTR, RS, IL) for closed-loop traffic-policy fine-tuning on highway-env.

      Usage: python -m forsim.run [group=choice ...] [key=value ...]
             python -m forsim.run -m algo=rift,grpo seed=0,1,2      (multirun sweep)
    footer: |
      Examples:
        python -m forsim.run                                   # ForSim on budget=small
        python -m forsim.run algo=rift rollout=trajectory_tracking others=constant_action
        python -m forsim.run budget=tiny env=merge
      Print the composed config with --cfg job; Hydra's own help with --hydra-help.
    template: |
      ${hydra.help.header}
      == Config groups (choose one of each with group=choice) ==
      $APP_CONFIG_GROUPS
      == Composed config (override any key with key=value) ==
      $CONFIG
      ${hydra.help.footer}
