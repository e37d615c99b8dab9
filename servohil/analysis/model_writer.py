"""`--write-model`: the input model file with the claims written in, its layout kept.

The model file is edited, not regenerated (tomlkit keeps comments, units, key order and
the ``name``): a friction key a claim changed gets its new value, its own comment kept
and a note appended saying where the value came from (the log, the claim, its 95 %
interval, the value it replaces); an effect a claim added becomes a new
``[[axes.<name>.effects]]`` table with that note above it and the unit after each
parameter.  Run again on its own output (`servohil identify`'s rounds), a key's older
note is replaced by the newer one.  Values are written to `DIGITS` significant digits.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable
from typing import Any

import tomlkit
from tomlkit.items import AoT, Item, Table

from servohil.plant import machine as machine_mod
from servohil.plant.effects import CATALOGUE, Effect
from servohil.plant.machine import Axis, Machine

DIGITS = 6  # significant digits of a written value
NOTE = "servohil:"  # marks the note this module appends to a key's comment
COMMENT_COLUMN = 25  # where the shipped files' key comments start

FRICTION_KEYS = ("sigma0", "sigma1", "sigma2", "fc_pos", "fs_pos", "vs", "fc_neg", "fs_neg")


def rounded(v):
    """``v`` to DIGITS significant digits (lists element-wise; ints as they are)."""
    if isinstance(v, list):
        return [rounded(x) for x in v]
    if isinstance(v, int) or not math.isfinite(v) or v == 0:  # bool is an int
        return v
    return float(f"{v:.{DIGITS}g}")


def _num(v: float) -> str:
    return f"{v:.4g}"


def _unit(effect: str, key: str) -> str:
    for p in CATALOGUE[effect].params if effect in CATALOGUE else ():
        if p.name == key:
            return p.unit
    return ""


def _friction_effect(key: str) -> str:
    """The catalogue entry whose TOML keys include this friction key."""
    for name in ("asymmetric_friction", "stribeck", "viscous"):
        if any(p.name == key for p in CATALOGUE[name].params):
            return name
    return "friction"


def claim_note(claim: dict, key: str | None, log: str) -> str:
    """Where a value came from: the claim, the log, the 95 % interval of ``key``."""
    what = f"{claim['effect']} ({claim['axis']}) claimed from {log}"
    if key is not None and key in (claim.get("not_determined") or ()):
        return what + f", moved with {claim.get('main', {}).get('name', 'the claim')}, not " \
                      "determined by the log"
    lo_hi = _interval(claim, key)
    if lo_hi is not None:
        what += f", 95 % [{_num(lo_hi[0])}, {_num(lo_hi[1])}]"
    return what


def _interval(claim: dict, key: str | None) -> tuple[float, float] | None:
    """The 95 % interval of one parameter (the main one for key None), if the claim has it;
    else ±1.96 σ."""
    if key is None:
        main = claim.get("main", {})
        iv = main.get("interval_95")
        if iv and None not in iv[:2]:
            return float(iv[0]), float(iv[1])
        key = main.get("name")
    iv = (claim.get("interval_95") or {}).get(key) if key else None
    if iv is not None and not isinstance(iv[0], list) and None not in iv[:2]:
        return float(iv[0]), float(iv[1])
    v, s = (claim.get("params") or {}).get(key), (claim.get("uncertainty") or {}).get(key)
    if isinstance(v, int | float) and isinstance(s, int | float) and math.isfinite(s):
        return v - 1.96 * s, v + 1.96 * s
    return None


def _with_note(item: Item, note: str, unit: str, width: int) -> None:
    """Append ``note`` to the item's comment (an older servohil note replaced)."""
    old = item.trivia.comment.lstrip("#").strip()
    old = old.split(NOTE)[0].rstrip(" ;") if NOTE in old else old
    if not old and unit:
        old = f"[{unit}]"
    item.comment(f"{old}; {NOTE} {note}" if old else f"{NOTE} {note}")
    item.trivia.comment_ws = " " * max(1, COMMENT_COLUMN - width)


def _set(table: Table, key: str, value: Any, note: str, unit: str) -> None:
    value = rounded(value)
    old = table.get(key)
    was = "" if old is None else f", was {_num(float(old)) if not isinstance(old, list) else old}"
    if key in table:
        comment = table[key].trivia.comment
        table[key] = value
        table[key].trivia.comment = comment
    else:
        table.add(key, value)
    _with_note(table[key], note + was, unit, len(f"{key} = {table[key].as_string()}"))


def _claim_for(claims: list[dict], axis: str, effect: str) -> dict | None:
    found = [c for c in claims if c["axis"] == axis and c["effect"] == effect]
    return found[-1] if found else None


def _friction(doc_axis: Table, name: str, old: Axis, new: Axis, claims: list[dict],
              log: str) -> None:
    table = doc_axis["friction"]
    for key in FRICTION_KEYS:
        a, b = getattr(old.friction, key), getattr(new.friction, key)
        if a == b or b is None:
            continue
        effect = _friction_effect(key)
        claim = _claim_for(claims, name, effect)
        if claim is None:  # e.g. a Stribeck claim that moved fs_neg
            claim = next((c for c in reversed(claims) if c["axis"] == name
                          and key in (c.get("params") or {})), None)
        note = (claim_note(claim, key, log) if claim is not None
                else f"changed by the diagnosis of {log}")
        _set(table, key, b, note, _unit(effect, key))
    for key in FRICTION_KEYS:  # a key the new model drops (symmetric again)
        if getattr(new.friction, key) is None and key in table:
            del table[key]


def _effect_table(effect: Effect, note: str) -> Table:
    t = tomlkit.table()
    t.add(tomlkit.comment(f"{NOTE} {note}"))
    t.add("type", effect.type)
    params = {p.name: p for p in type(effect).params}
    for k, v in effect.values.items():
        t.add(k, rounded(v))
        unit = params[k].unit if k in params else ""
        if unit:
            t[k].comment(f"[{unit}]")
            t[k].trivia.comment_ws = " " * max(1, COMMENT_COLUMN - len(f"{k} = {t[k].as_string()}"))
    t.add(tomlkit.nl())
    return t


def _effects(doc_axis: Table, name: str, old: Axis, new: Axis, claims: list[dict],
             log: str) -> None:
    tables = doc_axis.get("effects")
    kept: list[Effect | None] = list(old.effects)
    for e in new.effects:
        claim = _claim_for(claims, name, e.type)
        note = (claim_note(claim, None, log) if claim is not None
                else f"found by the diagnosis of {log}")
        same = next((i for i, o in enumerate(kept) if o is not None and o.type == e.type), None)
        if same is not None:
            o, kept[same] = old.effects[same], None  # kept[same] is old.effects[same]
            if o.values == e.values:
                continue
            index = list(old.effects).index(o)
            assert tables is not None  # the old model has this effect: its file lists it
            t = tables[index]
            for k, v in e.values.items():
                _set(t, k, v, note, _unit(e.type, k))
            continue
        if tables is None:
            tables = AoT([])
            doc_axis.add("effects", tables)
        tables.append(_effect_table(e, note))


def write_text(base: Machine, model: Machine, claims: Iterable[dict], log: str) -> str:
    """The TOML text of ``model``, as an edit of ``base``'s file; ``claims`` are the
    findings' JSON (`Finding.to_json`) that made the changes, ``log`` where they came from."""
    claims = list(claims)
    text = base.text or machine_mod.dumps(base)
    doc = tomlkit.parse(text)
    axes = doc["axes"]
    for name, new in model.axes.items():
        if name not in base.axes:
            continue
        old = base.axis(name)
        _friction(axes[name], name, old, new, claims, log)
        _effects(axes[name], name, old, new, claims, log)
    return re.sub(r"\n{3,}", "\n\n", tomlkit.dumps(doc)).rstrip("\n") + "\n"
