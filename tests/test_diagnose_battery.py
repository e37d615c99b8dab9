"""The hidden-effect battery (`diagnose_battery`): each case diagnosed as a user would.

Per case: no claim other than the planted effect; where the reference can identify it,
the planted effect claimed first on the right axis, its main parameter within 15 % of
the truth; with nothing planted, nothing claimed; an encoder's reading error reported
unobservable from torque and position.  ``bench/battery.py`` prints the same cases as
the table of the closing note.
"""

import pytest
from support import battery

pytestmark = pytest.mark.slow


@pytest.mark.parametrize("case", battery.CASES, ids=[c.name for c in battery.CASES])
def test_case(case):
    res = battery.result(case)
    row = battery.verdict(res)
    assert not row["false"], (row, [f.describe() for f in res.diagnosis.added])
    assert row["ok"], (row, [f.describe() for f in res.diagnosis.final.findings[:5]],
                       res.diagnosis.confounded)


def test_the_battery_spans_references_and_effects():
    hidden = [c for c in battery.CASES if c.truth is not None]
    assert len(hidden) >= 15
    assert {c.reference for c in hidden} >= {"sines", "circle", "shaken"}
    itself = {c.reference for c in battery.CASES if c.truth is None}
    assert itself >= {c.reference for c in hidden}
