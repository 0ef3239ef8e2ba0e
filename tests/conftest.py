"""The sweep (tests/test_sweep.py, marker `sweep`) runs only when asked: `pytest -m sweep --sweep`. It is left out
of every other run, `-m "not slow"` included (a marker expression alone would not leave it out there)."""


def pytest_addoption(parser):
    parser.addoption("--sweep", action="store_true", help="Also run the bad-input sweep (tests marked sweep; minutes).")


def pytest_collection_modifyitems(config, items):
    if config.getoption("--sweep"):
        return
    swept = [item for item in items if item.get_closest_marker("sweep")]
    if swept:
        config.hook.pytest_deselected(items=swept)
        items[:] = [item for item in items if not item.get_closest_marker("sweep")]
