name: cav-constrained-s3
objective:
  name: cav_intersection
  params: {}
  simulations: 20
  batch_size: 10
  seeds: independent
  outcomes:
    travel_time:
      transform: log
    min_distance:
      transform: log
      aggregate: min
  target: travel_time
  constraints:
  - min_distance >= 0.8
sense: minimize
contexts:
- name: log10_w21
  low: -2
  high: 2
- name: log10_w22
  low: -2
  high: 2
variables:
- name: log10_w11
  low: -2
  high: 2
- name: log10_w12
  low: -2
  high: 2
outer:
  iterations: 30
  initial: 5
  sampling: logdet
inner:
  iterations: 30
  initial: 5
  acquisition: qlognei
  returns: best_evaluated_mean
  delta: 0.05
surrogate:
  kernel: matern32
  max_points: 600
  replacement: fifo
  noise: known
solution_model:
  kernel: matern32
  outputs: independent
  pseudo_contexts: 128
  pseudo_delta: 0.2
seed: 3
parallel:
  contexts: 4
  inner_batch: 2
