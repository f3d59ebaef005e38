# The CAV example (DESIGN.md §3) with safety as a constraint instead of a 1e4 collision penalty
# folded into one scalar J: the study minimizes the mean travel time (its own GP, log scale)
# subject to every run of the evaluation keeping the cars at least 0.8 m apart (the smallest
# min_distance over the runs, its own GP; a run is unsafe below the safety radius 0.2 m), with
# z* the evaluated weights of best posterior travel time that are feasible with probability
# >= 1 - delta. examples/paper.yaml keeps the paper's exact scalar-J setting.
# The margin was chosen on a validation list of 1,000 scenarios (seed 7, disjoint from the
# 10,000-scenario test list of seed 0), study seed 0, outer 10 x inner 10, 20 runs: the
# smallest margin whose adaptive #1 had no unsafe run there (docs/results.md, "The constrained
# CAV preset"): 0.5 m (10 runs) 1.7 % unsafe, 0.6 m 1.8 %, 0.7 m 0.2 %, 0.8 m 0 of 1,000.
# Checked again at this budget: 0.7 m, seed 2, 905 evaluations, had 1 unsafe run of 1,000 on
# a fresh list (seed 8) at 11.67 s, against 0 at 12.00 s for 0.8 m (docs/results.md, "Margin
# 0.7 m at the full budget").
# The worst of n runs keeping a margin only bounds a fresh run's chance of doing worse by
# 1/(n + 1), so the margin, not the n runs, carries the safety of the unseen tail.
# Other forms offered: a rate ("safe >= 0.95", aggregate: rate; too coarse at 20 runs) and a
# normal quantile (aggregate: quantile, level: 0.001; 1.8 % unsafe on the validation list: the
# closest approach is far from normal, with a point mass at the radius where the MPC's
# constraint is active).
# The served policy is GP_s conditioned also on the surrogate's feasible recommendation at 128
# quasi-random contexts never studied (solution_model.pseudo_contexts; 128 fixed before any
# run; the study asks the same points either way): between the studied contexts it follows
# the evaluated design that is probably safe there instead of interpolating z*. There that
# design need only be feasible with probability >= 0.8 (solution_model.pseudo_delta: 0.2;
# the studied contexts keep inner.delta): the largest level of 0.05, 0.2, 0.3, 0.5 with no
# unsafe run on the validation list over six study states (0, 0, 4 and 10 of 6,000; the
# studies' own policies 49), 0.52-1.93 s faster there than 0.05. On the 10,000-scenario test
# list at this budget (905 evaluations, seeds 1 and 2, run with parallel: {contexts: 4,
# inner_batch: 2}) 1 and 2 unsafe (Wilson upper 0.057 % and 0.073 %) at 12.40 and 12.01 s;
# with 0.05: 0 and 2 at 12.82 and 12.53 s; the studies' own policies 4 and 157 unsafe at
# 11.96 and 10.16 s (docs/results.md, "pseudo_delta: 0.2"); a third seed from scratch (3):
# 0 unsafe at 12.32 s, its own policy 20 at 12.42 s (docs/results.md, "A third study seed").
# The 11.6 s goal is still missed.
# A larger budget does not reach it either: outer 50 (1,505 evaluations) took 12.27 and
# 12.05 s with 13 and 4 unsafe of 10,000 (seeds 2, 1), against 12.48 and 12.32 s, 30 and 3,
# for the same studies' policies at 863 (docs/results.md, "A larger budget").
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
  constraints: ["min_distance >= 0.8"]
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
solution_model: {kernel: matern32, outputs: independent, pseudo_contexts: 128,
                 pseudo_delta: 0.2}
seed: 0
