"""Shared fixtures: the shipped machine descriptions."""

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
