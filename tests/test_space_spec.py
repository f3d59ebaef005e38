"""Box spaces and the study spec: defaults, YAML, and errors that name the field."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pydantic import ValidationError

from ctxcore import Box, StudySpec
from ctxcore.errors import SpecError
from ctxcore.space import Dim

BASE = {
    "name": "s",
    "objective": {"name": "synthetic.quadratic1d"},
    "contexts": [{"name": "t", "low": 0, "high": 2}],
    "variables": [{"name": "z", "low": -1, "high": 2}],
}


def test_box_unit_round_trip_and_contains():
    box = Box.from_bounds([(-2, 2), (0, 10)], names=["a", "b"])
    x = np.array([[1.0, 2.5], [-2.0, 10.0]])
    np.testing.assert_allclose(box.to_unit(x), [[0.75, 0.25], [0.0, 1.0]])
    np.testing.assert_allclose(box.from_unit(box.to_unit(x)), x)
    assert box.contains(x).tolist() == [True, True]
    assert box.contains([2.1, 0.0]) == np.False_
    np.testing.assert_allclose(box.clip([3.0, -1.0]), [2.0, 0.0])


@pytest.mark.parametrize(
    ("bounds", "message"),
    [
        ([(1.0, 0.0)], "must be <"),
        ([(1.0, 1.0)], "must be <"),
        ([(math.nan, 1.0)], "finite"),
        ([(0.0, math.inf)], "finite"),
        ([], "1 to 8"),
        ([(0.0, 1.0)] * 9, "1 to 8"),
    ],
)
def test_box_rejects_bad_bounds(bounds, message):
    with pytest.raises(SpecError, match=message):
        Box.from_bounds(bounds)


def test_box_rejects_duplicate_names():
    with pytest.raises(SpecError, match="duplicate"):
        Box([Dim(name="a", low=0, high=1), Dim(name="a", low=0, high=1)])


def test_spec_defaults_match_design():
    spec = StudySpec.model_validate(BASE)
    assert spec.objective.simulations == 20 and spec.objective.batch_size == 5
    assert spec.objective.seeds == "common" and spec.sense == "minimize"
    assert (spec.outer.iterations, spec.outer.initial, spec.outer.sampling) == (30, 5, "logdet")
    inner = spec.inner
    assert (inner.iterations, inner.initial, inner.acquisition) == (30, 5, "ucb")
    assert (inner.beta, inner.beta_decay, inner.returns) == (100.0, 1.0, "posterior_mean")
    assert (spec.surrogate.kernel, spec.surrogate.max_points) == ("matern32", 600)
    assert spec.surrogate.replacement == "fifo" and spec.solution_model.kernel == "matern32"
    assert spec.seed == 0 and spec.sign == -1.0
    assert spec.total_evaluations == 5 + 30 * 30


def test_spec_from_yaml(tmp_path):
    path = tmp_path / "s.yaml"
    path.write_text(StudySpec.model_validate(BASE).to_yaml())
    assert StudySpec.from_yaml(path) == StudySpec.model_validate(BASE)


@pytest.mark.parametrize(
    ("patch", "field"),
    [
        ({"contexts": [{"name": "t", "low": 2, "high": 0}]}, "contexts.0"),
        ({"variables": [{"name": "z", "low": 0, "high": float("nan")}]}, "variables.0.high"),
        ({"variables": []}, "variables"),
        ({"contexts": [{"name": f"t{i}", "low": 0, "high": 1} for i in range(9)]}, "contexts"),
        ({"variables": [{"name": "t", "low": 0, "high": 1}]}, "duplicate"),
        ({"outer": {"iterations": 2, "initial": 3}}, "outer"),
        ({"outer": {"iterations": 10_000}}, "outer.iterations"),
        ({"inner": {"beta": -1}}, "inner.beta"),
        ({"objective": {"name": "no.such"}}, "unknown objective"),
        ({"objective": {"name": "synthetic.quadratic1d", "params": {"noise_sd": "x"}}},
         "objective.params.noise_sd"),
        ({"objective": {"name": "synthetic.quadratic1d", "simulations": 0}},
         "objective.simulations"),
        ({"surrogate": {"kernel": "cubic"}}, "surrogate.kernel"),
        ({"unknown_field": 1}, "unknown_field"),
    ],
)
def test_spec_errors_name_the_field(patch, field):
    with pytest.raises(SpecError, match=field.replace(".", r"\.")):
        StudySpec.parse({**BASE, **patch})
    with pytest.raises(ValidationError):
        StudySpec.model_validate({**BASE, **patch})


def test_yaml_errors_name_the_file(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: [unclosed")
    with pytest.raises(SpecError, match="bad.yaml.*not valid YAML"):
        StudySpec.from_yaml(bad)
    with pytest.raises(SpecError, match="cannot read"):
        StudySpec.from_yaml(tmp_path / "missing.yaml")


def test_every_example_spec_is_valid():
    from pathlib import Path

    examples = sorted((Path(__file__).parent.parent / "examples").glob("*.yaml"))
    assert len(examples) >= 3
    for path in examples:
        spec = StudySpec.from_yaml(path)
        assert spec.total_evaluations >= 1


def test_best_follows_the_sense_and_skips_missing_values():
    from types import SimpleNamespace

    spec = StudySpec.model_validate(BASE)
    evals = [SimpleNamespace(value=v) for v in (3.0, None, 1.0, 1.0, 5.0)]
    assert spec.best(evals) is evals[2]  # minimize; the first of equals
    assert spec.model_copy(update={"sense": "maximize"}).best(evals) is evals[4]
    assert spec.best([None, 2.0], key=lambda v: v) == 2.0
    assert spec.best([]) is None and spec.best([SimpleNamespace(value=None)]) is None


def test_budget_of_a_stored_spec_counts_like_the_spec():
    data = {**BASE, "outer": {"iterations": 4, "initial": 2},
            "inner": {"iterations": 6, "initial": 3, "confirm": 1}}
    spec = StudySpec.model_validate(data)
    budget = StudySpec.budget_of(spec.model_dump(mode="json"))
    assert budget.total_evaluations == spec.total_evaluations == 3 + 4 * 7
    assert [budget.inner_total(j) for j in (0, 1)] == [spec.inner_total(0), spec.inner_total(1)]
