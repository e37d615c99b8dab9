"""`load_torque`: a constant torque on the motor shaft (gravity on an inclined axis, cable drag).

TOML: ``type = "load_torque"``, ``torque`` [N m], positive in the direction of positive θ.
"""

from servohil.plant.effects.base import Effect, Param, Terms


class LoadTorque(Effect):
    type = "load_torque"
    doc = "constant torque on the motor shaft"
    params = (Param("torque", "N m", "constant torque, positive along +θ"),)

    def contribute(self, terms: Terms) -> None:
        terms.load_torque += self.values["torque"]
