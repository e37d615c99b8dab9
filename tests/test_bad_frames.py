"""Bad frames on the bus during a two-process run: counted, survived, and without effect.

A third member of the run's multicast group sprays malformed frames at both sides
(wrong DLC on the COB-IDs they consume, unknown COB-IDs, remote and error frames).  The
lockstep run must finish, count them, and give exactly the result of `simulate --delay 1`:
a rejected frame changes nothing.
"""

from __future__ import annotations

import itertools
import json
import os
import random
import subprocess
import sys
import threading
import time

import can
import pytest

from servohil.protocol.bus import open_bus
from servohil.protocol.multicast import multicast_spec

pytestmark = [pytest.mark.subprocess, pytest.mark.slow]

_runs = itertools.count()

JUNK = [
    (0x181, 3), (0x182, 9 - 1 - 2),  # TPDO1 too short for the controller
    (0x201, 1), (0x202, 7),  # RPDO1 of the wrong length for the drives
    (0x080, 5),  # a SYNC with a body it cannot have
    (0x000, 1),  # an NMT command missing its node byte
    (0x601, 3), (0x581, 2),  # SDO frames that are not 8 bytes
    (0x555, 8), (0x7FF, 0), (0x3A1, 4),  # COB-IDs nobody uses
]


def _spray(spec: str, stop: threading.Event, sent: list[int]) -> None:
    bus = open_bus(spec)
    rng = random.Random(1)
    try:
        while not stop.is_set():
            cob, n = rng.choice(JUNK)
            bus.send(can.Message(arbitration_id=cob, data=rng.randbytes(n),
                                 is_extended_id=False))
            if rng.random() < 0.05:
                bus.send(can.Message(arbitration_id=0x181, is_remote_frame=True,
                                     is_extended_id=False, dlc=8))
            sent[0] += 1
            time.sleep(0.002)
    finally:
        bus.shutdown()


def test_malformed_frames_are_counted_and_change_nothing():
    spec = multicast_spec(f"test-bad-{os.getpid()}-{next(_runs)}")
    stop, sent = threading.Event(), [0]
    sprayer = threading.Thread(target=_spray, args=(spec, stop, sent), daemon=True)
    sprayer.start()
    try:
        run = subprocess.run([sys.executable, "-m", "servohil", "run", "--bus", spec, "--clock",
                              "lockstep", "--reference", "paper2", "--duration", "2", "--json"],
                             capture_output=True, text=True, timeout=300)
    finally:
        stop.set()
        sprayer.join()
    assert run.returncode == 0, run.stderr
    sim = subprocess.run([sys.executable, "-m", "servohil", "simulate", "--reference", "paper2",
                          "--duration", "2", "--json"], capture_output=True, text=True,
                         timeout=300)
    r = json.loads(run.stdout)
    assert sent[0] > 100
    assert sum(r["frames"]["controller"]["bad"].values()) > 0
    assert sum(r["frames"]["emulator"]["bad"].values()) > 0
    assert r["axes"] == json.loads(sim.stdout)["axes"]
