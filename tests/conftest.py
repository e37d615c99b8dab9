"""Shared fixtures (the shipped machine descriptions, temporary log and design-cache roots,
a canopen network on a virtual bus) and the markers' one rule.

A test parametrised with the value ``"realtime"`` (a clock) runs a realtime loop and is
marked ``realtime``; the other markers are set where the tests are written.  A realtime
test that fails on a machine that cannot keep 1 kHz (its VM's host takes the CPU away)
is reported as skipped, with what the probe measured (`support.host`).
"""

import itertools
import os
import uuid

import pytest
from support import host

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


def _session_env(name: str, value: str):
    """Set an environment variable for the whole session (children of tests inherit it)."""
    old = os.environ.get(name)
    os.environ[name] = value
    yield value
    if old is None:
        os.environ.pop(name, None)
    else:
        os.environ[name] = old


@pytest.fixture(scope="session", autouse=True)
def _log_root(tmp_path_factory):
    """Recordings of commands run by tests go under a temporary directory, not ./logs."""
    from servohil.telemetry.run_dir import LOG_ROOT_ENV

    yield from _session_env(LOG_ROOT_ENV, str(tmp_path_factory.mktemp("logs")))


@pytest.fixture(scope="session", autouse=True)
def _bytecode_cache(tmp_path_factory):
    """The commands tests start write their bytecode under a temporary directory and read
    it back, also where PYTHONDONTWRITEBYTECODE is set: a clean clone holds none of
    servohil's, and each of the suite's hundreds of child processes would compile every
    module it imports again.  The source tree gets no bytecode from it."""
    with pytest.MonkeyPatch.context() as env:
        env.setenv("PYTHONPYCACHEPREFIX", str(tmp_path_factory.mktemp("pycache")))
        env.delenv("PYTHONDONTWRITEBYTECODE", raising=False)
        yield


@pytest.fixture(scope="session", autouse=True)
def _design_cache(tmp_path_factory):
    """Controller designs are cached under a temporary directory, not the user's cache."""
    from servohil.controller.design_cache import CACHE_ENV

    yield from _session_env(CACHE_ENV, str(tmp_path_factory.mktemp("design-cache")))


def pytest_collection_modifyitems(items):
    for item in items:
        callspec = getattr(item, "callspec", None)
        if callspec is not None and "realtime" in callspec.params.values():
            item.add_marker(pytest.mark.realtime)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    report = outcome.get_result()
    if call.when == "setup":
        host.forget_runs()
    if call.when != "call" or not report.failed or item.get_closest_marker("realtime") is None:
        return
    why = host.cannot_keep_time()
    if why is not None:
        path, line, _ = item.reportinfo()
        report.outcome = "skipped"
        report.longrepr = (str(path), (line or 0) + 1, f"Skipped: failed, and {why}")


_channels = itertools.count()


@pytest.fixture
def glue_bus():
    """A canopen network on a fresh python-can virtual channel: (network, channel); the
    drives of `support.canopen_drive` join it."""
    from support.canopen_drive import network as connect

    channel = f"servohil-test-canopen-{next(_channels)}-{uuid.uuid4().hex[:8]}"
    network = connect(channel)
    yield network, channel
    network.disconnect()
