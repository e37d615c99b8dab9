"""`torque_gain`: amplifier / torque-constant error; applied torque = gain · commanded torque.

TOML: ``gain`` (dimensionless, > 0).
"""

from servohil.plant.effects.base import Effect, Param, Terms


class TorqueGain(Effect):
    type = "torque_gain"
    doc = "amplifier or torque-constant error"
    params = (Param("gain", "1", "applied / commanded torque", check="positive"),)

    def contribute(self, terms: Terms) -> None:
        terms.torque_gain *= self.values["gain"]
