# IL: the imitation pre-trained policy, evaluated as is (no loss: nothing is trained).
name: il
recipe: finetune        # forsim.recipes: driving logs, pre-training, then (no loss) the evaluation
act: greedy
