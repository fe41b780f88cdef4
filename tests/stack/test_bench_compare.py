"""``cdpr bench --compare OLD NEW``: verdicts from value and ratio together, targets lost, bad files."""

from __future__ import annotations

import json

import pytest

from stack.bench import compare as cmp
from stack.bench import run as bench_run
from stack.bench.figures import figure


def _write(path, figures):
    path.write_text(json.dumps({"meta": {}, "figures": figures, "errors": {}}))
    return path


def _runs(tmp_path):
    old = [
        figure("lat", "latency", 100.0, "us", "slow path", 200.0, "<= 150"),
        figure("rtf", "real-time factor", 50.0, "x", "numpy plant", 5.0, ">= 30"),
        figure("host", "a figure on a slower host", 100.0, "us", "same-run baseline", 200.0),
        figure("lost", "a target lost", 90.0, "us", "b", 180.0, "<= 100"),
        figure("gain", "faster", 100.0, "us", "b", 100.0),
        figure("base", "its baseline got faster", 100.0, "us", "b", 200.0),
        figure("info", "no baseline", 3.0, "copies", "none", None),
        figure("gone", "only old", 1.0, "us", "b", 2.0),
    ]
    new = [
        figure("lat", "latency", 150.0, "us", "slow path", 200.0, "<= 150"),       # value +50 %, ratio -33 %
        figure("rtf", "real-time factor", 40.0, "x", "numpy plant", 5.0, ">= 30"),  # larger is better: -20 %
        figure("host", "a figure on a slower host", 130.0, "us", "same-run baseline", 260.0),  # both +30 %
        figure("lost", "a target lost", 105.0, "us", "b", 200.0, "<= 100"),           # +17 %, ratio -2 %
        figure("gain", "faster", 50.0, "us", "b", 100.0),
        figure("base", "its baseline got faster", 100.0, "us", "b", 100.0),      # ratio -50 %, value same
        figure("info", "no baseline", 1.0, "copies", "none", None),
        figure("fresh", "only new", 1.0, "us", "b", 2.0),
    ]
    return _write(tmp_path / "old.json", old), _write(tmp_path / "new.json", new)


def test_verdicts_need_value_and_ratio_to_move_together(tmp_path):
    old, new = _runs(tmp_path)
    res = cmp.compare(cmp.load(old), cmp.load(new))
    verdict = {r["key"]: r["verdict"] for r in res["rows"]}
    assert verdict == {"lat": "regressed", "rtf": "regressed", "host": "same", "lost": "same",
                       "gain": "improved", "base": "same", "info": ""}
    assert res["regressed"] == ["lat", "rtf"]
    assert res["lost_targets"] == ["lost"]          # met -> missed, whatever the verdict
    assert res["only_old"] == ["gone"] and res["only_new"] == ["fresh"]
    row = next(r for r in res["rows"] if r["key"] == "lat")
    assert abs(row["value_change"] - 0.5) < 1e-12 and abs(row["ratio_change"] + 1 / 3) < 1e-12
    # a wider tolerance takes the 20 % drop of the real-time factor for noise
    loose = cmp.compare(cmp.load(old), cmp.load(new), tolerance=0.25)
    assert loose["regressed"] == ["lat"]


def test_cli_exit_status_and_table(tmp_path, capsys):
    old, new = _runs(tmp_path)
    assert bench_run.main(["--compare", str(old), str(new)]) == 1
    out = capsys.readouterr().out
    assert "regressed (value and ratio worse by more than the tolerance): lat, rtf" in out
    assert "targets met before and missed now: lost" in out and "only in the new run: fresh" in out
    assert bench_run.main(["--compare", str(old), str(old)]) == 0        # a run against itself
    assert "regressed (value and ratio worse by more than the tolerance): none" in capsys.readouterr().out


def test_bad_files_and_options_are_refused_with_the_file_named(tmp_path, capsys):
    old, _ = _runs(tmp_path)
    broken = tmp_path / "broken.json"
    broken.write_text("{not json")
    assert bench_run.main(["--compare", str(old), str(broken)]) == 2
    assert "broken.json: not a readable JSON file" in capsys.readouterr().err
    nofig = _write(tmp_path / "nofig.json", None)
    assert bench_run.main(["--compare", str(nofig), str(old)]) == 2
    assert "nofig.json: no 'figures' list" in capsys.readouterr().err
    nokey = tmp_path / "nokey.json"
    nokey.write_text(json.dumps({"figures": [{"value": 1}]}))
    assert bench_run.main(["--compare", str(old), str(nokey)]) == 2
    assert "nokey.json: figures[0] has no 'key'" in capsys.readouterr().err
    assert bench_run.main(["--compare", str(old), str(tmp_path / "missing.json")]) == 2
    assert bench_run.main(["--compare", str(old), str(old), "--tolerance", "1.5"]) == 2
    assert bench_run.main(["--tolerance", "0.2", "--quick"]) == 2
    assert "--tolerance applies to --compare only" in capsys.readouterr().err


def test_sides_of_several_runs_compare_their_ranges(tmp_path):
    def run(v, b):
        return {"lat": figure("lat", "latency", v, "us", "slow path", b)}

    old = [run(100.0, 200.0), run(140.0, 240.0)]            # ratios 2.0 and 1.71
    # 150 us against 100-140 us: within 15 % of the old runs' worst value, so not a regression
    assert cmp.compare(old, [run(150.0, 200.0)])["regressed"] == []
    # every new value and ratio worse than every old one by more than 15 %
    res = cmp.compare(old, [run(170.0, 200.0), run(180.0, 210.0)])
    assert res["regressed"] == ["lat"]
    row = res["rows"][0]
    assert row["old"] == 120.0 and row["new"] == 175.0          # the sides' medians
    # one new run inside the old range: same, even though the other is far worse
    assert cmp.compare(old, [run(120.0, 220.0), run(400.0, 200.0)])["rows"][0]["verdict"] == "same"
    assert cmp.compare(old, [run(60.0, 200.0)])["rows"][0]["verdict"] == "improved"


def test_cli_takes_comma_separated_runs(tmp_path, capsys):
    old, new = _runs(tmp_path)
    assert bench_run.main(["--compare", f"{old},{old}", str(new)]) == 1
    assert "regressed (value and ratio worse by more than the tolerance): lat, rtf" in capsys.readouterr().out
    assert bench_run.main(["--compare", f"{old},{new}", str(new)]) == 0      # new is inside the range


def test_direction_from_the_target_and_runs_without_the_value(tmp_path):
    def one(key, name, v, b, target=None):
        return {key: figure(key, name, v, "x", "baseline", b, target)}

    # a real-time factor falling to its baseline (ratio 1): the target says larger is better
    res = cmp.compare(one("rtf", "real-time factor", 50.0, 5.0, ">= 30"), one("rtf", "real-time factor", 5.0, 5.0, ">= 30"))
    assert res["regressed"] == ["rtf"] and res["lost_targets"] == ["rtf"]
    # a run of the new side without the value: the other runs decide
    old = [one("lat", "latency", 100.0, 200.0)]
    new = [one("lat", "latency", 300.0, 200.0), one("lat", "latency", float("nan"), 200.0)]
    assert cmp.compare(old, new)["regressed"] == ["lat"]


def test_tolerance_is_one_factor_both_ways():
    def lat(v):
        return {"lat": figure("lat", "latency", v, "us", "b", 200.0)}

    assert cmp.compare(lat(100.0), lat(116.0))["regressed"] == ["lat"]     # value x 1.16, ratio / 1.16
    assert cmp.compare(lat(100.0), lat(114.0))["regressed"] == []
    assert cmp.compare(lat(116.0), lat(100.0))["rows"][0]["verdict"] == "improved"


def test_a_lost_target_alone_fails_the_comparison(tmp_path, capsys):
    old = _write(tmp_path / "a.json", [figure("lost", "a target lost", 99.0, "us", "b", 198.0, "<= 100")])
    new = _write(tmp_path / "b.json", [figure("lost", "a target lost", 101.0, "us", "b", 202.0, "<= 100")])
    assert bench_run.main(["--compare", str(old), str(new)]) == 1
    out = capsys.readouterr().out
    assert "regressed (value and ratio worse by more than the tolerance): none" in out
    assert "targets met before and missed now: lost" in out


def test_empty_sides_and_run_options_are_refused(tmp_path, capsys):
    old, new = _runs(tmp_path)
    assert bench_run.main(["--compare", ",", str(new)]) == 2
    assert "each side needs at least one --json file" in capsys.readouterr().err
    assert bench_run.main(["--compare", str(old), str(new), "--quick"]) == 2
    assert "--quick do not apply" in capsys.readouterr().err
    assert bench_run.main(["--compare", str(old), str(tmp_path / "missing.json")]) == 2
    assert "missing.json: not a readable JSON file" in capsys.readouterr().err
    with pytest.raises(ValueError):
        cmp.compare([], cmp.load(new))

