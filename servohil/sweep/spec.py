"""A sweep's specification: what every run shares, what varies over a grid, what is drawn.

    name = "friction"            # names the output files
    seed = 1                     # the sweep's seed: run i's seed derives from (seed, i)
    samples = 20                 # draws of [random] per grid point (default 1)

    [fixed]                      # every run (defaults: those of `servohil simulate`)
    duration = 5.0
    reference = "paper2"

    [grid]                       # every combination, in the order written
    dob = ["none", "sym", "asym"]
    "plant.*.friction.fc_neg" = [20.0, 25.0]

    [random]                     # drawn per run from its seed
    "plant.*.friction.fc_neg" = { relative = 0.2 }      # the plant's value ± 20 %, uniform
    "plant.x.effects.load_torque.torque" = { uniform = [0.0, 0.02] }
    "model.*.friction.fs_neg" = { normal = [27.0, 1.0] }
    delay = { choice = [0, 1] }

A name is a run setting (`SETTINGS`) or a machine parameter
``plant|model.AXIS.KEY``: AXIS is x, y or * (every axis, one value); KEY is a key of the
axis table (``inertia``), of its friction (``friction.fc_neg``) or of one of its effects
by type (``effects.cogging.amplitude``; the effect is added if the file has none).
Distributions: ``uniform = [low, high]``, ``loguniform = [low, high]``,
``normal = [mean, sd]``, ``relative = s`` (the file's value times 1 + U(−s, s)),
``choice = [a, b, …]``.  A name is in one section only.
"""

from __future__ import annotations

import itertools
import math
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from servohil.errors import ServohilError

# run setting: default (None: as `servohil simulate` chooses)
SETTINGS: dict[str, Any] = {
    "plant": "plant", "model": "model", "reference": "paper1", "duration": 5.0,
    "substeps": 10, "dob": None, "dob_gain": "poly", "dob_discretisation": "exact",
    "delay": 1, "quantize": "shaped", "lq_weights": None, "dob_weights": None,
}
CONTROLLER = ("dob", "dob_gain", "dob_discretisation", "delay", "quantize", "lq_weights",
              "dob_weights")  # the settings that make a run's controller
MACHINES = ("plant", "model")
DISTRIBUTIONS = ("uniform", "loguniform", "normal", "relative", "choice")
MAX_RUNS = 1_000_000


@dataclass(frozen=True)
class Run:
    """One run: its place in the sweep, its seed and the values it takes."""

    index: int
    seed: int
    values: dict[str, Any]  # every varied name -> its value in this run


@dataclass(frozen=True)
class Spec:
    name: str
    seed: int
    samples: int
    fixed: dict[str, Any]
    grid: dict[str, list]
    random: dict[str, dict[str, Any]]
    source: str = "<spec>"
    base_docs: dict[str, dict] = field(default_factory=dict, repr=False)  # machine -> TOML doc

    @property
    def varied(self) -> list[str]:
        return [*self.grid, *(n for n in self.random if n not in self.grid)]

    def setting(self, name: str) -> Any:
        return self.fixed.get(name, SETTINGS.get(name))

    def runs(self) -> list[Run]:
        """Every run, grid point by grid point, ``samples`` draws each."""
        combos = list(itertools.product(*self.grid.values())) or [()]
        out = []
        for c, combo in enumerate(combos):
            for s in range(self.samples):
                index = c * self.samples + s
                seed = int(np.random.SeedSequence([self.seed, index]).generate_state(1)[0])
                rng = np.random.default_rng(seed)
                values = dict(zip(self.grid, combo, strict=True))
                for name, dist in self.random.items():
                    values[name] = _draw(rng, dist, lambda n=name: self.nominal(n))
                out.append(Run(index, seed, values))
        return out

    def nominal(self, name: str) -> float:
        """A machine parameter's value in the file the run starts from (for ``relative``)."""
        machine, axes, path = split_parameter(name)
        doc = self.base_docs[machine]
        found = {a: lookup(doc["axes"][a], path) for a in axes_of(doc, axes)}
        values = set(found.values())
        if None in values:
            raise ServohilError(f"{self.source}: random.{name}: relative needs a value in "
                                f"the {machine} file, and it has none")
        if len(values) != 1:
            raise ServohilError(f"{self.source}: random.{name}: the axes' values differ "
                                f"({found}); name the axis")
        return float(values.pop())


def _draw(rng: np.random.Generator, dist: dict[str, Any], nominal: Callable[..., float]) -> Any:
    (kind, arg), = dist.items()
    if kind == "uniform":
        return float(rng.uniform(arg[0], arg[1]))
    if kind == "loguniform":
        return float(math.exp(rng.uniform(math.log(arg[0]), math.log(arg[1]))))
    if kind == "normal":
        return float(rng.normal(arg[0], arg[1]))
    if kind == "relative":
        return float(nominal() * (1.0 + rng.uniform(-arg, arg)))
    return arg[int(rng.integers(len(arg)))]  # choice


def split_parameter(name: str) -> tuple[str, str, list[str]]:
    """(machine, axis or '*', key path) of ``plant|model.AXIS.KEY...``."""
    machine, axis, *path = name.split(".")
    return machine, axis, path


def axes_of(doc: dict, axis: str) -> list[str]:
    return list(doc.get("axes", {})) if axis == "*" else [axis]


def lookup(table: dict, path: list[str]) -> Any:
    """The value at ``path`` in an axis table (effects addressed by type), or None."""
    if path[0] == "effects":
        for e in table.get("effects", []):
            if e.get("type") == path[1]:
                return e.get(path[2])
        return None
    for key in path[:-1]:
        table = table.get(key, {})
    return table.get(path[-1])


def assign(table: dict, path: list[str], value: Any) -> None:
    """Set the value at ``path`` in an axis table, adding an effect entry if needed."""
    if path[0] == "effects":
        effects = table.setdefault("effects", [])
        entry = next((e for e in effects if e.get("type") == path[1]), None)
        if entry is None:
            entry = {"type": path[1]}
            effects.append(entry)
        entry[path[2]] = value
        return
    for key in path[:-1]:
        table = table.setdefault(key, {})
    table[path[-1]] = value


def _check_name(source: str, where: str, name: str, docs: dict[str, dict]) -> None:
    if name in SETTINGS:
        return
    parts = name.split(".")
    if parts[0] not in MACHINES or len(parts) < 3:
        raise ServohilError(f"{source}: {where}.{name}: unknown name (a setting: "
                            f"{', '.join(SETTINGS)}; or plant|model.AXIS.KEY)")
    machine, axis, path = split_parameter(name)
    if axis != "*" and axis not in docs[machine].get("axes", {}):
        raise ServohilError(f"{source}: {where}.{name}: the {machine} has no axis {axis!r}")
    if path[0] == "effects" and len(path) != 3:
        raise ServohilError(f"{source}: {where}.{name}: expected effects.TYPE.PARAMETER")


def _check_distribution(source: str, name: str, dist: Any) -> dict[str, Any]:
    where = f"{source}: random.{name}"
    if not isinstance(dist, dict) or len(dist) != 1 or next(iter(dist)) not in DISTRIBUTIONS:
        raise ServohilError(f"{where}: expected one of {{{', '.join(DISTRIBUTIONS)}}} = ...")
    (kind, arg), = dist.items()
    if kind == "choice":
        if not isinstance(arg, list) or not arg:
            raise ServohilError(f"{where}: choice needs a non-empty list")
        return dist
    if kind == "relative":
        if not _finite(arg) or not 0 <= arg < 1:
            raise ServohilError(f"{where}: relative needs a spread 0 <= s < 1, got {arg!r}")
        return dist
    if not (isinstance(arg, list) and len(arg) == 2 and all(_finite(v) for v in arg)):
        raise ServohilError(f"{where}: {kind} needs two numbers, got {arg!r}")
    if kind == "normal" and arg[1] < 0:
        raise ServohilError(f"{where}: normal needs sd >= 0, got {arg[1]!r}")
    if kind in ("uniform", "loguniform") and not arg[0] <= arg[1]:
        raise ServohilError(f"{where}: {kind} needs low <= high, got {arg!r}")
    if kind == "loguniform" and arg[0] <= 0:
        raise ServohilError(f"{where}: loguniform needs low > 0, got {arg[0]!r}")
    return dist


def _finite(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def parse(text: str, source: str = "<spec>",
          machine_docs: Callable[[str], dict[str, Any]] | None = None) -> Spec:
    """A specification from TOML text; ``machine_docs(name) -> doc`` loads plant/model files."""
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ServohilError(f"{source}: TOML: {exc}") from None
    unknown = set(doc) - {"name", "seed", "samples", "fixed", "grid", "random"}
    if unknown:
        raise ServohilError(f"{source}: unknown key(s) {sorted(unknown)} (expected name, seed, "
                            "samples, [fixed], [grid], [random])")
    name = doc.get("name", Path(source).stem)
    if not isinstance(name, str) or not name or "/" in name:
        raise ServohilError(f"{source}: name: expected a file-name-safe string, got {name!r}")
    seed, samples = doc.get("seed", 0), doc.get("samples", 1)
    for key, v in (("seed", seed), ("samples", samples)):
        if isinstance(v, bool) or not isinstance(v, int) or v < (0 if key == "seed" else 1):
            raise ServohilError(f"{source}: {key}: expected an integer >= "
                                f"{0 if key == 'seed' else 1}, got {v!r}")
    sections = {}
    for key in ("fixed", "grid", "random"):
        sections[key] = doc.get(key, {})
        if not isinstance(sections[key], dict):
            raise ServohilError(f"{source}: {key}: expected a table")
    fixed, grid, random = sections["fixed"], sections["grid"], sections["random"]
    seen: dict[str, str] = {}
    for key, table in sections.items():
        for n in table:
            if n in seen:
                raise ServohilError(f"{source}: {key}.{n}: also in [{seen[n]}]; give it once")
            seen[n] = key
    for n, values in grid.items():
        if not isinstance(values, list) or not values:
            raise ServohilError(f"{source}: grid.{n}: expected a non-empty list of values")
    if samples > 1 and not random:
        raise ServohilError(f"{source}: samples = {samples} draws nothing without [random]")
    for n in ("plant", "model", "reference"):
        if n in random:
            raise ServohilError(f"{source}: random.{n}: choose files and references on the "
                                "grid or in [fixed]")
    docs = {}
    for m in MACHINES:
        if m in grid:
            raise ServohilError(f"{source}: grid.{m}: one {m} file per sweep (vary its "
                                f"parameters as {m}.AXIS.KEY)")
        spec_file = fixed.get(m, SETTINGS[m])
        if not isinstance(spec_file, str):
            raise ServohilError(f"{source}: fixed.{m}: expected a file name or shipped name")
        docs[m] = machine_docs(spec_file) if machine_docs else {}
    for key, table in sections.items():
        for n in table:
            _check_name(source, key, n, docs)
    random = {n: _check_distribution(source, n, d) for n, d in random.items()}
    count = samples * math.prod(len(v) for v in grid.values())
    if count > MAX_RUNS:
        raise ServohilError(f"{source}: {count} runs; at most {MAX_RUNS} in one sweep")
    return Spec(name=name, seed=seed, samples=samples, fixed=fixed, grid=grid, random=random,
                source=source, base_docs=docs)
