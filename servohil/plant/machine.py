"""The machine description (TOML): one schema for the true plant and the model.

A file holds ``[axes.x]`` and/or ``[axes.y]``, each with mechanics, a LuGre
``[axes.<name>.friction]`` table (symmetric eq. (4) when ``fc_neg``/``fs_neg`` are
absent, asymmetric eq. (5) when both are present) and a list ``[[axes.<name>.effects]]``
of extra physical effects.  Every problem is reported as one line naming file, key
and reason.  A name without a path (``plant``, ``model``, ``model_sym``) selects a
description shipped with the package.

An axis' ``eds = "path"`` names the EDS (or DCF) of the drive the emulator impersonates
for it, relative to the TOML file; without one, the emulator's own drive.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Collection
from dataclasses import dataclass, field, replace
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from servohil.errors import ServohilError
from servohil.plant import params as P
from servohil.plant.effects import CATALOGUE, EFFECTS, Effect, Param, Terms

AXIS_NAMES = ("x", "y")
SHIPPED = ("plant", "model", "model_sym")


class DescriptionError(ServohilError):
    """A machine description that cannot be used, with file, key and reason."""

    def __init__(self, source: str, key: str, reason: str) -> None:
        super().__init__(f"{source}: {key}: {reason}")


@dataclass(frozen=True)
class Friction:
    """LuGre parameters, eq. (2)-(5).  ``fc_neg is None`` means symmetric (eq. (4))."""

    sigma0: float
    sigma1: float
    sigma2: float
    fc_pos: float
    fs_pos: float
    vs: float
    fc_neg: float | None = None
    fs_neg: float | None = None

    @property
    def asymmetric(self) -> bool:
        return self.fc_neg is not None

    def symmetric(self) -> Friction:
        """The symmetric design of the seed: F_c, F_s := F_c+, F_s+ for both directions."""
        return replace(self, fc_neg=None, fs_neg=None)


@dataclass(frozen=True)
class Safety:
    """The controller's own limits; exceeding one is a safe stop (zero torque, disable).

    Defaults are generous enough for the seed's references even when tracking fails
    (the symmetric controller lags ~0.6 rad), so they catch runaways, not poor control.
    """

    following_error: float = 2 * math.pi  # |reference − position| [rad]
    position_min: float = -20 * math.pi  # [rad], ±10 revolutions = ±20 mm of travel
    position_max: float = 20 * math.pi
    torque_limit: float | None = None  # [N m], ≤ max_torque; None: max_torque


@dataclass(frozen=True)
class Axis:
    name: str
    node_id: int
    inertia: float
    table_mass: float
    lead: float
    encoder_counts: int
    rated_torque: float
    max_torque: float
    friction: Friction
    effects: tuple[Effect, ...] = ()
    safety: Safety = Safety()
    polarity: int = 1
    """+1, or −1 where the drive's positive direction (0x6064 counting up, positive
    0x6071) is the axis' negative one; the controller inverts position and torque."""
    eds: Path | None = None
    """The EDS/DCF of the drive behind this axis (absolute), None: the emulator's own."""

    @property
    def torque_limit(self) -> float:
        """The controller's torque limit [N m]: the safety table's, else max_torque."""
        t = self.safety.torque_limit
        return self.max_torque if t is None else t

    @property
    def screw_constant(self) -> float:
        """R = lead / 2π [m/rad]."""
        return self.lead / (2.0 * math.pi)

    @property
    def total_inertia(self) -> float:
        """Jt = J + R²M [N m s²] (the seed's misprinted "J + R²" mended), payload included."""
        return self.inertia + self.screw_constant**2 * (self.table_mass + self.terms().added_mass)

    def terms(self) -> Terms:
        terms = Terms()
        for effect in self.effects:
            effect.contribute(terms)
        return terms

    def kernel_params(self, friction: Friction | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(p, tab) for the numba kernels; ``friction`` overrides the axis' own."""
        f = friction or self.friction
        terms = self.terms()
        r = self.screw_constant
        p = np.zeros(P.N_PARAMS)
        p[P.R] = r
        p[P.JT] = self.inertia + r * r * (self.table_mass + terms.added_mass)
        p[P.S0], p[P.S1], p[P.S2] = f.sigma0, f.sigma1, f.sigma2
        p[P.FCP], p[P.FSP], p[P.VS] = f.fc_pos, f.fs_pos, f.vs
        p[P.FCN] = f.fc_pos if f.fc_neg is None else f.fc_neg
        p[P.FSN] = f.fs_pos if f.fs_neg is None else f.fs_neg
        p[P.GAIN] = terms.torque_gain
        p[P.LOAD] = terms.load_torque
        p[P.CPR] = self.encoder_counts
        p[P.DELAY] = terms.delay
        if terms.compliance is not None or terms.backlash > 0:
            _two_mass(p, terms, r * r * self.table_mass)
        return p, terms.table()


def _two_mass(p: np.ndarray, terms: Terms, table_inertia: float) -> None:
    """Coupling parameters and the sub-step rate its stiffest mode needs (|hλ| ≤ 0.25)."""
    from servohil.plant.effects.backlash import CONTACT_DAMPING_RATIO, CONTACT_STIFFNESS

    jt = p[P.JT]
    if terms.compliance is not None:
        k, c, share = terms.compliance
    else:
        share = min(max(table_inertia / jt, 1e-3), 0.999)
        k = CONTACT_STIFFNESS
        j_red = share * (1 - share) * jt
        c = 2 * CONTACT_DAMPING_RATIO * math.sqrt(k * j_red)
    j_red = share * (1 - share) * jt
    p[P.TWO_MASS] = 1.0
    p[P.STIFFNESS], p[P.DAMPING], p[P.LOAD_SHARE] = k, c, share
    p[P.BACKLASH] = terms.backlash
    p[P.SUBSTEP_RATE] = (math.sqrt(k / j_red) + c / j_red) / 0.25


@dataclass(frozen=True)
class Machine:
    axes: dict[str, Axis]
    source: str = "<memory>"
    text: str = field(default="", repr=False)

    def axis(self, name: str) -> Axis:
        return self.axes[name]


_AXIS_KEYS: dict[str, tuple[str, str]] = {
    # key: (kind, constraint)
    "node_id": ("int", "node"),
    "inertia": ("float", "positive"),
    "table_mass": ("float", "nonnegative"),
    "lead": ("float", "positive"),
    "encoder_counts": ("int", "positive"),
    "rated_torque": ("float", "positive"),
    "max_torque": ("float", "positive"),
}
_FRICTION_REQUIRED = ("sigma0", "sigma1", "sigma2", "fc_pos", "fs_pos", "vs")
_FRICTION_OPTIONAL = ("fc_neg", "fs_neg")


def _number(source: str, key: str, value: Any, kind: str, constraint: str) -> float | int:
    if kind == "int":
        if isinstance(value, bool) or not isinstance(value, int):
            raise DescriptionError(source, key, f"expected an integer, got {value!r}")
    elif isinstance(value, bool) or not isinstance(value, int | float):
        raise DescriptionError(source, key, f"expected a number, got {value!r}")
    if not math.isfinite(value):
        raise DescriptionError(source, key, f"must be finite, got {value}")
    if constraint == "positive" and value <= 0:
        raise DescriptionError(source, key, f"must be > 0, got {value}")
    if constraint == "nonnegative" and value < 0:
        raise DescriptionError(source, key, f"must be >= 0, got {value}")
    if constraint == "node" and not 1 <= value <= 127:
        raise DescriptionError(source, key, f"CANopen node id must be 1..127, got {value}")
    return int(value) if kind == "int" else float(value)


def _table(source: str, key: str, value: Any) -> dict[str, Any]:
    if not isinstance(value, dict):
        raise DescriptionError(source, key, f"expected a table, got {value!r}")
    return value


def _unknown(source: str, prefix: str, table: dict[str, Any],
             known: Collection[str]) -> None:
    for k in table:
        if k not in known:
            raise DescriptionError(source, f"{prefix}.{k}", "unknown key")


def _friction(source: str, prefix: str, table: dict[str, Any]) -> Friction:
    _unknown(source, prefix, table, _FRICTION_REQUIRED + _FRICTION_OPTIONAL)
    vals: dict[str, float] = {}
    for k in _FRICTION_REQUIRED + _FRICTION_OPTIONAL:
        if k not in table:
            if k in _FRICTION_REQUIRED:
                raise DescriptionError(source, f"{prefix}.{k}", "missing")
            continue
        vals[k] = _number(source, f"{prefix}.{k}", table[k], "float",
                          "positive" if k == "vs" else "nonnegative")
    if ("fc_neg" in vals) != ("fs_neg" in vals):
        have, lack = ("fc_neg", "fs_neg") if "fc_neg" in vals else ("fs_neg", "fc_neg")
        raise DescriptionError(source, f"{prefix}.{lack}", f"missing ({have} is given; "
                               "asymmetric friction needs both)")
    for c, s in (("fc_pos", "fs_pos"), ("fc_neg", "fs_neg")):
        if c in vals and vals[s] < vals[c]:
            raise DescriptionError(source, f"{prefix}.{s}",
                                   f"static level must be >= {c} ({vals[s]} < {vals[c]})")
    if vals["sigma0"] > 0 and min(vals["fc_pos"], vals.get("fc_neg", 1.0)) <= 0:
        raise DescriptionError(source, f"{prefix}.fc_pos",
                               "Coulomb levels must be > 0 when sigma0 > 0")
    return Friction(**vals)


def _effect(source: str, prefix: str, table: Any) -> Effect:
    table = _table(source, prefix, table)
    if "type" not in table:
        raise DescriptionError(source, f"{prefix}.type", "missing")
    kind = table["type"]
    if kind in CATALOGUE and CATALOGUE[kind].in_friction:
        keys = ", ".join(p.name for p in CATALOGUE[kind].params)
        raise DescriptionError(source, f"{prefix}.type", f"{kind} is part of the LuGre law: "
                               f"set {keys} in [axes.<name>.friction]")
    if kind not in EFFECTS:
        raise DescriptionError(source, f"{prefix}.type",
                               f"unknown effect {kind!r} (known: {', '.join(sorted(EFFECTS))})")
    cls = EFFECTS[kind]
    specs: dict[str, Param] = {p.name: p for p in cls.params}
    _unknown(source, prefix, table, ("type", *specs))
    values: dict[str, Any] = {}
    for name, spec in specs.items():
        if name not in table:
            raise DescriptionError(source, f"{prefix}.{name}", "missing")
        parsed = spec.parse(table[name])
        if isinstance(parsed, str):
            raise DescriptionError(source, f"{prefix}.{name}", parsed)
        values[name] = parsed
    effect = cls(values)
    problem = effect.check()
    if problem:
        raise DescriptionError(source, f"{prefix}.{problem[0]}", problem[1])
    return effect


_SAFETY_KEYS = ("following_error", "position_min", "position_max", "torque_limit")


def _safety(source: str, prefix: str, table: dict[str, Any], max_torque: float) -> Safety:
    _unknown(source, prefix, table, _SAFETY_KEYS)
    vals = {k: _number(source, f"{prefix}.{k}", table[k], "float",
                       "positive" if k in ("following_error", "torque_limit") else "finite")
            for k in _SAFETY_KEYS if k in table}
    safety = Safety(**vals)
    if not safety.position_min < safety.position_max:
        raise DescriptionError(source, f"{prefix}.position_max",
                               f"must be > position_min ({safety.position_max} <= "
                               f"{safety.position_min})")
    if safety.torque_limit is not None and safety.torque_limit > max_torque:
        raise DescriptionError(source, f"{prefix}.torque_limit",
                               f"must be <= max_torque ({safety.torque_limit} > {max_torque})")
    return safety


def _eds(source: str, key: str, value: Any, base: Path) -> Path:
    if not isinstance(value, str) or not value:
        raise DescriptionError(source, key, f"expected the path of an EDS or DCF file, got "
                               f"{value!r}")
    path = (base / value).resolve()
    if not path.is_file():
        raise DescriptionError(source, key, f"no such file {path}")
    return path


def _axis(source: str, name: str, table: dict[str, Any], base: Path) -> Axis:
    prefix = f"axes.{name}"
    _unknown(source, prefix, table,
             (*_AXIS_KEYS, "friction", "effects", "safety", "polarity", "eds"))
    vals: dict[str, Any] = {}
    for k, (kind, constraint) in _AXIS_KEYS.items():
        if k not in table:
            raise DescriptionError(source, f"{prefix}.{k}", "missing")
        vals[k] = _number(source, f"{prefix}.{k}", table[k], kind, constraint)
    if "friction" not in table:
        raise DescriptionError(source, f"{prefix}.friction", "missing")
    friction = _friction(source, f"{prefix}.friction",
                         _table(source, f"{prefix}.friction", table["friction"]))
    effects_raw = table.get("effects", [])
    if not isinstance(effects_raw, list):
        raise DescriptionError(source, f"{prefix}.effects",
                               "expected an array of tables [[...effects]]")
    effects = tuple(_effect(source, f"{prefix}.effects[{i}]", e)
                    for i, e in enumerate(effects_raw))
    safety = _safety(source, f"{prefix}.safety",
                     _table(source, f"{prefix}.safety", table.get("safety", {})),
                     vals["max_torque"])
    polarity = table.get("polarity", 1)
    if isinstance(polarity, bool) or polarity not in (1, -1):
        raise DescriptionError(source, f"{prefix}.polarity", f"must be 1 or -1, got {polarity!r}")
    eds = _eds(source, f"{prefix}.eds", table["eds"], base) if "eds" in table else None
    axis = Axis(name=name, friction=friction, effects=effects, safety=safety,
                polarity=polarity, eds=eds, **vals)
    try:
        terms = axis.terms()
    except ValueError as exc:
        raise DescriptionError(source, f"{prefix}.effects", str(exc)) from None
    if axis.table_mass + terms.added_mass < 0:
        raise DescriptionError(source, f"{prefix}.effects", "inertia: added_mass makes the "
                               f"table mass negative ({axis.table_mass + terms.added_mass} kg)")
    return axis


def parse(text: str, source: str = "<string>", base: Path | None = None) -> Machine:
    """Parse and validate a machine description; relative paths in it (``eds``) are
    relative to `base` (default: the working directory)."""
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise DescriptionError(source, "TOML", str(exc)) from None
    _unknown(source, "", doc, ("axes", "name", "description"))
    for k in ("name", "description"):
        if k in doc and not isinstance(doc[k], str):
            raise DescriptionError(source, k, f"expected a string, got {doc[k]!r}")
    if "axes" not in doc:
        raise DescriptionError(source, "axes", "missing")
    axes_t = _table(source, "axes", doc["axes"])
    if not axes_t:
        raise DescriptionError(source, "axes", "no axis given (expected axes.x and/or axes.y)")
    axes: dict[str, Axis] = {}
    for name, t in axes_t.items():
        if name not in AXIS_NAMES:
            raise DescriptionError(source, f"axes.{name}", "unknown axis (expected x or y)")
        axes[name] = _axis(source, name, _table(source, f"axes.{name}", t), base or Path.cwd())
    ids = [a.node_id for a in axes.values()]
    if len(set(ids)) != len(ids):
        raise DescriptionError(source, "axes.y.node_id", f"node ids must differ, got {ids}")
    return Machine(axes=axes, source=source, text=text)


def load(spec: str | Path) -> Machine:
    """Load a description from a path, or a shipped one by name (``plant``, ``model``, ...)."""
    path = Path(spec)
    if not path.exists() and str(spec) in SHIPPED:
        ref = resources.files("servohil") / "machines" / f"{spec}.toml"
        return parse(ref.read_text(encoding="utf-8"), source=f"{spec} (shipped)",
                     base=Path(str(ref)).parent)
    if not path.exists():
        raise ServohilError(f"{spec}: no such file (shipped descriptions: {', '.join(SHIPPED)})")
    if path.is_dir():
        raise ServohilError(f"{spec}: is a directory, expected a TOML machine description")
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ServohilError(f"{spec}: cannot read: {exc}") from None
    return parse(text, source=str(spec), base=path.parent)


def _toml_value(v: Any) -> str:
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, bool):
        return "true" if v else "false"
    return repr(v)


def dumps(machine: Machine) -> str:
    """The description as TOML text that `parse` reads back to an equal description."""
    lines: list[str] = []
    for name, a in machine.axes.items():
        lines.append(f"[axes.{name}]")
        for k in _AXIS_KEYS:
            lines.append(f"{k} = {_toml_value(getattr(a, k))}")
        if a.polarity != 1:
            lines.append(f"polarity = {a.polarity}")
        if a.eds is not None:
            lines.append(f"eds = {_toml_value(str(a.eds))}")
        lines.append(f"\n[axes.{name}.friction]")
        for k in _FRICTION_REQUIRED + _FRICTION_OPTIONAL:
            v = getattr(a.friction, k)
            if v is not None:
                lines.append(f"{k} = {_toml_value(v)}")
        if a.safety != Safety():
            lines.append(f"\n[axes.{name}.safety]")
            for k in _SAFETY_KEYS:
                v = getattr(a.safety, k)
                if v is not None:
                    lines.append(f"{k} = {_toml_value(v)}")
        for e in a.effects:
            lines.append(f"\n[[axes.{name}.effects]]")
            for k, v in e.to_toml().items():
                lines.append(f"{k} = {_toml_value(v)}")
        lines.append("")
    return "\n".join(lines)
