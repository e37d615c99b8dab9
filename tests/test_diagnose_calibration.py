"""The 95 % intervals hold: seeded hidden effects of random size (`support.battery.draw`).

Twenty runs, the catalogue's effects by turns, each on a reference that can identify it,
diagnosed from the counts and commands only: the planted effect is claimed on its axis
in at least 90 % of the runs, and its main parameter's 95 % interval holds the truth in
at least 90 % of the claims.  ``bench/calibration.py`` draws more and writes the figure.
"""

import pytest
from support import battery

pytestmark = pytest.mark.slow

RUNS = 20


def test_intervals_hold_the_truth():
    runs = [battery.calibration_run(battery.draw(seed)) for seed in range(RUNS)]
    claimed = [r for r in runs if r["claimed"]]
    assert len(claimed) >= 0.9 * RUNS, [r for r in runs if not r["claimed"]]
    covered = [r for r in claimed if r["covered"]]
    assert len(covered) >= 0.9 * len(claimed), [r for r in claimed if not r["covered"]]
    assert {r["effect"] for r in runs} == set(battery.CALIBRATION_KINDS)
