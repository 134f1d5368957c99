"""The declaration of a setting (`knob`: default, range, label, description, stage, place
in the sidebar, CLI flag) and the validation derived from it."""
from __future__ import annotations

import copy
import math
from dataclasses import field
from typing import Any, Callable, Mapping

from ..errors import ScanToCADError

#: The stages the knobs belong to, in pipeline order.
GROUPS = ("segmentation", "identification", "fit", "refinement", "filters")


def knob(default, lo: float | None = None, hi: float | None = None, *, label: str, doc: str, group: str,
         user: int = 0, unit: str = "", soft: tuple | None = None, open_lo: bool = False, open_hi: bool = False,
         options: tuple = (), strict: bool = False, cli: str | None = None, inf_ok: bool = False,
         check: Callable[[str, Any], None] | None = None):
    """A ReconstructSettings field. lo, hi: the valid range (inclusive; open_lo / open_hi:
    exclusive); unit: "m", "deg", "share" (0 to 1) or ""; soft: the sidebar's slider range;
    options: ((value, label, description), ...) of a text knob, the only values allowed
    where strict; user: its place in the sidebar (0: advanced); cli: a flag of its own on
    the reconstruct command; inf_ok: math.inf is allowed (the check it sets is off);
    check(name, value): raises for a bad value of a structured knob (a list or a mapping)."""
    assert group in GROUPS, group
    meta = dict(kind=type(default), lo=lo, hi=hi, open_lo=open_lo, open_hi=open_hi, label=label, doc=doc,
                group=group, user=user, unit=unit, soft=soft, options=options, strict=strict, cli=cli,
                inf_ok=inf_ok, check=check)
    if isinstance(default, (list, dict)):
        return field(default_factory=lambda: copy.deepcopy(default), metadata=meta)
    return field(default=default, metadata=meta)


def _bad(name: str, want: str, value) -> ScanToCADError:
    return ScanToCADError(f"Setting {name} must be {want}, got {value!r}")


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def counts_by_group(name: str, v) -> None:
    if not isinstance(v, Mapping) or not all(isinstance(n, int) and not isinstance(n, bool) and 1 <= n <= 100000
                                             for n in v.values()):
        raise _bad(name, "a mapping of group names to whole numbers from 1 to 100000", v)


def parameter_lists(name: str, v) -> None:
    if not isinstance(v, Mapping) or not all(isinstance(p, (list, tuple)) and all(isinstance(n, str) for n in p)
                                             for p in v.values()):
        raise _bad(name, "a mapping of class names to lists of parameter names", v)


def give_up_pairs(name: str, v) -> None:
    if not isinstance(v, (list, tuple)) or not all(
            isinstance(p, (list, tuple)) and len(p) == 2 and isinstance(p[0], int) and not isinstance(p[0], bool)
            and p[0] >= 1 and _is_number(p[1]) and 0.0 <= p[1] <= 1.0 for p in v):
        raise _bad(name, "a list of [evaluations (a positive whole number), share (0 to 1)] pairs", v)


def plateau_pair(name: str, v) -> None:
    if not isinstance(v, (list, tuple)) or (len(v) and not (
            len(v) == 2 and all(_is_number(x) for x in v) and v[0] > 0 and 0.0 <= v[1] < 1.0)):
        raise _bad(name, "[] or [Jacobians (> 0), share (0 to 1)]", v)


def name_list(name: str, v) -> None:
    if not isinstance(v, (list, tuple)) or not all(isinstance(x, str) for x in v):
        raise _bad(name, "a list of model names", v)


def _range_text(m: Mapping) -> str:
    lo, hi = m["lo"], m["hi"]
    whole = m["kind"] is int
    what = "a whole number" if whole else "a number"
    if lo is not None and hi is not None:
        if whole:
            return f"{what} from {lo} to {hi}"
        return f"{what} in {'(' if m['open_lo'] else '['}{lo}, {hi}{')' if m['open_hi'] else ']'}"
    if lo is not None:
        return f"{what} {'>' if m['open_lo'] else '>='} {lo}"
    return what


def check_knob(f, value) -> None:
    """Raises ScanToCADError where `value` is not valid for the field f."""
    m, name = f.metadata, f.name
    if m["check"] is not None:
        m["check"](name, value)
    elif m["kind"] is bool:
        if not isinstance(value, bool):
            raise _bad(name, "True or False", value)
    elif m["kind"] is str:
        if not isinstance(value, str):
            raise _bad(name, "text", value)
        allowed = [o[0] for o in m["options"]]
        if m["strict"] and value not in allowed:
            raise _bad(name, f"one of {allowed}", value)
    else:
        ok = _is_number(value) and (m["kind"] is float or isinstance(value, int)) and \
            (math.isfinite(value) or (m["inf_ok"] and value == math.inf))
        lo, hi = m["lo"], m["hi"]
        if ok and lo is not None:
            ok = value > lo if m["open_lo"] else value >= lo
        if ok and hi is not None:
            ok = value < hi if m["open_hi"] else value <= hi
        if not ok:
            raise _bad(name, _range_text(m), value)
