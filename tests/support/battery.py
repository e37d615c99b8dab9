"""The hidden-effect battery of `diagnose`: cases, their runs, and how a result is judged.

A case is a plant (the shipped model with one hidden effect, or the shipped asymmetric
truth), the model the controller and the analysis believe, a reference and a duration.
The run is the offline loop (`servohil.simulation`), which a lockstep run over the bus
reproduces bit for bit for a plant at rest until the first cycle (`test_diagnose_lockstep.py`
checks the logs' arrays; a load or a cogging moves a lockstep plant during the drives'
enable phase already, a start a few counts away); only counts and commands reach the
analysis.  Shared by the battery's tests and by
``bench/battery.py``, which prints the table.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from servohil import simulation
from servohil.analysis.diagnose import Diagnosis, Options, diagnose
from servohil.analysis.measurement import Measurement
from servohil.controller import references
from servohil.controller.law import Settings, default_dob
from servohil.plant import machine


def sines(amplitude: float, period: float, t_end: float, name: str) -> references.Table:
    """x: A·sin(2πt/T), y: A/2·sin(2πt/0.7T) [rad]."""
    t = np.arange(0, t_end, 0.01)
    xy = np.column_stack([amplitude * np.sin(2 * np.pi * t / period),
                          0.5 * amplitude * np.sin(2 * np.pi * t / (0.7 * period))])
    return references.Table(name=name, t=t, xy=xy)


def shaken(t_end: float) -> references.Table:
    """The ±2 rad sines with a small 5 Hz, ±0.04 rad shake on top."""
    a, b = sines(2.0, 10.0, t_end, "shaken"), sines(0.04, 0.2, t_end, "shake")
    return references.Table(name="shaken", t=a.t, xy=a.xy + b.xy)


def parked(t_end: float) -> references.Table:
    """x on the slow sines, y held at rest (one axis parked while the other moves)."""
    a = sines(3.0, 10.0, t_end, "parked")
    a.xy[:, 1] = 0.0
    return a


def ramp(t_end: float) -> references.Table:
    """x one way at 0.3 rad/s after a 1 s start, y on the slow sines."""
    a = sines(3.0, 10.0, t_end, "ramp")
    t = a.t
    a.xy[:, 0] = -0.3 * np.where(t < 1, t**2 / 2, t - 0.5)
    return a


REFERENCES = {
    "sines": (lambda d: sines(3.0, 10.0, d + 2, "sines"), 8.0),  # slow sines, ±3 rad
    "parked": (lambda d: parked(d + 2), 6.0),
    "ramp": (lambda d: ramp(d + 2), 6.0),
    "shaken": (lambda d: shaken(d + 2), 6.0),  # a sweep with a 5 Hz shake
    "circle": (lambda d: references.get("circle"), 20.0),  # x reverses at 7.5 s, y at 15 s
    "paper1": (lambda d: references.get("paper1"), 20.0),
}


def effect(axis: str, body: str) -> str:
    return f"\n[[axes.{axis}.effects]]\n{body}\n"


@dataclass(frozen=True)
class Case:
    """One hidden-effect run and what a correct diagnosis of it says."""

    name: str
    reference: str
    plant: str  # TOML appended to the model, "truth" for the shipped plant, or a
    # replacement "old=>new" in the model's text
    truth: tuple[str, str] | None  # (effect, axis) or None: nothing to find
    param: str = ""  # the main parameter checked
    value: float = math.nan  # its true value
    model: str = "model"
    expect: str = "found"  # found | nothing | separate | unobservable | bounded
    duration: float | None = None
    also: tuple[tuple[str, str], ...] = field(default=())  # other true effects


def plant_text(case: Case, model: machine.Machine) -> str:
    if case.plant == "truth":
        return machine.load("plant").text
    if "=>" in case.plant:
        old, new = case.plant.split("=>")
        return model.text.replace(old, new, 1)
    return model.text + case.plant


LOAD_X = effect("x", 'type = "load_torque"\ntorque = 0.002')
LOAD_Y = effect("y", 'type = "load_torque"\ntorque = -0.0015')
COG_Y = effect("y", 'type = "cogging"\namplitude = [0.001]\nharmonic = [6.0]\nphase = [0.5]')
COG_X = effect("x", 'type = "cogging"\namplitude = [0.0008]\nharmonic = [11.0]\nphase = [2.0]')

CASES = [
    Case("load x, sines", "sines", LOAD_X, ("load_torque", "x"), "torque", 0.002),
    Case("load y, circle", "circle", LOAD_Y, ("load_torque", "y"), "torque", -0.0015),
    Case("load y, shaken", "shaken", LOAD_Y, ("load_torque", "y"), "torque", -0.0015),
    Case("load x, paper1", "paper1", LOAD_X, ("load_torque", "x"), "torque", 0.002),
    Case("cogging y, sines", "sines", COG_Y, ("cogging", "y"), "amplitude", 0.001),
    Case("cogging x, shaken", "shaken", COG_X, ("cogging", "x"), "amplitude", 0.0008),
    Case("gain 0.9 x, shaken", "shaken", effect("x", 'type = "torque_gain"\ngain = 0.9'),
         ("torque_gain", "x"), "gain", 0.9),
    Case("gain 0.9 y, sines", "sines", effect("y", 'type = "torque_gain"\ngain = 0.9'),
         ("torque_gain", "y"), "gain", 0.9),
    Case("gain 1.1 x, sines", "sines", effect("x", 'type = "torque_gain"\ngain = 1.1'),
         ("torque_gain", "x"), "gain", 1.1),
    Case("inertia x, shaken", "shaken", effect("x", 'type = "inertia"\nadded_mass = 20.0'),
         ("inertia", "x"), "added_mass", 20.0),
    Case("viscous x, sines", "sines", "sigma2 = 1083.0=>sigma2 = 2500.0", ("viscous", "x"),
         "sigma2", 2500.0),
    Case("position friction x, sines", "sines", effect(
        "x", 'type = "position_friction"\nposition = [-0.001, 0.001]\nscale = [0.8, 1.3]'),
        ("position_friction", "x"), "scale", math.nan),
    Case("delay x, shaken", "shaken", effect("x", 'type = "delay"\ndelay = 0.008'),
         ("delay", "x"), "delay", 0.008),
    Case("stribeck x, sines", "sines", "fs_pos = 15.0=>fs_pos = 20.0", ("stribeck", "x"),
         "fs_pos", 20.0),
    Case("asymmetric, sines", "sines", "truth", ("asymmetric_friction", "xy"), "fs_neg", 27.0,
         model="model_sym"),
    Case("asymmetric, paper1", "paper1", "truth", ("asymmetric_friction", "xy"), "fs_neg",
         27.0, model="model_sym"),
    Case("encoder error x, sines", "sines", effect(
        "x", 'type = "encoder_cyclic_error"\namplitude = [5e-5]\nharmonic = [1.0]\n'
        'phase = [0.3]'), ("encoder_cyclic_error", "x"), expect="unobservable"),
    Case("load x + cogging y, sines", "sines", LOAD_X + COG_Y, ("load_torque", "x"), "torque",
         0.002, also=(("cogging", "y"),)),
    Case("load x, one-way ramp", "ramp", LOAD_X, ("load_torque", "x"), "torque", 0.002),
    Case("load y, y parked", "parked", effect("y", 'type = "load_torque"\ntorque = 0.001'),
         ("load_torque", "y"), "torque", 0.001),
] + [Case(f"model itself, {ref}", ref, "", None, expect="nothing")
     for ref in ("sines", "shaken", "circle", "paper1", "parked", "ramp")]


@dataclass
class Result:
    case: Case
    diagnosis: Diagnosis
    before: dict  # per axis prediction (k-step, window) of the model as given
    after: dict  # ... of the written model


def measure(case: Case, duration: float | None = None) -> Measurement:
    model = machine.load(case.model)
    plant = machine.parse(plant_text(case, model), f"hidden: {case.name}")
    make, default = REFERENCES[case.reference]
    d = duration or case.duration or default
    settings = {n: Settings(dob=default_dob(model.axis(n))) for n in model.axes}
    run = simulation.simulate(plant, model, make(d), settings, d)
    return Measurement.from_run(run, model)


_RESULTS: dict[str, Result] = {}


def result(case: Case) -> Result:
    """`run` with the default options, once per case and process (tests share it)."""
    if case.name not in _RESULTS:
        _RESULTS[case.name] = run(case)
    return _RESULTS[case.name]


def case(name: str) -> Case:
    return next(c for c in CASES if c.name == name)


def run(case: Case, opts: Options | None = None) -> Result:
    meas = measure(case)
    d = diagnose(meas, opts)
    before = {n: (f["prediction_rms_counts"], f["window_simulation_rms_counts"])
              for n, f in d.rounds[0].figures.items()}
    after = before
    if d.added:
        again = diagnose(meas.with_model(machine.parse(machine.dumps(d.model), "written")),
                         Options(iterate=0))
        after = {n: (f["prediction_rms_counts"], f["window_simulation_rms_counts"])
                 for n, f in again.rounds[0].figures.items()}
    return Result(case, d, before, after)


def true_value(case: Case, finding) -> float:
    """The truth for the finding's main parameter (position friction: the true line at
    the knot the finding names)."""
    if case.param == "scale":
        _key, i = finding.main[0].rstrip("]").split("[")
        x = finding.params["position"][int(i)]
        return float(np.interp(x, [-0.001, 0.001], [0.8, 1.3]))
    return case.value


def false_claims(res: Result) -> list[str]:
    """Claims that are not the planted effect(s)."""
    c = res.case
    allowed = set()
    if c.truth is not None:
        eff, axes = c.truth
        allowed |= {(eff, a) for a in axes}
    allowed |= set(c.also)
    return [f"{f.effect} ({f.axis})" for f in res.diagnosis.added
            if (f.effect, f.axis) not in allowed]


def verdict(res: Result) -> dict:
    """The row of the battery's table, with ``ok`` saying whether the case passed."""
    c, d = res.case, res.diagnosis
    row = {"case": c.name, "reference": c.reference, "claims": [f"{f.effect} ({f.axis})"
                                                                 for f in d.added],
           "false": false_claims(res), "error": None, "covered": None,
           "prediction": {n: (res.before[n], res.after[n]) for n in res.before}}
    ok = not row["false"]
    if c.expect == "found":
        eff, axes = c.truth
        first = d.added[0] if d.added else None
        named = first is not None and first.effect == eff and first.axis in axes
        ok &= named
        if named and c.param:
            truth = true_value(c, first)
            row["error"] = first.main[1] / truth - 1
            ok &= abs(row["error"]) <= 0.15
            lo_hi = first.interval and _interval_of(first)
            row["covered"] = bool(lo_hi and lo_hi[0] <= truth <= lo_hi[1])
        for eff2, ax2 in c.also:
            ok &= any((f.effect, f.axis) == (eff2, ax2) for f in d.added)
    elif c.expect == "nothing":
        ok &= not d.added
    elif c.expect == "unobservable":
        ok &= not d.added and any(u["effect"] == c.truth[0] and u["axis"] == c.truth[1]
                                  and "unobservable" in u["message"] for u in d.unobservable)
    elif c.expect == "separate":
        ok &= bool(d.confounded)
    elif c.expect == "bounded":  # the true effect, or nothing, or a confounding named
        eff, axes = c.truth
        ok &= all(f.effect == eff and f.axis in axes for f in d.added)
    row["ok"] = bool(ok)
    return row


def _interval_of(f) -> tuple[float, float] | None:
    from servohil.analysis.explain import main_of

    v = main_of(f.interval, f.main[0])
    return (float(v[0]), float(v[1])) if v is not None else None


# -- calibration: seeded hidden effects of random size --------------------------------

CALIBRATION_KINDS = ("load_torque", "torque_gain", "inertia", "viscous", "cogging", "stribeck",
                     "delay", "asymmetric_friction")


@dataclass(frozen=True)
class Draw:
    """One seeded hidden-effect run for the interval calibration."""

    seed: int
    effect: str
    axis: str
    reference: str
    param: str
    truth: float
    plant_toml: str


def draw(seed: int) -> Draw:
    """The seed-th calibration run: the effect by turns, its axis, size (and harmonic or
    phase) drawn from the seed."""
    rng = np.random.default_rng(seed)
    kind = CALIBRATION_KINDS[seed % len(CALIBRATION_KINDS)]
    axis = str(rng.choice(["x", "y"]))
    model = machine.load("model")
    text = model.text
    ref = "sines"
    if kind == "load_torque":
        v = float(rng.choice([-1, 1]) * rng.uniform(0.5e-3, 3e-3))
        text += effect(axis, f'type = "load_torque"\ntorque = {v!r}')
        param = "torque"
    elif kind == "torque_gain":
        v = float(rng.choice([-1, 1]) * rng.uniform(0.03, 0.15) + 1)
        text += effect(axis, f'type = "torque_gain"\ngain = {v!r}')
        param, ref = "gain", "shaken"
    elif kind == "inertia":
        v = float(rng.uniform(5.0, 30.0))
        text += effect(axis, f'type = "inertia"\nadded_mass = {v!r}')
        param, ref = "added_mass", "shaken"
    elif kind == "cogging":
        v = float(rng.uniform(0.5e-3, 1.5e-3))
        h = float(rng.choice([6, 8, 11, 15]))
        ph = float(rng.uniform(-np.pi, np.pi))
        text += effect(axis, f'type = "cogging"\namplitude = [{v!r}]\nharmonic = [{h!r}]\n'
                                  f'phase = [{ph!r}]')
        param = "amplitude"
    elif kind == "delay":
        v = float(rng.uniform(2e-3, 10e-3))
        text += effect(axis, f'type = "delay"\ndelay = {v!r}')
        param, ref = "delay", "shaken"
    else:  # LuGre parameters of one axis
        key, v = {"viscous": ("sigma2", rng.uniform(1500.0, 4000.0)),
                  "stribeck": ("fs_pos", rng.uniform(16.0, 24.0)),
                  "asymmetric_friction": ("fs_neg", rng.uniform(25.5, 30.0))}[kind]
        v = float(v)
        a = model.axis(axis)
        axes = dict(model.axes)
        axes[axis] = replace(a, friction=replace(a.friction, **{key: v}))
        text = machine.dumps(replace(model, axes=axes))
        param = key
    return Draw(seed, kind, axis, ref, param, v, text)


def calibration_run(d: Draw, duration: float = 6.0) -> dict:
    """Diagnose one draw: claimed first, its main value, 1-sigma, 95 % interval, covered."""
    case = Case(f"seed {d.seed}", d.reference, "", (d.effect, d.axis))
    model = machine.load("model")
    plant = machine.parse(d.plant_toml, f"calibration seed {d.seed}")
    make, _default = REFERENCES[d.reference]
    settings = {n: Settings(dob=default_dob(model.axis(n))) for n in model.axes}
    meas = Measurement.from_run(simulation.simulate(plant, model, make(duration), settings,
                                                    duration), model)
    diag = diagnose(meas)
    hit = next((f for f in diag.added if (f.effect, f.axis) == (d.effect, d.axis)), None)
    out = {"seed": d.seed, "effect": d.effect, "axis": d.axis, "reference": d.reference,
           "param": d.param, "truth": d.truth, "claims": [f"{f.effect} ({f.axis})"
                                                          for f in diag.added],
           "claimed": hit is not None, "value": None, "sigma": None, "interval": None,
           "covered": False, "case": case.name}
    if hit is not None:
        iv = _interval_of(hit)
        out.update(value=hit.main[1], sigma=hit.main[2], interval=iv,
                   covered=bool(iv and iv[0] <= d.truth <= iv[1]))
    return out
