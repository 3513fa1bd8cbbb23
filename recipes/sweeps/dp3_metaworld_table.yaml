# The README's DP3 MetaWorld table: quick preset, 3 tasks x 3 seeds (10 demos, 20 eval episodes each).
#   python recipes/sweep.py recipes/sweeps/dp3_metaworld_table.yaml --run-dir-flag ''   # -> runs/dp3/<task>/seed<S>
#   python recipes/results_table.py runs/dp3/metaworld_*/seed* --best_k 3
program: recipes/dp3_metaworld.py
method: grid
metric:
  name: eval/success_rate
  goal: maximize
parameters:
  preset:
    value: quick
  task:
    values: [button-press-v3, drawer-open-v3, reach-v3]
  train.seed:
    values: [0, 1, 2]
