"""The catalogue of extra physical effects one module each.

Each effect is used both by the emulator (as truth) and by the analysis (as a candidate
explanation).  Extra terms, in ``[[axes.<name>.effects]]``: load_torque, cogging,
torque_gain, inertia, delay, position_friction, encoder_cyclic_error, compliance,
backlash.  Parts of the LuGre law, as keys of ``[axes.<name>.friction]``:
asymmetric_friction, stribeck, viscous.
"""

from servohil.plant.effects.backlash import Backlash
from servohil.plant.effects.base import Effect, FrictionEffect, Param, Terms
from servohil.plant.effects.cogging import Cogging
from servohil.plant.effects.compliance import Compliance
from servohil.plant.effects.delay import Delay
from servohil.plant.effects.encoder_cyclic_error import EncoderCyclicError
from servohil.plant.effects.friction_law import AsymmetricFriction, Stribeck, Viscous
from servohil.plant.effects.inertia import Inertia
from servohil.plant.effects.load_torque import LoadTorque
from servohil.plant.effects.position_friction import PositionFriction
from servohil.plant.effects.torque_gain import TorqueGain

CATALOGUE: dict[str, type[Effect]] = {cls.type: cls for cls in (
    AsymmetricFriction, Stribeck, Viscous, Cogging, PositionFriction, LoadTorque, Inertia,
    TorqueGain, Delay, EncoderCyclicError, Backlash, Compliance)}
EFFECTS: dict[str, type[Effect]] = {k: v for k, v in CATALOGUE.items() if not v.in_friction}
"""The effects written as [[effects]] entries."""

__all__ = [
    "CATALOGUE", "EFFECTS", "AsymmetricFriction", "Backlash", "Cogging", "Compliance", "Delay",
    "Effect", "EncoderCyclicError", "FrictionEffect", "Inertia", "LoadTorque", "Param",
    "PositionFriction", "Stribeck", "Terms", "TorqueGain", "Viscous",
]
