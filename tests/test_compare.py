"""Paired comparison of stored missions along one axis (``momp results DB --compare AXIS``)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from momp_opt.cli import main
from momp_opt.study import (
    CompareError,
    ResultStore,
    clopper_pearson_lower,
    compare_missions,
    format_comparison,
    wilson_interval,
)
from momp_opt.study.compare import pairing_key


def _row(env, solver, seed, success, declared=None, vary="", strategy="adaptive", radius=300.0, t=200.0):
    """A stored mission row of environment ``env`` (None: a plain scenario), ``declared`` defaulting to ``success``."""
    declared = success if declared is None else declared
    scen = "paper_sim" if env is None else f"paper_sim-env{env:03d}"
    cell = "|".join([scen, solver, "N1", "ekf", *([vary] if vary else [])])
    return {"cell": cell, "config_hash": cell, "environment": env, "strategy": strategy, "seed": seed,
            "solver": solver, "horizon": 1, "estimator": "ekf", "status": "declared" if declared else "timeout",
            "success": success, "declared": declared, "declared_success": declared and success,
            "end_time": t if not declared else 100.0 + seed, "certified_radius": radius + seed,
            "final_distance": 10.0 * seed + (env or 0), "final_error": 3.0 + seed % 4, "final_nees": 0.5 * seed,
            "fallback_steps": seed % 3 if solver != "grid" else 0}


def _family(rng, n_env=3, n_seed=15):
    rows = []
    for env in range(n_env):
        for seed in range(n_seed):
            rows.append(_row(env, "grid", seed, bool(rng.random() < 0.3), declared=bool(rng.random() < 0.4)))
            rows.append(_row(env, "long-horizon", seed, bool(rng.random() < 0.5)))
    return rows


def test_pooled_counts_and_tests_match_an_independent_computation():
    rows = _family(np.random.default_rng(3))
    doc = compare_missions(rows, "solver")
    assert doc["reference"] == "grid"
    ref, other = doc["strategies"]["adaptive"]["levels"]
    for entry, solver in ((ref, "grid"), (other, "long-horizon")):
        mine = [r for r in rows if r["solver"] == solver]
        k = sum(r["success"] for r in mine)
        assert entry["missions"] == len(mine) == 45 and entry["success"] == k
        assert entry["success_ci95"] == list(wilson_interval(k, len(mine)))
        declared = [r for r in mine if r["declared"]]
        right = sum(r["success"] for r in declared)
        assert entry["declared"] == len(declared)
        assert entry["declared_precision_lower95"] == pytest.approx(clopper_pearson_lower(right, len(declared)))
        timeouts = [r["certified_radius"] for r in mine if r["status"] == "timeout"]
        assert entry["median_radius_timeouts_m"] == pytest.approx(np.median(timeouts))
        for key in ("final_distance", "final_error", "final_nees"):
            assert entry[f"median_{key}" + ("" if key == "final_nees" else "_m")] == pytest.approx(
                np.median([r[key] for r in mine]))
        assert entry["fallback_steps"] == sum(r["fallback_steps"] for r in mine)
    # McNemar on the 45 pairs, recomputed here from the discordant pairs with scipy's binomial test
    by = {(r["environment"], r["seed"], r["solver"]): r["success"] for r in rows}
    won = sum(by[(e, s, "long-horizon")] and not by[(e, s, "grid")] for e in range(3) for s in range(15))
    lost = sum(by[(e, s, "grid")] and not by[(e, s, "long-horizon")] for e in range(3) for s in range(15))
    t = other["vs_reference"]
    assert (t["only_first"], t["only_second"]) == (won, lost) and other["pairs"] == 45
    assert t["p_value"] == pytest.approx(stats.binomtest(won, won + lost, 0.5).pvalue)
    assert other["p_holm"] == pytest.approx(t["p_value"])  # one level tested: Holm changes nothing
    envs = doc["strategies"]["adaptive"]["environments"]
    assert sorted(envs) == ["env000", "env001", "env002"]
    assert sum(envs[e]["grid"][0] for e in envs) == ref["success"]


def test_only_missions_that_differ_in_the_axis_alone_are_paired():
    rows = [_row(0, "grid", 0, True), _row(0, "sqp", 0, False),
            _row(0, "grid", 1, False, vary="uav.q_a=0.1"), _row(0, "sqp", 1, True, vary="uav.q_a=0.2"),
            _row(1, "sqp", 0, True)]  # no grid mission in environment 1
    doc = compare_missions(rows, "solver")
    ref, sqp = doc["strategies"]["adaptive"]["levels"]
    assert sqp["missions"] == 3 and sqp["pairs"] == 1  # only (env 0, seed 0, no field varied)
    assert (sqp["vs_reference"]["only_first"], sqp["vs_reference"]["only_second"]) == (0, 1)
    assert pairing_key(rows[0], "solver") == pairing_key(rows[1], "solver")
    assert pairing_key(rows[2], "solver") != pairing_key(rows[3], "solver")
    assert pairing_key(rows[0], "solver") != pairing_key(rows[4], "solver")


def test_holm_over_several_levels_and_strategies_kept_apart():
    rng = np.random.default_rng(0)
    rows = []
    for seed in range(40):
        for solver, p in (("grid", 0.2), ("sqp", 0.8), ("ipopt", 0.25)):
            for strategy in ("naive", "adaptive"):
                rows.append(_row(None, solver, seed, bool(rng.random() < p), strategy=strategy))
    doc = compare_missions(rows, "solver", reference="grid")
    assert list(doc["strategies"]) == ["naive", "adaptive"]
    for part in doc["strategies"].values():
        levels = part["levels"]
        assert [e["level"] for e in levels] == ["grid", "sqp", "ipopt"]
        assert all(e["missions"] == 40 for e in levels)
        p = sorted(e["vs_reference"]["p_value"] for e in levels[1:])
        holm = sorted(e["p_holm"] for e in levels[1:])
        assert holm[0] == pytest.approx(min(1.0, 2 * p[0]))
        assert holm[1] == pytest.approx(max(holm[0], p[1]))
        assert list(part["environments"]) == ["-"]
    text = format_comparison(doc)
    assert "Adaptive MOMP" in text and "ipopt" in text and "per environment" not in text


def test_a_bad_axis_or_reference_is_an_error_naming_it():
    rows = [_row(0, "grid", 0, True), _row(0, "sqp", 0, False)]
    with pytest.raises(CompareError, match="'strategy'"):
        compare_missions(rows, "strategy")
    with pytest.raises(CompareError, match="'ipopt'.*stored: grid, sqp"):
        compare_missions(rows, "solver", reference="ipopt")
    with pytest.raises(CompareError, match="one horizon only \\(N1\\), so there is nothing to compare"):
        compare_missions(rows, "horizon")


def test_horizon_reference_in_either_spelling_and_strategies_in_table_ii_order():
    rows = [{**_row(None, "sqp", s, s % 2 == 0, strategy=st), "horizon": h,
             "cell": f"paper_sim|sqp|N{h}|ekf"} for h in (1, 3) for st in ("adaptive", "naive") for s in range(6)]
    for ref in ("3", "N3"):
        doc = compare_missions(rows, "horizon", reference=ref)
        assert doc["reference"] == "N3"
        assert [e["level"] for e in doc["strategies"]["adaptive"]["levels"]] == ["N3", "N1"]
        assert doc["strategies"]["adaptive"]["levels"][1]["pairs"] == 6
    assert list(doc["strategies"]) == ["naive", "adaptive"]


def test_cli_compares_a_stored_family_and_rejects_bad_options(tmp_path, capsys):
    rows = _family(np.random.default_rng(1), n_env=2, n_seed=5)
    db = tmp_path / "family.sqlite"
    with ResultStore(db) as store:
        for i, r in enumerate(rows):
            store.add_cell(r["config_hash"], sweep="s", label=r["cell"], solver=r["solver"], horizon=1,
                           estimator="ekf", scenario=r["cell"].split("|")[0], environment=r["environment"],
                           raw_config={})
            store.add_mission(f"k{i}", {**r, "sweep": "s", "scenario": r["cell"].split("|")[0]})
    assert main(["results", str(db), "--compare", "solver"]) == 0
    out = capsys.readouterr().out
    assert "solver compared with 'grid'" in out and "env001" in out
    lines = out.splitlines()
    assert lines[3].startswith("grid ") and lines[3].rstrip().endswith("-")  # the reference: no test
    assert lines[4].startswith("long-horizon ") and "(II) +" in lines[4]
    assert main(["results", str(db), "--compare", "planner"]) == 2
    assert "--compare 'planner'" in capsys.readouterr().err
    assert main(["results", str(db), "--compare", "solver", "--reference", "sqp"]) == 2
    assert "--reference 'sqp'" in capsys.readouterr().err
    assert main(["results", str(db), "--reference", "grid"]) == 2
    assert "--reference needs --compare" in capsys.readouterr().err
    assert main(["results", str(db), "--compare", "estimator"]) == 2  # one estimator stored
    assert "one estimator only (ekf)" in capsys.readouterr().err


def test_the_report_of_a_store_with_two_solvers_has_the_paired_comparison(tmp_path):
    from momp_opt.report import comparison_tables

    class Cell:  # the part of a ResultsCell comparison_tables reads
        def __init__(self, runs):
            self.runs, self.label = runs, runs[0]["cell"]

    rows = _family(np.random.default_rng(2), n_env=2, n_seed=5)
    intro, html_table = comparison_tables([Cell([r for r in rows if r["solver"] == s])
                                           for s in ("grid", "long-horizon")])  # one axis varies: one table
    assert "<strong>solver</strong>" in intro and "grid" in intro
    doc = compare_missions(rows, "solver")
    lh = doc["strategies"]["adaptive"]["levels"][1]
    assert 'id="compare-solver"' in html_table
    assert f"+{lh['vs_reference']['only_first']}/-{lh['vs_reference']['only_second']}" in html_table
    assert comparison_tables([Cell([r for r in rows if r["solver"] == "grid"])]) == []  # one solver: no table


def test_rows_read_back_from_runs_csv_compare_like_stored_ones():
    # runs.csv gives numbers back as float and a missing value as an empty field; a plain `momp mc`
    # directory has no sweep cell label, so its missions pair by scenario, environment and the other axes
    rows = _family(np.random.default_rng(4), n_env=2, n_seed=4)
    csv_rows = [{**r, "horizon": float(r["horizon"]), "seed": float(r["seed"]), "cell": "",
                 "environment": float(r["environment"]),
                 "scenario": r["cell"].split("|")[0],
                 "certified_radius": "" if r["seed"] == 0 else r["certified_radius"]} for r in rows]
    a, b = compare_missions(rows, "solver"), compare_missions(csv_rows, "solver")
    for ea, eb in zip(a["strategies"]["adaptive"]["levels"], b["strategies"]["adaptive"]["levels"], strict=True):
        assert eb["pairs"] == ea["pairs"] == 8 and eb["success"] == ea["success"]
        assert eb.get("vs_reference") == ea.get("vs_reference")
        mine = [r for r in rows if r["solver"] == ea["level"] and r["status"] == "timeout" and r["seed"] != 0]
        assert eb["median_radius_timeouts_m"] == pytest.approx(np.median([r["certified_radius"] for r in mine]))
    assert b["strategies"]["adaptive"]["environments"] == a["strategies"]["adaptive"]["environments"]
    plain = compare_missions([{**r, "environment": ""} for r in csv_rows if r["environment"] == 0.0], "solver")
    assert list(plain["strategies"]["adaptive"]["environments"]) == ["-"]  # a plain scenario's runs.csv


def test_cells_of_one_level_that_would_share_reference_missions_are_levels_of_their_own():
    # a study's directories: no cell label, several gsf variants on the same seeds as the one ekf cell;
    # pooling the variants would pair each ekf mission three times
    rows = []
    for seed in range(12):
        rows.append({**_row(None, "grid", seed, seed % 3 == 0), "estimator": "ekf", "cell": "", "config_hash": "e",
                     "cell_name": "ekf"})
        for variant in ("gsf-243", "gsf-27"):
            rows.append({**_row(None, "grid", seed, seed % 2 == 0), "estimator": "gsf", "cell": "",
                         "config_hash": variant, "cell_name": variant})
    doc = compare_missions(rows, "estimator")
    levels = doc["strategies"]["adaptive"]["levels"]
    assert [e["level"] for e in levels] == ["ekf", "gsf (gsf-243)", "gsf (gsf-27)"]
    assert [e["pairs"] for e in levels] == [12, 12, 12] and [e["missions"] for e in levels] == [12, 12, 12]
    won = sum(s % 2 == 0 and s % 3 != 0 for s in range(12))
    lost = sum(s % 3 == 0 and s % 2 != 0 for s in range(12))
    assert (levels[1]["vs_reference"]["only_first"], levels[1]["vs_reference"]["only_second"]) == (won, lost)
    two_cells = [r for r in rows if r["config_hash"] != "gsf-27"]  # one cell per level: plain names
    assert [e["level"] for e in compare_missions(two_cells, "estimator")["strategies"]["adaptive"]["levels"]] == [
        "ekf", "gsf"]
