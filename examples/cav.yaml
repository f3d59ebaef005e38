# The CAV example (DESIGN.md §3) with safety as a constraint instead of a 1e4 collision penalty
# folded into one scalar J: the study minimizes the mean travel time (its own GP, log scale)
# subject to every run of the evaluation keeping the cars at least 0.25 m apart (the smallest
# min_distance over the runs, its own GP; the safety radius is 0.2 m), with z* the evaluated
# weights of best posterior travel time that are feasible with probability >= 1 - delta.
# examples/paper.yaml keeps the paper's exact scalar-J setting.
# A rate constraint ("safe >= 0.95", aggregate: rate) is offered too, but with 10-20 runs per
# evaluation an all-safe evaluation's smoothed rate barely clears such a bound and its logit
# carries a binomial variance of ~2: measured on a small study, its z* were 1.3-5.4x (median
# 2.5x) slower than the fastest all-safe design of their context (bench/results/cav_presets_rate.json).
name: cav-constrained
objective:
  name: cav_intersection
  params: {}
  simulations: 20
  batch_size: 5
  seeds: independent
  outcomes:
    travel_time: {transform: log}
    min_distance: {transform: log, aggregate: min}
  target: travel_time
  constraints: ["min_distance >= 0.25"]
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
