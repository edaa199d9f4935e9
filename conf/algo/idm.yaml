# IDM: a reference row, not a fine-tuning method. The CBV slots are chosen as for every algo, but the
# world's own IDM/MOBIL drivers keep driving them (BatchedTrafficEnv cbv_control=idm: no control override), so the
# metrics show what the closed-loop world's "realistic" traffic scores, against which IL falls short.
# No loss: nothing is trained (the pre-trained planner is loaded and runs, but its actions are ignored).
name: idm
recipe: finetune        # forsim.recipes: driving logs, pre-training, then (no loss) the evaluation
act: greedy
cbv_control: idm        # forsim.envs.batched.make_batched_env: who drives the CBVs (policy | idm | direct)
