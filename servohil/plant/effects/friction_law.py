"""The LuGre-law entries of the catalogue: their TOML form is keys of ``[friction]``.

`asymmetric_friction` (fc_neg, fs_neg: eq. (5) instead of (4)), `stribeck` (fs_pos,
fs_neg, vs: the static peak and its velocity), `viscous` (sigma2).  As candidate
explanations they change the model's friction parameters; they are not [[effects]].
"""

from servohil.plant.effects.base import FrictionEffect, Param


class AsymmetricFriction(FrictionEffect):
    type = "asymmetric_friction"
    doc = "different Coulomb and static levels for negative velocity (eq. (5))"
    params = (
        Param("fc_neg", "N", "Coulomb level for v < 0", check="positive"),
        Param("fs_neg", "N", "static level for v < 0", check="positive"),
    )


class Stribeck(FrictionEffect):
    type = "stribeck"
    doc = "static friction peak above the Coulomb level, decaying with velocity"
    params = (
        Param("fs_pos", "N", "static level for v > 0", check="positive"),
        Param("vs", "m/s", "Stribeck velocity", check="positive"),
    )


class Viscous(FrictionEffect):
    type = "viscous"
    doc = "viscous friction proportional to velocity"
    params = (Param("sigma2", "N s/m", "viscous coefficient", check="nonnegative"),)
