"""Planned walks kept as data (simulation/plan_store.py): a round trip keeps every field, a file that
is not one (swapped, truncated, a pickle) is one PlanStoreError, and nothing in a file is executed."""
import pickle

import numpy as np
import pytest

from gtl_pipeline.simulation.plan_store import PlanStoreError, load_walk, save_walk
from gtl_pipeline.simulation.walk import PlannedStep


def _steps():
    rng = np.random.default_rng(0)
    tau = {"step_length": 0.12, "duration": 0.8}
    return [
        PlannedStep(tau=tau, X=rng.standard_normal((200, 24)), T=0.8, U=rng.standard_normal((200, 12)),
                    base_v0=rng.standard_normal(6), source="optimum", converged=True),
        PlannedStep(tau={**tau, "duration": 0.9}, X=rng.standard_normal((200, 24)), T=0.9,
                    U=rng.standard_normal((200, 12)), source="optimum", converged=False,
                    requested={**tau, "duration": 0.95}, fallback="nearest alpha=0.5", transition=True),
    ]


def test_a_walk_round_trips_with_every_field(tmp_path):
    steps = _steps()
    tasks = [s.tau for s in steps]
    path = save_walk(tmp_path / "w.npz", steps, tasks=tasks, cpu_s=[1.5, 2.25], summary={"fallbacks": 1})
    rec = load_walk(path)
    assert rec["tasks"] == tasks and rec["cpu_s"] == [1.5, 2.25] and rec["summary"] == {"fallbacks": 1}
    for a, b in zip(steps, rec["steps"]):
        np.testing.assert_array_equal(a.X, b.X)
        np.testing.assert_array_equal(a.U, b.U)
        assert (a.base_v0 is None) == (b.base_v0 is None)
        if a.base_v0 is not None:
            np.testing.assert_array_equal(a.base_v0, b.base_v0)
        assert (a.tau, a.T, a.source, a.converged, a.requested, a.fallback, a.transition) == \
            (b.tau, b.T, b.source, b.converged, b.requested, b.fallback, b.transition)
    assert not list(tmp_path.glob("*.tmp"))  # written atomically


class _Boom:
    def __reduce__(self):
        return (exec, ("raise SystemExit('pickle ran code')",))


@pytest.mark.parametrize("content", [b"", b"not a zip file", pickle.dumps({"steps": [_Boom()]})])
def test_a_file_that_is_not_a_planned_walk_is_one_clear_error(tmp_path, content):
    path = tmp_path / "w.npz"
    path.write_bytes(content)
    with pytest.raises(PlanStoreError, match="not a readable planned walk"):
        load_walk(path)


def test_another_npz_or_a_truncated_walk_is_refused(tmp_path):
    other = tmp_path / "other.npz"
    np.savez(other, meta=np.array('{"format": "something else"}'), X_0=np.zeros(3))
    with pytest.raises(PlanStoreError, match="not a planned walk of format"):
        load_walk(other)
    good = save_walk(tmp_path / "w.npz", _steps(), tasks=[])
    data = good.read_bytes()
    (tmp_path / "cut.npz").write_bytes(data[: len(data) // 2])
    with pytest.raises(PlanStoreError):
        load_walk(tmp_path / "cut.npz")
