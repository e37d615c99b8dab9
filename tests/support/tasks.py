"""Module-level task functions for the sweep engine's tests (workers import them by name)."""

import os


def square_or_fail(x: int) -> int:
    """x², an exception for 3, and the worker process killed outright for 5."""
    if x == 3:
        raise ValueError("three is not welcome")
    if x == 5:
        os._exit(9)
    return x * x
