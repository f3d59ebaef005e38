# The paper's CAV study at full scale (paper §IV): 30 contexts × 30 UCB steps, 20 runs each.
# Meant for the distributed mode (docker compose up --scale worker=N).
name: cav-weights
objective:
  name: cav_intersection
  params: {}
  simulations: 20
  batch_size: 5
  seeds: common
sense: minimize
contexts:
  - {name: log10_w21, low: -2, high: 2}
  - {name: log10_w22, low: -2, high: 2}
variables:
  - {name: log10_w11, low: -2, high: 2}
  - {name: log10_w12, low: -2, high: 2}
outer: {iterations: 30, initial: 5, sampling: logdet}
inner: {iterations: 30, initial: 5, acquisition: ucb, beta: 100.0, beta_decay: 1.0,
        returns: posterior_mean}
surrogate: {kernel: matern32, max_points: 600, replacement: fifo, noise: learned}
solution_model: {kernel: matern32, outputs: icm, noise: learned, pseudo_contexts: 0}
seed: 0
