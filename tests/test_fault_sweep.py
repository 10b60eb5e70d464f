"""The fault sweep (``tools/fault_sweep.py``): every bad or extreme input ends in a clear error that
names the problem, or in a result that passes its checks — never a crash, a hang, a partial output or
a silent wrong answer. Its table is ``docs/robustness.md``."""

import re
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tools"))
import fault_sweep  # noqa: E402


def _param(case):
    return pytest.param(case, id=case.id, marks=[pytest.mark.slow] if case.slow else [])


@pytest.mark.parametrize("case", [_param(c) for c in fault_sweep.CASES if c.in_tests])
def test_input(case, tmp_path):
    result = fault_sweep.run_case(case, tmp_path)
    wanted = "clear error" if case.expect == "error" else "result"
    assert result["outcome"] == wanted, f"{result['outcome']}: {result['message']} (details in {tmp_path})"


@pytest.mark.parametrize("case_id, outcome", [
    ("selfcheck-silent", "silent wrong"), ("selfcheck-wrong", "silent wrong"), ("selfcheck-crash", "crash"),
    ("selfcheck-abort", "crash"), ("selfcheck-hang", "hang"), ("selfcheck-unclear", "unclear error"),
    ("selfcheck-cli-traceback", "crash"),
])
def test_the_sweep_sees_what_goes_wrong(case_id, outcome, tmp_path):
    assert fault_sweep.run_case(fault_sweep.BY_ID[case_id], tmp_path)["outcome"] == outcome


def test_the_sweep_covers_the_entry_points():
    cases = fault_sweep.CASES
    assert len(cases) >= 30 and len({c.id for c in cases}) == len(cases)
    entries = " ".join(c.entry for c in cases)
    for entry in ("registration_deep_shells", "preprocess", "register_scan_to_template", "read_mesh",
                  "read_point_cloud", "CLI register", "folder_source", "bag_source"):
        assert entry in entries, entry


def test_the_documented_table_lists_every_case():
    text = (REPO / "docs" / "robustness.md").read_text()
    table = text.split("<!-- fault-sweep:begin -->")[1].split("<!-- fault-sweep:end -->")[0]
    for case in fault_sweep.CASES:
        assert f"| {fault_sweep._cell(case.input)} | {case.entry} |" in table, case.id
    counts = re.search(r"(\d+) inputs: (\d+) clear error, (\d+) result, 0 silent wrong, 0 unclear error, 0 refused, "
                       r"0 crash, 0 hang", table)
    assert counts and int(counts[1]) == len(fault_sweep.CASES)
