"""Context sampling on the CAV problem at equal budget: log-det vs random vs grid.

Each rule runs the quick-start-sized study (examples/quickstart.yaml: outer 6 with 3 Sobol
contexts shared by every rule, inner 5, 8 runs per evaluation) for each seed with ``ctx run``,
then ``ctx evaluate`` scores its policy on the same 200 randomized scenarios (adaptive #1 with
the online estimator, and fed the true θ). Small budget on purpose; the paper-scale comparison
is future work.

Run: ``python bench/bench_sampling_cav.py [SEEDS] [RUNS]`` (default 2 seeds, 200 runs).
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from bench.common import write_result  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
CTX = str(Path(sys.executable).with_name("ctx"))


def main() -> None:
    seeds = range(int(sys.argv[1]) if len(sys.argv) > 1 else 2)
    runs = int(sys.argv[2]) if len(sys.argv) > 2 else 200
    base = yaml.safe_load((ROOT / "examples" / "quickstart.yaml").read_text())
    tmp = Path(tempfile.mkdtemp(prefix="ctx-sampling-"))
    figures: dict[str, object] = {"runs_per_controller": runs, "spec": "examples/quickstart.yaml"}
    for sampling in ("logdet", "random", "grid"):
        rows = []
        for seed in seeds:
            spec = {**base, "name": f"sampling-{sampling}-{seed}", "seed": seed,
                    "outer": {**base["outer"], "sampling": sampling}}
            spec_path = tmp / f"{sampling}-{seed}.yaml"
            spec_path.write_text(yaml.safe_dump(spec))
            out = tmp / f"{sampling}-{seed}"
            t0 = time.perf_counter()
            subprocess.run([CTX, "run", str(spec_path), "--out", str(out), "--workers", "2"],
                           check=True, capture_output=True)
            study_s = time.perf_counter() - t0
            subprocess.run([CTX, "evaluate", "--policy", str(out / "policy.json"), "--runs",
                            str(runs), "--workers", "2", "--out", str(out / "eval"),
                            "--controllers", "adaptive1,adaptive1_true", "--no-figures"],
                           check=True, capture_output=True)
            table = json.loads((out / "eval" / "table.json").read_text())
            row = {"seed": seed, "study_s": study_s}
            for c in table["controllers"]:
                row[c["controller"]] = {k: c[k] for k in ("safe", "runs", "travel_time",
                                                          "mean_accel", "value", "not_exited")}
            print(sampling, json.dumps(row), flush=True)
            rows.append(row)
        figures[sampling] = rows
    write_result("sampling_cav", figures, "python bench/bench_sampling_cav.py")


if __name__ == "__main__":
    main()
