"""benchmarks/closed_loop.py's report of falls against a task parameter (no simulation: its input is the results)."""
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))

import closed_loop  # noqa: E402


def _walks(*fell):
    return {"walks": [{"fell": f} for f in fell]}


def test_falls_in_the_order_of_a_task_parameter_split_at_its_median():
    tasks = [{"pelvis_sway": s, "weight": w} for s, w in ((0.4, 60), (0.1, 90), (0.3, 70), (0.2, 80))]
    out = closed_loop.falls_by_task("pelvis_sway", tasks, {"a": _walks(False, True, False, True),
                                                          "b": _walks(False, False, False, False)})
    lines = out.splitlines()
    assert lines[0].startswith("by pelvis_sway") and "median 0.250" in lines[0]
    assert "0.100 0.200 0.300 0.400" in lines[0]  # sorted
    # a: the two lowest fell (walks 1 and 3), the two highest walked
    assert lines[1].split()[1] == "FF.." and "walked 0/2 below 0.250, 2/2 from it on" in lines[1]
    assert lines[2].split()[1] == "...." and "walked 2/2 below" in lines[2]


def test_an_unknown_parameter_is_one_line_and_exit_2(capsys):
    with pytest.raises(SystemExit) as e:
        closed_loop.falls_by_task("sway", [{"pelvis_sway": 0.1}], {})
    assert e.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--by sway: not a task parameter" in err[0] and "pelvis_sway" in err[0]
