"""The catalogue of extra physical effects (DESIGN.md section 6), one module each.

Implemented: load_torque, cogging, torque_gain.  The rest of the catalogue
(position_friction, inertia, delay, encoder_cyclic_error, backlash, compliance, ...)
arrives with the diagnosis work.
"""

from servohil.plant.effects.base import Effect, Param, Terms
from servohil.plant.effects.cogging import Cogging
from servohil.plant.effects.load_torque import LoadTorque
from servohil.plant.effects.torque_gain import TorqueGain

EFFECTS: dict[str, type[Effect]] = {cls.type: cls for cls in (LoadTorque, Cogging, TorqueGain)}

__all__ = ["EFFECTS", "Effect", "Param", "Terms"]
