# The paper's CAV example (DESIGN.md §3) at quick-start size: a few minutes on 2 cores.
# z = log10 of the CAV's MPC weights, θ = log10 of the human driver's weights.
name: cav-quickstart
objective:
  name: cav_intersection
  params: {}
  simulations: 4
  batch_size: 2
  seeds: common
sense: minimize
contexts:
  - {name: log10_w21, low: -2, high: 2}
  - {name: log10_w22, low: -2, high: 2}
variables:
  - {name: log10_w11, low: -2, high: 2}
  - {name: log10_w12, low: -2, high: 2}
outer: {iterations: 4, initial: 2, sampling: logdet}
inner: {iterations: 4, initial: 3, acquisition: ucb, beta: 100.0, returns: posterior_mean}
surrogate: {kernel: matern32, max_points: 600, replacement: fifo}
solution_model: {kernel: matern32}
seed: 0
