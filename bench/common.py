"""Shared helpers for benchmark scripts: timing statistics and the results file.

Every benchmark prints its figures and writes ``bench/results/NAME.json`` holding the figures,
the command that produced them and machine information. Benchmarks are figures, not tests.
"""

from __future__ import annotations

import json
import os
import platform
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import yaml

RESULTS = Path(__file__).resolve().parent / "results"


def machine_info() -> dict[str, Any]:
    """CPU, cores, Python and key library versions, and the git commit."""
    info: dict[str, Any] = {
        "python": sys.version.split()[0],
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cores": os.cpu_count(),
        # The machine is shared: the load average says how noisy the figures are.
        "load_average_1_5_15min": [round(x, 2) for x in os.getloadavg()],
    }
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    info["cpu"] = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    for mod in ("numpy", "torch", "botorch", "gpytorch", "casadi"):
        try:
            info[mod] = __import__(mod).__version__
        except Exception:  # noqa: BLE001 - a missing library is just not reported
            pass
    try:
        info["commit"] = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
            cwd=Path(__file__).parent, check=False,
        ).stdout.strip()
    except OSError:
        pass
    return info


def stats(samples_s: list[float] | np.ndarray, unit: str = "ms") -> dict[str, float]:
    """Median, p90, p99, mean, min of samples given in seconds, converted to ``unit``."""
    scale = {"s": 1.0, "ms": 1e3, "us": 1e6}[unit]
    a = np.asarray(samples_s, float) * scale
    return {
        f"median_{unit}": float(np.median(a)),
        f"p90_{unit}": float(np.percentile(a, 90)),
        f"p99_{unit}": float(np.percentile(a, 99)),
        f"mean_{unit}": float(a.mean()),
        f"min_{unit}": float(a.min()),
        "n": int(a.size),
    }


def wilson(k: int, n: int) -> tuple[float, float]:
    """95 % Wilson score interval of the proportion ``k / n`` (SciPy's)."""
    from scipy.stats import binomtest

    if n == 0:
        return (0.0, 1.0)
    ci = binomtest(k, n).proportion_ci(0.95, method="wilson")
    return (float(ci.low), float(ci.high))


def paired_wilcoxon(a: np.ndarray, b: np.ndarray) -> float | None:
    """Two-sided paired Wilcoxon signed-rank p-value of ``a`` against ``b`` (SciPy's); None
    when every pair ties (to ``np.allclose``), where the test is undefined."""
    from scipy.stats import wilcoxon

    a, b = np.asarray(a, float), np.asarray(b, float)
    if np.allclose(a, b):
        return None
    return float(wilcoxon(a, b).pvalue)


def time_calls(fn: Callable[[], object], n: int, warmup: int = 10) -> list[float]:
    """Wall time in seconds of ``n`` calls of ``fn`` after ``warmup`` untimed ones."""
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def apply_sets(d: dict[str, Any], items: list[str]) -> dict[str, Any]:
    """Set ``KEY=YAML`` items (``KEY`` a dotted path, e.g. ``surrogate.refit_every=3``) in the
    spec dict ``d``, creating sections as needed; returns ``d``. Validation is the spec's."""
    for item in items:
        key, _, value = item.partition("=")
        *path, last = key.split(".")
        node = d
        for part in path:
            node = node.setdefault(part, {})
        node[last] = yaml.safe_load(value)
    return d


def write_result(name: str, figures: dict[str, Any], command: str | None = None,
                 directory: Path = RESULTS) -> Path:
    """Write ``DIRECTORY/NAME.json`` (default ``bench/results/``) and print the figures."""
    directory.mkdir(parents=True, exist_ok=True)
    doc = {
        "name": name,
        "command": command or "ctx bench " + name,
        "figures": figures,
        "machine": machine_info(),
        "date": time.strftime("%Y-%m-%dT%H:%M:%S"),
    }
    path = directory / f"{name}.json"
    path.write_text(json.dumps(doc, indent=2) + "\n")
    print(json.dumps(figures, indent=2))
    print(f"wrote {path}")
    return path


# -- processes of the service benchmarks -----------------------------------------------------
ROOT = Path(__file__).resolve().parent.parent
CTX = str(Path(sys.executable).with_name("ctx"))


def free_port() -> int:
    """A free TCP port on 127.0.0.1."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start(args: list[str], env: dict[str, str], log: Path) -> subprocess.Popen[bytes]:
    """Start ``args`` in its own process group with ``env`` over this environment."""
    return subprocess.Popen(args, cwd=ROOT, env={**os.environ, **env}, stdout=log.open("wb"),
                            stderr=subprocess.STDOUT, start_new_session=True)


def serve(port: int, env: dict[str, str], log: Path, timeout: float = 90.0
          ) -> subprocess.Popen[bytes]:
    """``ctx serve`` on ``port``, returned once ``/healthz`` answers 200."""
    import httpx

    proc = start([CTX, "serve", "--port", str(port), "--log-level", "warning"], env, log)
    deadline = time.monotonic() + timeout
    while True:
        try:
            if httpx.get(f"http://127.0.0.1:{port}/healthz", timeout=2).status_code == 200:
                return proc
        except httpx.HTTPError:
            pass
        if proc.poll() is not None or time.monotonic() > deadline:
            stop(proc)
            raise SystemExit(f"ctx serve did not start:\n{log.read_text()[-3000:]}")
        time.sleep(0.3)


def stop(proc: subprocess.Popen[bytes]) -> None:
    """SIGTERM the process group, SIGKILL after 15 s."""
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(15)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(5)


def the_study_id(db: Any, path: str) -> str:
    """The id of the one study in a ``ctx run`` store (``db``: a ``services.api.db.Database``
    on it); exits with a message naming ``path`` when it holds another number of studies."""
    import sqlalchemy as sa

    with db.engine.connect() as conn:
        ids = conn.execute(sa.text("select id from studies")).scalars().all()
    if len(ids) != 1:
        sys.exit(f"{path} holds {len(ids)} studies; expected the one study of a ctx run")
    return str(ids[0])
