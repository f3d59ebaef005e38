"""bench/cav_pair.py: the paired figures of docs/results.md recomputed from committed runs."""

from __future__ import annotations

import csv
from collections.abc import Callable
from pathlib import Path

import pytest

from bench import cav_pair


def write_runs(path: Path, rows: list[tuple[int, float, float, float, int, int]]) -> Path:
    """runs.csv as ``ctx evaluate`` writes it (the columns the tool reads, one controller):
    rows of (seed, theta2, travel_time, min_distance, safe, exited)."""
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["controller", *cav_pair.COLUMNS, "value"])
        for i, (seed, t2, tt, md, safe, exited) in enumerate(rows):
            w.writerow(["adaptive1", i, seed, 0.5, t2, tt, md, safe, exited, 1.0])
    return path


A = [(11, -1.5, 10.0, 1.0, 1, 1), (12, -0.5, 12.0, 0.1, 0, 1), (13, 0.5, 14.0, 2.0, 1, 1),
     (14, 1.5, 40.0, 3.0, 1, 0)]
B = [(11, -1.5, 9.0, 0.7, 1, 1), (12, -0.5, 12.0, 0.9, 1, 1), (13, 0.5, 15.0, 0.5, 1, 1),
     (14, 1.5, 37.0, 1.5, 1, 1)]


def test_paired_figures_and_the_table_by_theta2(tmp_path: Path,
                                                run_tool: Callable[..., str]) -> None:
    a, b = write_runs(tmp_path / "a.csv", A), write_runs(tmp_path / "b.csv", B)
    out = run_tool(cav_pair, str(a), str(b), "--by-theta2", "--margin", "0.8")
    # by hand: A 1 unsafe, mean (10 + 12 + 14 + 40) / 4 = 19, 1 not exited; B 0, 18.25, 0;
    # B - A = (-1, 0, +1, -3): mean -0.75, median -0.5, faster in 2, slower in 1
    assert "A: 1 unsafe of 4, 19.00 s, 1 not exited" in out
    assert "B: 0 unsafe of 4, 18.25 s, 0 not exited" in out
    assert "mean -0.750 s, median -0.500 s; B faster in 2, slower in 1 of 4" in out
    # one scenario a quarter; the last bin holds its upper edge
    assert "| [-2, -1) | 1 | 10.00 | 0 | 0.0 | 9.00 | 0 | 100.0 | -1.00 | -0.25 |" in out
    assert "| [-1, 0) | 1 | 12.00 | 1 | 100.0 | 12.00 | 0 | 0.0 | +0.00 | +0.00 |" in out
    assert "| [1, 2] | 1 | 40.00 | 0 | 0.0 | 37.00 | 0 | 0.0 | -3.00 | -0.75 |" in out


def test_kept_columns_give_the_same_figures(tmp_path: Path,
                                            run_tool: Callable[..., str]) -> None:
    a, b = write_runs(tmp_path / "a.csv", A), write_runs(tmp_path / "b.csv", B)
    ka, kb = tmp_path / "a.csv.gz", tmp_path / "b.csv.gz"
    full = run_tool(cav_pair, str(a), str(b), "--by-theta2", "--keep", str(ka), str(kb))
    kept = run_tool(cav_pair, str(ka), str(kb), "--by-theta2")
    assert kept == full


def test_different_scenario_lists_are_refused(tmp_path: Path,
                                              run_tool: Callable[..., str]) -> None:
    a = write_runs(tmp_path / "a.csv", A)
    other = write_runs(tmp_path / "b.csv", [(99, *r[1:]) for r in B])
    with pytest.raises(SystemExit, match="not of the same scenario list"):
        run_tool(cav_pair, str(a), str(other))
    shorter = write_runs(tmp_path / "c.csv", B[:3])
    with pytest.raises(SystemExit, match="not of the same scenario list"):
        run_tool(cav_pair, str(a), str(shorter))


def _signed_rank_p_by_enumeration(d: list[float]) -> float:
    """The exact two-sided signed-rank p-value by brute force: every one of the 2^n sign
    assignments of the ranks of |d| is equally likely under the null (no ties, no zeros)."""
    import itertools

    ranks = {v: i + 1 for i, v in enumerate(sorted(abs(x) for x in d))}
    r = [ranks[abs(x)] for x in d]
    t = sum(ri for ri, x in zip(r, d, strict=True) if x > 0)
    sums = [sum(ri for ri, s in zip(r, signs, strict=True) if s)
            for signs in itertools.product([0, 1], repeat=len(d))]
    low = sum(s <= t for s in sums) / len(sums)
    high = sum(s >= t for s in sums) / len(sums)
    return min(1.0, 2 * min(low, high))


def test_paired_wilcoxon_against_enumeration_and_ties() -> None:
    from bench.common import paired_wilcoxon

    a = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0]
    for d in ([0.3, -1.1, 2.5, 0.7, 1.9, 3.2, -0.4, 1.4], [1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0,
                                                            8.5]):
        b = [x + y for x, y in zip(a, d, strict=True)]
        assert paired_wilcoxon(b, a) == pytest.approx(_signed_rank_p_by_enumeration(d),
                                                      rel=1e-12)
    assert _signed_rank_p_by_enumeration([1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.5]) == 2 / 256
    assert paired_wilcoxon(a, a) is None  # every pair ties: no test


def test_a_list_where_every_scenario_ties_says_so(tmp_path: Path,
                                                  run_tool: Callable[..., str]) -> None:
    a = write_runs(tmp_path / "a.csv", A)
    out = run_tool(cav_pair, str(a), str(a))
    assert "paired Wilcoxon p = — (every scenario ties)" in out
