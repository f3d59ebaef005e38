# The CAV example (DESIGN.md §3) with safety as a constraint instead of a 1e4 collision penalty
# folded into one scalar J: the study minimizes the mean travel time (its own GP, log scale)
# subject to "no collision in the evaluation's runs" (the safe rate, its own GP, logit scale),
# with z* the evaluated weights of best posterior travel time that are feasible with
# probability >= 1 - delta. examples/paper.yaml keeps the paper's exact scalar-J setting.
# With 20 runs the smoothed safe rate (k + 1/2)/21 is >= 0.95 only when all 20 runs are safe.
name: cav-constrained
objective:
  name: cav_intersection
  params: {}
  simulations: 20
  batch_size: 5
  seeds: independent
  outcomes:
    travel_time: {transform: log}
    safe: {transform: logit, aggregate: rate}
  target: travel_time
  constraints: ["safe >= 0.95"]
sense: minimize
contexts:
  - {name: log10_w21, low: -2, high: 2}
  - {name: log10_w22, low: -2, high: 2}
variables:
  - {name: log10_w11, low: -2, high: 2}
  - {name: log10_w12, low: -2, high: 2}
outer: {iterations: 30, initial: 5, sampling: logdet}
inner: {iterations: 30, initial: 5, acquisition: qlognei, returns: best_evaluated_mean,
        delta: 0.05}
surrogate: {kernel: matern32, max_points: 600, replacement: fifo, noise: known}
solution_model: {kernel: matern32, outputs: independent}
seed: 0
