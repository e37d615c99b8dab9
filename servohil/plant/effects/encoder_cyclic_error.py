"""`encoder_cyclic_error`: a reading error periodic in motor angle (eccentric disc, once
or twice per revolution, interpolation error at higher orders).

The encoder reports θ + Σ amplitude_i · sin(harmonic_i · θ + phase_i), quantised.  The
motion is not affected, only what the controller sees.  TOML: ``amplitude`` [rad],
``harmonic`` [cycles per revolution], ``phase`` [rad], lists of equal length.
"""

from servohil.plant.effects.base import Effect, Terms
from servohil.plant.effects.cogging import harmonic_params, harmonics_check


class EncoderCyclicError(Effect):
    type = "encoder_cyclic_error"
    doc = "encoder reading error periodic in motor angle"
    params = harmonic_params("rad")

    def check(self) -> tuple[str, str] | None:
        return harmonics_check(self.values)

    def contribute(self, terms: Terms) -> None:
        v = self.values
        terms.encoder_error.extend(zip(v["amplitude"], v["harmonic"], v["phase"], strict=True))
