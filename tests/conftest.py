"""Shared test fixtures.

Real data lives in ../shared/data (beside the project); a test that needs it
fails, never skips, when it is missing, because CI always has it.
"""

from __future__ import annotations

import os

# one BLAS thread, as the command line uses (tiny matrices; threads only spin)
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

from pathlib import Path  # noqa: E402

import pytest  # noqa: E402

PROJECT = Path(__file__).resolve().parents[1]
SHARED_DATA = PROJECT.parent / "shared" / "data"


@pytest.fixture(scope="session")
def shared_data():
    """Path to ../shared/data; fails the test if it is not there."""
    if not SHARED_DATA.is_dir():
        pytest.fail(f"real test data not found at {SHARED_DATA}: see README.md, section 'Real data for the tests', "
                    "for where each data set comes from and where to put it")
    return SHARED_DATA


@pytest.fixture
def sample_capture(tmp_path):
    """A copy of the bundled sample capture (sample_data/box), safe to write beside."""
    import shutil

    dst = tmp_path / "box"
    shutil.copytree(PROJECT / "sample_data" / "box", dst)
    return dst


# SHAPESIL_TEST_TIMES=FILE: each test's CPU and wall seconds (set-up, call and tear-down; a shared
# fixture is charged to the first test that asks for it), appended as the suite runs, so that the slow
# tests can be found on a busy machine (CPU time) and from a run that was stopped
if os.environ.get("SHAPESIL_TEST_TIMES"):
    import time as _time

    @pytest.hookimpl(hookwrapper=True)
    def pytest_runtest_protocol(item, nextitem):
        c0, t0 = _time.process_time(), _time.perf_counter()
        yield
        with open(os.environ["SHAPESIL_TEST_TIMES"], "a") as f:
            f.write(f"{_time.process_time() - c0:.2f}\t{_time.perf_counter() - t0:.2f}\t{item.nodeid}\n")
