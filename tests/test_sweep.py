"""The bad-input and fault sweep (tests/bad_inputs.py) as tests: one per case, marked `sweep`, not in the default
run. `pytest -m sweep --sweep tests/test_sweep.py` (≈ 15 min on 2 cores); `python tests/bad_inputs.py` runs the
same cases and writes the counts and a results table."""
from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

import pytest

import bad_inputs

CASES = bad_inputs.cases()


@pytest.fixture(scope="module")
def fixtures():
    work = Path(tempfile.mkdtemp(prefix="geo-sweep-"))
    bad_inputs.build_fixtures(work / "fixtures")
    yield work / "fixtures"
    shutil.rmtree(work, ignore_errors=True)


@pytest.mark.sweep
@pytest.mark.parametrize("case", CASES, ids=[f"{c.tool}/{c.name}" for c in CASES])
def test_case_is_clean(case, fixtures):
    result = bad_inputs.run_case(case, fixtures)
    assert result["clean"], f"{result['problems']} (got {result['got']}; {result['detail']})"
