"""`position_friction`: friction that varies along the table's travel (wear, lubrication,
preload changes along the screw).

The Coulomb and static levels g(v) are multiplied by s(x), linear between the given
points of table position x = R·θ and held beyond them.  TOML: ``position`` [m] (strictly
increasing) and ``scale`` (> 0), lists of equal length.
"""

import itertools

from servohil.plant.effects.base import Effect, Param, Terms


class PositionFriction(Effect):
    type = "position_friction"
    doc = "friction scale that varies along the table's travel"
    params = (
        Param("position", "m", "table positions of the points", is_list=True),
        Param("scale", "1", "friction scale at each point", is_list=True, check="positive"),
    )

    def check(self) -> tuple[str, str] | None:
        x, s = self.values["position"], self.values["scale"]
        if len(s) != len(x):
            return "scale", f"has {len(s)} entries, position has {len(x)}"
        if any(b <= a for a, b in itertools.pairwise(x)):
            return "position", "must increase strictly"
        return None

    def contribute(self, terms: Terms) -> None:
        if terms.position_friction:
            raise ValueError("only one position_friction per axis")
        terms.position_friction.extend(zip(self.values["position"], self.values["scale"],
                                           strict=True))
