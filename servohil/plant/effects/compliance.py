"""`compliance`: a two-mass axis, motor and table coupled through the screw's elasticity.

J_m = (1 − load_share)·Jt on the motor side (the encoder's), J_l = load_share·Jt on the
table side (friction and load torque act there), coupled by T = stiffness·(θ_m − θ_l) +
damping·(ω_m − ω_l).  TOML: ``stiffness`` [N m/rad] (> 0), ``damping`` [N m s/rad] (≥ 0),
``load_share`` (0 < load_share < 1), all referred to the motor shaft.
"""

from servohil.plant.effects.base import Effect, Param, Terms


class Compliance(Effect):
    type = "compliance"
    doc = "two-mass resonance between motor and table"
    params = (
        Param("stiffness", "N m/rad", "coupling stiffness at the motor", check="positive"),
        Param("damping", "N m s/rad", "coupling damping at the motor", check="nonnegative"),
        Param("load_share", "1", "fraction of the inertia on the table side", check="positive"),
    )

    def check(self) -> tuple[str, str] | None:
        if not self.values["load_share"] < 1.0:
            return "load_share", f"must be < 1, got {self.values['load_share']}"
        return None

    def contribute(self, terms: Terms) -> None:
        v = self.values
        terms.compliance = (v["stiffness"], v["damping"], v["load_share"])
