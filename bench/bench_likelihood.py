"""One marginal-likelihood evaluation with its gradient, three ways, on a study's own GP_o.

    python bench/bench_likelihood.py [--surrogate FILE] [--rounds 15]  # -> results/likelihood.json

The model is a stored surrogate (by default the paper-scale study's final GP_o, n = 600,
``docs/results/issue12-study/surrogate.json``) in train mode at its fitted hyperparameters.
Timed, one torch thread, the variants alternating round by round so that machine load hits
them alike (median of the rounds, each the mean of 3 evaluations):

* ``gpytorch``: GPyTorch's ``ExactMarginalLogLikelihood`` (autograd through everything);
* ``gaussian_term``: ours with only the Gaussian term's closed-form gradient (the kernel still
  GPyTorch's), i.e. ``CholeskyMarginalLogLikelihood`` before ``TrainCovariance``;
* ``ours``: ``CholeskyMarginalLogLikelihood`` as fits use it (closed-form kernel gradient too).

The values and gradients of the three are compared as well (largest relative difference).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.common import ROOT, write_result  # noqa: E402


def main() -> None:
    import gpytorch
    from gpytorch.mlls import ExactMarginalLogLikelihood

    from ctxcore.models.common import CholeskyMarginalLogLikelihood, exact, torch_threads
    from ctxcore.models.surrogate import Surrogate

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--surrogate", default=str(ROOT / "docs" / "results" / "issue12-study" /
                                               "surrogate.json"))
    ap.add_argument("--rounds", type=int, default=15)
    ap.add_argument("--name", default="likelihood")
    args = ap.parse_args()

    s = Surrogate.from_dict(json.loads(Path(args.surrogate).read_text()))
    model = s._build()
    X = model.train_inputs[0]
    gaussian_only = CholeskyMarginalLogLikelihood(model.likelihood, model)
    gaussian_only._train_covariance = lambda lazy: None  # GPyTorch's kernel evaluation
    mlls = {"gpytorch": ExactMarginalLogLikelihood(model.likelihood, model),
            "gaussian_term": gaussian_only,
            "ours": CholeskyMarginalLogLikelihood(model.likelihood, model)}
    times: dict[str, list[float]] = {k: [] for k in mlls}
    results = {}
    with exact(), gpytorch.settings.debug(False):
        model.train()

        def once(mll):
            model.zero_grad()
            value = mll(model(X), model.train_targets, X)
            value.backward()
            return value.item(), {k: p.grad.clone() for k, p in model.named_parameters()}

        for name, mll in mlls.items():
            results[name] = once(mll)  # warm-up, and the values compared below
        for r in range(args.rounds):
            order = list(mlls) if r % 2 == 0 else list(reversed(mlls))
            for name in order:
                t0 = time.perf_counter()
                for _ in range(3):
                    once(mlls[name])
                times[name].append((time.perf_counter() - t0) / 3)
            print(f"round {r + 1}/{args.rounds}: " + ", ".join(
                f"{k} {1e3 * v[-1]:.1f} ms" for k, v in times.items()), flush=True)
        model.eval()

    ref_v, ref_g = results["gpytorch"]

    def rel(name: str) -> dict[str, float]:
        v, g = results[name]
        return {"value": abs(v - ref_v) / abs(ref_v),
                "gradient": max(float(((g[k] - ref_g[k]).abs()
                                       / ref_g[k].abs().clamp_min(1e-12)).max()) for k in g)}

    med = {k: statistics.median(v) for k, v in times.items()}
    figures = {
        "surrogate": str(Path(args.surrogate).resolve().relative_to(ROOT)), "n": s.n,
        "torch_threads": torch_threads(), "rounds": args.rounds,
        "median_ms": {k: round(1e3 * v, 2) for k, v in med.items()},
        "gpytorch_over_ours": round(med["gpytorch"] / med["ours"], 2),
        "gaussian_term_over_ours": round(med["gaussian_term"] / med["ours"], 2),
        "relative_difference_to_gpytorch": {k: rel(k) for k in ("gaussian_term", "ours")},
        "all_ms": {k: [round(1e3 * x, 2) for x in v] for k, v in times.items()},
    }
    command = "python bench/bench_likelihood.py " + " ".join(sys.argv[1:])
    write_result(args.name, figures, command.strip())


if __name__ == "__main__":
    main()
