"""Shared fixtures (the shipped machine descriptions) and the markers' one rule.

A test parametrised with the value ``"realtime"`` (a clock) runs a realtime loop and is
marked ``realtime``; the other markers are set where the tests are written.
"""

import pytest

from servohil.plant import machine


@pytest.fixture(scope="session")
def plant():
    return machine.load("plant")


@pytest.fixture(scope="session")
def model():
    return machine.load("model")


@pytest.fixture(scope="session")
def model_sym():
    return machine.load("model_sym")


@pytest.fixture(scope="session", autouse=True)
def _log_root(tmp_path_factory):
    """Recordings of commands run by tests go under a temporary directory, not ./logs."""
    import os

    from servohil.telemetry.common import LOG_ROOT_ENV

    root = tmp_path_factory.mktemp("logs")
    old = os.environ.get(LOG_ROOT_ENV)
    os.environ[LOG_ROOT_ENV] = str(root)
    yield root
    if old is None:
        os.environ.pop(LOG_ROOT_ENV, None)
    else:
        os.environ[LOG_ROOT_ENV] = old


def pytest_collection_modifyitems(items):
    for item in items:
        callspec = getattr(item, "callspec", None)
        if callspec is not None and "realtime" in callspec.params.values():
            item.add_marker(pytest.mark.realtime)
