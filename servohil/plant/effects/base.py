"""The interface every extra physical effect implements, and the terms it feeds the kernel.

An effect is one small module: a subclass of `Effect` naming its TOML ``type``, its
parameters (name, unit, kind, constraint, meaning) and how it changes the plant's
kernel terms.  The same object serves as truth in the emulator and as a candidate
explanation in the analysis.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, ClassVar, TypeVar

import numpy as np

from servohil.plant.params import TAB_COGGING, TAB_ENCODER, TAB_POSITION_FRICTION

if TYPE_CHECKING:
    from _typeshed import DataclassInstance

FrictionT = TypeVar("FrictionT", bound="DataclassInstance")  # machine.Friction (it imports us)


@dataclass(frozen=True)
class Param:
    """One parameter of an effect as it appears in the TOML table."""

    name: str
    unit: str
    doc: str
    is_list: bool = False
    check: str = "finite"  # "finite", "positive" or "nonnegative"

    def parse(self, value: Any) -> str | float | list[float]:
        """The parsed value, or an error message (a str) naming what is wrong."""
        values = value if self.is_list else [value]
        if self.is_list and not isinstance(value, list):
            return f"expected a list of numbers, got {type(value).__name__}"
        if self.is_list and not value:
            return "expected a non-empty list of numbers"
        out = []
        for v in values:
            if isinstance(v, bool) or not isinstance(v, int | float):
                return f"expected a number, got {type(v).__name__} {v!r}"
            v = float(v)
            if not math.isfinite(v):
                return f"must be finite, got {v}"
            if self.check == "positive" and v <= 0:
                return f"must be > 0, got {v}"
            if self.check == "nonnegative" and v < 0:
                return f"must be >= 0, got {v}"
            out.append(v)
        return out if self.is_list else out[0]


@dataclass
class Terms:
    """What the plant kernel integrates, beyond the rigid body and LuGre friction."""

    torque_gain: float = 1.0
    load_torque: float = 0.0
    added_mass: float = 0.0
    delay: float = 0.0
    backlash: float = 0.0
    compliance: tuple[float, float, float] | None = None  # stiffness, damping, load share
    cogging: list[tuple[float, float, float]] = field(default_factory=list)
    position_friction: list[tuple[float, float]] = field(default_factory=list)
    encoder_error: list[tuple[float, float, float]] = field(default_factory=list)

    def table(self) -> np.ndarray:
        """The (k, 4) table of rows [kind, a, b, c] the kernels read (params.TAB_*)."""
        rows = [(TAB_COGGING, *c) for c in self.cogging]
        rows += [(TAB_POSITION_FRICTION, x, s, 0.0) for x, s in sorted(self.position_friction)]
        rows += [(TAB_ENCODER, *e) for e in self.encoder_error]
        return np.array(rows, dtype=np.float64).reshape(-1, 4)


class Effect:
    """Base class: subclasses set `type`, `doc`, `params` and implement `contribute`.

    Effects with ``in_friction`` set are LuGre parameters rather than extra terms: their
    TOML form is keys of ``[axes.<name>.friction]`` (see `FrictionEffect`).
    """

    type: ClassVar[str]
    doc: ClassVar[str]
    params: ClassVar[tuple[Param, ...]]
    in_friction: ClassVar[bool] = False

    def __init__(self, values: dict[str, Any]) -> None:
        self.values = values

    def check(self) -> tuple[str, str] | None:
        """Cross-parameter check: (key, reason) of the first problem, or None."""
        return None

    def contribute(self, terms: Terms) -> None:
        raise NotImplementedError

    def to_toml(self) -> dict[str, Any]:
        return {"type": self.type, **self.values}

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.values})"


class FrictionEffect(Effect):
    """A catalogue entry that is part of the LuGre law itself (its keys live in [friction])."""

    in_friction = True

    def contribute(self, terms: Terms) -> None:  # acts through the friction parameters
        pass

    def apply(self, friction: FrictionT) -> FrictionT:
        """The friction parameters with this effect's values set."""
        from dataclasses import replace

        return replace(friction, **self.values)
