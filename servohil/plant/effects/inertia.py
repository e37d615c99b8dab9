"""`inertia`: payload mismatch, a mass added to (or, negative, missing from) the table.

Jt = J + R²(M + added_mass).  TOML: ``added_mass`` [kg]; M + added_mass must stay ≥ 0.
"""

from servohil.plant.effects.base import Effect, Param, Terms


class Inertia(Effect):
    type = "inertia"
    doc = "payload mass on the table beyond table_mass"
    params = (Param("added_mass", "kg", "mass added to the table (negative: missing)"),)

    def contribute(self, terms: Terms) -> None:
        terms.added_mass += self.values["added_mass"]
