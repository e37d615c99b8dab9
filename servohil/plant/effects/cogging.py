"""`cogging`: torque ripple periodic in motor angle, a sum of harmonics.

T_cog(θ) = Σ amplitude_i · sin(harmonic_i · θ + phase_i).
TOML: ``amplitude`` [N m], ``harmonic`` [cycles per motor revolution], ``phase`` [rad],
three lists of equal length.
"""

from typing import Any

from servohil.plant.effects.base import Effect, Param, Terms


def harmonics_check(values: dict[str, Any]) -> tuple[str, str] | None:
    """amplitude, harmonic and phase lists must have equal lengths."""
    n = len(values["amplitude"])
    for key in ("harmonic", "phase"):
        if len(values[key]) != n:
            return key, f"has {len(values[key])} entries, amplitude has {n}"
    return None


def harmonic_params(amplitude_unit: str) -> tuple[Param, Param, Param]:
    """The three lists of a series periodic in motor angle: amplitude, harmonic, phase."""
    return (
        Param("amplitude", amplitude_unit, "amplitude of each harmonic", is_list=True),
        Param("harmonic", "cycles/rev", "order of each harmonic", is_list=True, check="positive"),
        Param("phase", "rad", "phase of each harmonic", is_list=True),
    )


class Cogging(Effect):
    type = "cogging"
    doc = "torque ripple periodic in motor angle"
    params = harmonic_params("N m")

    def check(self) -> tuple[str, str] | None:
        return harmonics_check(self.values)

    def contribute(self, terms: Terms) -> None:
        v = self.values
        terms.cogging.extend(zip(v["amplitude"], v["harmonic"], v["phase"], strict=True))
