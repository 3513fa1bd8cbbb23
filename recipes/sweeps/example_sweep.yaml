# A sweep in wandb's format; `python recipes/sweep.py recipes/sweeps/example_sweep.yaml` expands it locally
# (no network), `--wandb` hands it to `wandb sweep`. Parameter names are the recipe's dotted CLI flags.
program: recipes/dp3_metaworld.py
method: grid                 # grid | random (random: --count N --seed S)
metric:
  name: eval/success_rate
  goal: maximize
parameters:
  preset:
    value: quick
  train.lr:
    values: [1.0e-4, 3.0e-4]
  train.seed:
    values: [0, 1, 2]
  train.weight_decay:
    value: 1.0e-6
  # random search can also draw from distributions, e.g.
  # train.warmup_steps: {distribution: int_uniform, min: 0, max: 500}
  # train.lr: {distribution: log_uniform_values, min: 1.0e-5, max: 1.0e-3}
