# GRPO: RIFT's ratio and clip without the dual clip, minus 0.2 x KL to the frozen pre-trained policy.
defaults: [rift, _self_]
name: grpo
recipe: finetune        # forsim.recipes: driving logs, pre-training, fine-tuning, evaluation
loss:
  _target_: forsim.algos.grpo.GRPOLoss
  dual_clip: null
  kl_coef: 0.2
  kl: rift              # RIFT's F.kl_div(log pi, pi_ref) averaged over the candidates: KL(pi_ref || pi) / G; exact: KL(pi || pi_ref)
