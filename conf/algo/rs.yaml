# RS (reward shaping): REINFORCE on the sparse reward + 0.2 x teacher reward -|v_teacher - v|.
defaults:
  - reinforce
  - /teacher@teacher: idm_mobil
  - override /reward@step_reward: sparse   # -15 collision, -15 off-road; + teacher_coef x teacher reward
  - _self_
name: rs
recipe: finetune        # forsim.recipes: driving logs, pre-training, fine-tuning, evaluation
loss:
  _target_: forsim.algos.rs.RSLoss
  teacher_coef: 0.2
