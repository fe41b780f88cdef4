"""``cdpr bench --compare OLD.json NEW.json``: two benchmark runs side by side, figure by figure.

This machine's speed moves by tens of percent between runs, and a figure's value moves with it; its
baseline, measured in the same run, moves too. So a figure has *regressed* only when both its value got
worse and its ratio to its baseline (:mod:`stack.bench.figures`; above 1 is better than the baseline) fell,
each by more than ``tolerance`` (default 15 %): a slower host moves the value alone, a baseline that
itself changed (the real-time figures' baselines are the unprivileged ones) the ratio alone. It has
*improved* when both moved the other way by more. Whether smaller or larger is better comes from the
ratio's definition. Figures without a ratio get no verdict. A target met in OLD and missed in NEW is
listed apart, whatever the verdict.

The exit status is 1 when a figure regressed or a met target is now missed, 0 otherwise, 2 when a file
cannot be read: a change can be checked with two runs, before and after.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

__all__ = ["load", "compare", "print_comparison", "DEFAULT_TOLERANCE"]

DEFAULT_TOLERANCE = 0.15
"""Relative change of a figure's ratio taken for a real change (this host's run-to-run spread of the
ratios is about 10 %; of the values, 20 % and more)."""


class BenchFileError(ValueError):
    """A file that is not a ``cdpr bench --json`` record (names the file and what is wrong)."""


def load(path: str | Path) -> dict[str, dict]:
    """The figures of one ``cdpr bench --json`` file, by key."""
    p = Path(path)
    try:
        data = json.loads(p.read_text())
    except (OSError, ValueError) as exc:
        raise BenchFileError(f"{p}: not a readable JSON file ({exc})") from None
    figs = data.get("figures") if isinstance(data, dict) else None
    if not isinstance(figs, list):
        raise BenchFileError(f"{p}: no 'figures' list (written by cdpr bench --json?)")
    out = {}
    for i, f in enumerate(figs):
        if not isinstance(f, dict) or not isinstance(f.get("key"), str):
            raise BenchFileError(f"{p}: figures[{i}] has no 'key'")
        out[f["key"]] = f
    return out


def _change(old, new) -> float | None:
    if not isinstance(old, (int, float)) or not isinstance(new, (int, float)) or not old:
        return None
    c = new / old - 1.0
    return c if math.isfinite(c) else None


def _better_is_smaller(f: dict) -> bool | None:
    """From the figure's own ratio: ``baseline / value`` (smaller is better) or ``value / baseline``."""
    v, b, r = f.get("value"), f.get("baseline_value"), f.get("ratio")
    if not all(isinstance(x, (int, float)) and x for x in (v, b, r)):
        return None
    return abs(r - b / v) <= abs(r - v / b)


def compare(old: dict[str, dict], new: dict[str, dict], tolerance: float = DEFAULT_TOLERANCE) -> dict:
    """Rows for the keys of both runs, with a verdict each, and the keys of one run only.

    Returns ``{"rows": [...], "only_old": [...], "only_new": [...], "regressed": [...], "lost_targets": [...]}``;
    a row is ``{"key", "name", "unit", "old", "new", "value_change", "old_ratio", "new_ratio", "ratio_change",
    "old_met", "new_met", "verdict"}`` with verdict ``"regressed"``, ``"improved"``, ``"same"`` or ``""`` (no
    ratio)."""
    rows = []
    for key in [k for k in new if k in old]:
        o, n = old[key], new[key]
        rc = _change(o.get("ratio"), n.get("ratio"))
        vc = _change(o.get("value"), n.get("value"))
        smaller = _better_is_smaller(n)
        verdict = ""
        if rc is not None and vc is not None and smaller is not None:
            worse = vc > tolerance if smaller else vc < -tolerance
            better = vc < -tolerance if smaller else vc > tolerance
            verdict = ("regressed" if worse and rc < -tolerance else
                       "improved" if better and rc > tolerance else "same")
        rows.append({"key": key, "name": n.get("name", key), "unit": n.get("unit", ""), "old": o.get("value"),
                     "new": n.get("value"), "value_change": vc,
                     "old_ratio": o.get("ratio"), "new_ratio": n.get("ratio"), "ratio_change": rc,
                     "old_met": o.get("met"), "new_met": n.get("met"), "verdict": verdict})
    return {"rows": rows, "only_old": sorted(set(old) - set(new)), "only_new": sorted(set(new) - set(old)),
            "regressed": [r["key"] for r in rows if r["verdict"] == "regressed"],
            "lost_targets": [r["key"] for r in rows if r["old_met"] is True and r["new_met"] is False]}


def _num(x, pct: bool = False) -> str:
    if x is None:
        return "-"
    if pct:
        return f"{100.0 * x:+.0f} %"
    return f"{x:.3g}" if abs(x) < 10 else f"{x:.0f}"


def print_comparison(res: dict, out=None) -> None:
    """The rows as a table (key, values, ratios, targets, verdict), then the summary."""
    out = sys.stdout if out is None else out
    print(f"{'figure':44s} {'old':>8s} {'new':>8s} {'value':>7s}  {'ratio old -> new':>18s} {'change':>7s}  "
          f"{'target':11s} verdict", file=out)
    met = {True: "met", False: "missed", None: "-"}
    for r in res["rows"]:
        ratios = f"{_num(r['old_ratio'])} -> {_num(r['new_ratio'])}"
        targets = f"{met[r['old_met']]} -> {met[r['new_met']]}" if r["old_met"] is not None or \
            r["new_met"] is not None else ""
        print(f"{r['key'][:44]:44s} {_num(r['old']):>8s} {_num(r['new']):>8s} {_num(r['value_change'], True):>7s}  "
              f"{ratios:>18s} {_num(r['ratio_change'], True):>7s}  {targets:11s} {r['verdict']}", file=out)
    for label, keys in (("only in the old run", res["only_old"]), ("only in the new run", res["only_new"])):
        if keys:
            print(f"{label}: {', '.join(keys)}", file=out)
    print(f"regressed (value and ratio worse by more than the tolerance): {', '.join(res['regressed']) or 'none'}", file=out)
    print(f"targets met before and missed now: {', '.join(res['lost_targets']) or 'none'}", file=out)


def run_compare(old_path: str, new_path: str, tolerance: float = DEFAULT_TOLERANCE, out=None) -> int:
    """The CLI's ``--compare``: exit status as the module docstring says."""
    try:
        res = compare(load(old_path), load(new_path), tolerance)
    except BenchFileError as exc:
        print(f"cdpr bench --compare: {exc}", file=sys.stderr)
        return 2
    print_comparison(res, out)
    return 1 if res["regressed"] or res["lost_targets"] else 0
