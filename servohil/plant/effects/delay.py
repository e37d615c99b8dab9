"""`delay`: transport delay of the torque command beyond the bus cycle (amplifier latency).

The torque acting at time t is the command that started at t − delay.  TOML: ``delay``
[s], 0 ≤ delay ≤ 0.05 (the plant remembers 64 commands).
"""

from servohil.plant.effects.base import Effect, Param, Terms

MAX_DELAY_S = 0.05


class Delay(Effect):
    type = "delay"
    doc = "transport delay of the torque command"
    params = (Param("delay", "s", "extra delay of the torque command", check="nonnegative"),)

    def check(self) -> tuple[str, str] | None:
        if self.values["delay"] > MAX_DELAY_S:
            return "delay", f"must be <= {MAX_DELAY_S} s, got {self.values['delay']}"
        return None

    def contribute(self, terms: Terms) -> None:
        terms.delay += self.values["delay"]
