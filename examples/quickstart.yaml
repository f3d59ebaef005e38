# The paper's CAV example (DESIGN.md §3) at quick-start size: a few minutes on 2 cores.
# z = log10 of the CAV's MPC weights, θ = log10 of the human driver's weights.
name: cav-quickstart
objective:
  name: cav_intersection
  params: {}
  simulations: 8
  batch_size: 2
  seeds: common
sense: minimize
contexts:
  - {name: log10_w21, low: -2, high: 2}
  - {name: log10_w22, low: -2, high: 2}
variables:
  - {name: log10_w11, low: -2, high: 2}
  - {name: log10_w12, low: -2, high: 2}
outer: {iterations: 6, initial: 3, sampling: logdet}
inner: {iterations: 5, initial: 5, acquisition: ucb, beta: 100.0, returns: posterior_mean}
# bilog: J holds a collision penalty of 1e4 beside travel times of ~10 s (see README)
surrogate: {kernel: matern32, max_points: 600, replacement: fifo, warp: bilog}
solution_model: {kernel: matern32}
seed: 0
