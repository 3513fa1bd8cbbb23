# The README's Adroit comparison, DP3 column: door, hammer, pen x 3 seeds on one shared budget (10 expert
# demos, full length, with each expert's default DART noise: hammer and door 0.05, pen none; the episode clock as
# an input; 2000 steps at batch 32; one evaluation at the final step, 20 episodes from eval seed 100000,
# without videos: a mid-run evaluation costs ~4 min of a ~30 min run on this CPU).
# dp_, dp3_ and dp4_adroit_table.yaml pin the same budget, so the three agents see the same demos, steps and
# evaluation episodes. The older 1000-step table (no clock, clean demos) is docs/results/adroit_table_1000_steps.md.
#   python recipes/sweep.py recipes/sweeps/dp3_adroit_table.yaml --run-dir-flag ''   # -> runs/dp3/adroit_<task>/seed<S>
#   python recipes/results_table.py runs/dp*/adroit_*/seed* --best_k 1
program: recipes/dp3_adroit.py
method: grid
metric:
  name: eval/success_rate
  goal: maximize
parameters:
  preset:
    value: quick
  task:
    values: [door, hammer, pen]
  train.seed:
    values: [0, 1, 2]
  train.steps:
    value: 2000
  train.batch_size:
    value: 32
  train.eval_every:
    value: 2000
  eval.episodes:
    value: 20
  eval.best_k:
    value: 1
  eval.save_video:
    value: false
  model.clock_key:
    value: episode_progress
