"""bench/cav_policy_versions.py on a committed study store: the versions it writes are the
policies the study served (``ctx run``'s ``policy.json`` for the last one), byte for byte."""

from __future__ import annotations

import hashlib
import lzma
import shutil
from collections.abc import Callable
from pathlib import Path

import pytest

from bench import cav_policy_versions

STUDY = Path(__file__).resolve().parents[1] / "docs/results/time-levers/budget-1505/s2"


def test_versions_of_the_committed_outer50_study(tmp_path: Path,
                                                 run_tool: Callable[..., str]) -> None:
    db = tmp_path / "ctx.db"
    with lzma.open(STUDY / "store.db.xz") as src, db.open("wb") as dst:
        shutil.copyfileobj(src, dst)
    out = run_tool(cav_policy_versions, "--db", str(db), "--versions", "28", "50",
                   "--out", str(tmp_path / "out"))
    for v, told in ((28, 863), (50, 1505)):
        got = (tmp_path / "out" / f"policy_v{v}.json").read_bytes()
        # the files committed beside the store: version 50 is what ctx run wrote as
        # policy.json when the study ended, version 28 was extracted before it ended
        assert got == (STUDY / f"policy_v{v}.json").read_bytes()
        digest = hashlib.sha256(got).hexdigest()[:12]
        assert f"version {v}, {told} evaluations told, {v} solutions, sha256 {digest}" in out
    # a version the reduced store does not keep: refused, naming the ones it does keep
    with pytest.raises(SystemExit) as exc:
        run_tool(cav_policy_versions, "--db", str(db), "--versions", "30",
                 "--out", str(tmp_path))
    assert "no policy version 30 (kept: 28, 50)" in str(exc.value)
