"""``cdpr bench --compare OLD.json NEW.json``: two benchmark runs side by side, figure by figure.

This machine's speed moves by tens of percent between runs, and a figure's value moves with it; its
baseline, measured in the same run, moves too. So a figure has *regressed* only when both its value got
worse and its ratio to its baseline (:mod:`stack.bench.figures`; above 1 is better than the baseline) fell,
each by more than ``tolerance`` (default 15 %: worse means beyond a factor 1.15 either way, a time
above 1.15 x, a ratio or a real-time factor below 1 / 1.15 x): a slower host moves the value alone, a baseline that
itself changed (the real-time figures' baselines are the unprivileged ones) the ratio alone. It has
*improved* when both moved the other way by more. Whether smaller or larger is better comes from the
figure's target (``>=``: larger), else from how its ratio was formed. Figures without a ratio get no
verdict. A target met in every OLD run and missed in every NEW run is listed apart, whatever the verdict
(a run without the figure does not count).

Runs of the same code on this host differ by more than that in several figures (p99s, loop lateness,
the figures whose baseline runs at another moment, and the host itself drifts within an hour): one run
against another flagged 6-15 figures at 15 % and still 3-7 at 50 %; two runs against one, 3-7 at 15 %
and 2-3 at 50 % (three runs of one day and two of the day before).
So each side may be several runs (``OLD1.json,OLD2.json``): a figure then has regressed only when the new
runs' values and ratios are all worse than all the old runs' by more than the tolerance. A flagged figure
is a reason to run both sides again, not yet a verdict.

The exit status is 1 when a figure regressed or a met target is now missed, 0 otherwise, 2 when a side
names no file or a file cannot be read: a change can be checked with runs before and after.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

__all__ = ["BenchFileError", "DEFAULT_TOLERANCE", "compare", "load", "print_comparison", "run_compare"]

DEFAULT_TOLERANCE = 0.15
"""Relative change of a figure's value and of its ratio taken for a real change (see the module
docstring for how much runs of the same code differ here)."""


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


def _better_is_smaller(figs: list[dict]) -> bool | None:
    """Whether smaller is better, from the figures of one key: a target's operator if any has one (``<=``,
    ``<``: smaller), else the first whose ratio tells ``baseline / value`` from ``value / baseline``."""
    for f in figs:
        op = str(f.get("target") or "").split()[:1]
        if op:
            return op[0] in ("<=", "<")
    for f in figs:
        v, b, r = f.get("value"), f.get("baseline_value"), f.get("ratio")
        if all(isinstance(x, (int, float)) and math.isfinite(x) and x for x in (v, b, r)) and b != v:
            return abs(r - b / v) <= abs(r - v / b)
    return None


def _side(runs: list[dict[str, dict]], key: str) -> list[dict]:
    return [r[key] for r in runs if key in r]


def _nums(figs: list[dict], field: str) -> list[float]:
    return [f[field] for f in figs if isinstance(f.get(field), (int, float)) and math.isfinite(f[field])]


def _median(xs: list[float]) -> float | None:
    if not xs:
        return None
    ys = sorted(xs)
    m = len(ys) // 2
    return ys[m] if len(ys) % 2 else 0.5 * (ys[m - 1] + ys[m])


def _apart(old: list[float], new: list[float], tolerance: float, larger_worse: bool) -> bool:
    """Every new value worse than every old one by more than the factor ``1 + tolerance``."""
    if not old or not new:
        return False
    if larger_worse:
        return min(new) > max(old) * (1.0 + tolerance)
    return max(new) < min(old) / (1.0 + tolerance)


def _met(figs: list[dict]) -> bool | None:
    """True when met in every run (that has the figure), False when missed in every one, else None."""
    flags = [f.get("met") for f in figs]
    if flags and all(x is True for x in flags):
        return True
    if flags and all(x is False for x in flags):
        return False
    return None


def compare(old, new, tolerance: float = DEFAULT_TOLERANCE) -> dict:
    """Rows for the keys of both sides, with a verdict each, and the keys of one side only.

    ``old`` and ``new`` are each one run (figures by key, as :func:`load` returns) or a list of runs of
    the same code. A figure *regressed* when every new value is worse than every old one and every new
    ratio lower than every old one, each by more than ``tolerance``; *improved* the other way round; else
    *same*. With one run a side, that is the change of the value and of the ratio.

    Returns ``{"rows": [...], "only_old": [...], "only_new": [...], "regressed": [...], "lost_targets": [...]}``;
    a row is ``{"key", "name", "unit", "old", "new", "value_change", "old_ratio", "new_ratio", "ratio_change",
    "old_met", "new_met", "verdict"}`` (values and ratios: the medians of the side's runs; ``*_met``: see
    :func:`_met`) with verdict ``"regressed"``, ``"improved"``, ``"same"`` or ``""`` (no ratio or no
    direction).

    Raises
    ------
    ValueError
        A side has no run, or ``tolerance`` is not in [0, 1).
    """
    olds = [old] if isinstance(old, dict) else list(old)
    news = [new] if isinstance(new, dict) else list(new)
    if not olds or not news:
        raise ValueError("each side needs at least one run")
    if not 0.0 <= tolerance < 1.0:
        raise ValueError(f"tolerance must be in [0, 1), got {tolerance}")
    keys_old = {k for r in olds for k in r}
    keys_new = list(dict.fromkeys(k for r in news for k in r))
    rows = []
    for key in [k for k in keys_new if k in keys_old]:
        o, n = _side(olds, key), _side(news, key)
        ov, nv, orat, nrat = _nums(o, "value"), _nums(n, "value"), _nums(o, "ratio"), _nums(n, "ratio")
        smaller = _better_is_smaller(o + n)
        verdict = ""
        if ov and nv and orat and nrat and smaller is not None:
            if _apart(ov, nv, tolerance, larger_worse=smaller) and _apart(orat, nrat, tolerance, False):
                verdict = "regressed"
            elif _apart(ov, nv, tolerance, larger_worse=not smaller) and _apart(orat, nrat, tolerance, True):
                verdict = "improved"
            else:
                verdict = "same"

        mo, mn, ro, rn = _median(ov), _median(nv), _median(orat), _median(nrat)
        rows.append({"key": key, "name": n[-1].get("name", key), "unit": n[-1].get("unit", ""), "old": mo,
                     "new": mn, "value_change": _change(mo, mn), "old_ratio": ro, "new_ratio": rn,
                     "ratio_change": _change(ro, rn), "old_met": _met(o), "new_met": _met(n), "verdict": verdict})
    return {"rows": rows, "only_old": sorted(keys_old - set(keys_new)),
            "only_new": sorted(set(keys_new) - keys_old),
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
    print("regressed (value and ratio worse by more than the tolerance): "
          f"{', '.join(res['regressed']) or 'none'}", file=out)
    print(f"targets met before and missed now: {', '.join(res['lost_targets']) or 'none'}", file=out)


def run_compare(old_paths: str, new_paths: str, tolerance: float = DEFAULT_TOLERANCE, out=None) -> int:
    """The CLI's ``--compare``: each side one file or several, comma-separated; exit status as the module
    docstring says."""
    olds, news = [p for p in old_paths.split(",") if p], [p for p in new_paths.split(",") if p]
    if not olds or not news:
        print("cdpr bench --compare: each side needs at least one --json file", file=sys.stderr)
        return 2
    try:
        res = compare([load(p) for p in olds], [load(p) for p in news], tolerance)
    except BenchFileError as exc:
        print(f"cdpr bench --compare: {exc}", file=sys.stderr)
        return 2
    print_comparison(res, out)
    return 1 if res["regressed"] or res["lost_targets"] else 0
