"""`servohil control` in this process against canopen drives on a python-can virtual bus
(the fixture `glue_bus` in conftest gives the network and its channel)."""

from __future__ import annotations

import argparse

from servohil.commands import control


def control_args(channel: str, *extra: str) -> argparse.Namespace:
    """`servohil control` options for a short lockstep run on the virtual channel."""
    p = argparse.ArgumentParser()
    control.add_arguments(p)
    return p.parse_args(["--bus", f"virtual:{channel}", "--clock", "lockstep", "--duration",
                         "0.2", "--json", "--boot-timeout", "3", *extra])
