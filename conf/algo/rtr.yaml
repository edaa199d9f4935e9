# RTR: 5.0 x PPO on the sparse reward + the SFT cross-entropy to the IDM + MOBIL teacher's candidate.
defaults:
  - ppo
  - /teacher@teacher: idm_mobil
  - override /reward@step_reward: sparse   # reward of the executed real step in ("next", "reward")
  - _self_
name: rtr
recipe: finetune        # forsim.recipes: driving logs, pre-training, fine-tuning, evaluation
loss:
  _target_: forsim.algos.rtr.RTRLoss
  ppo_coef: 5.0
  sft_coef: 1.0
