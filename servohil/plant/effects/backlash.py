"""`backlash`: lost motion in the nut or coupling, a dead band between motor and table.

Inside the band the motor turns without moving the table.  Uses the two-mass model: with
`compliance` its stiffness, damping and load share; without, a stiff contact
(CONTACT_STIFFNESS, damping ratio 0.5) and the table's own share R²M/Jt.  TOML:
``width`` [rad at the motor] (> 0).
"""

from servohil.plant.effects.base import Effect, Param, Terms

CONTACT_STIFFNESS = 50.0  # N m/rad at the motor when no compliance is given
CONTACT_DAMPING_RATIO = 0.5


class Backlash(Effect):
    type = "backlash"
    doc = "dead band between motor and table"
    params = (Param("width", "rad", "total play at the motor", check="positive"),)

    def contribute(self, terms: Terms) -> None:
        terms.backlash += self.values["width"]
