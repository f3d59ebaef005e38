# A fast synthetic study: 1-D context, 1-D variable, known optimum z*(t) = 0.5 + 0.3 sin 3t.
name: synthetic-quadratic
objective:
  name: synthetic.quadratic1d
  params: {noise_sd: 0.05}
  simulations: 4
  batch_size: 2
sense: minimize
contexts: [{name: t, low: 0.0, high: 2.0}]
variables: [{name: z, low: -1.0, high: 2.0}]
outer: {iterations: 6, initial: 2, sampling: logdet}
inner: {iterations: 3, initial: 3, beta: 100.0}
seed: 0
