"""results.json schema, aggregation, the paper-format table and the plots."""

import json

import numpy as np
import pytest

from colaflow.eval.plots import plot_actions, plot_report, plot_smoothness_hist
from colaflow.eval.records import EpisodeRecord, EvalResult
from colaflow.eval.results import SCHEMA_VERSION, build_results, load_actions, load_results, write_results
from colaflow.eval.tables import group_stats, paper_table, summary_line, summary_table


def _record(seed, success, steps, score):
    t = np.linspace(0, 1, steps)
    actions = np.stack([np.sin(3 * t), np.cos(2 * t)], axis=1).astype(np.float32)
    s = (
        None
        if score is None
        else {"smoothness": score, "s_jerk": 0.0, "s_freq": score / 0.75, "jerk_phys": 2.0}
    )
    return EpisodeRecord(
        seed=seed,
        success=success,
        steps=steps,
        actions=actions,
        chunk_latency_ms=[1.0, 2.0],
        smoothness=s,
        success_steps=[steps] if success else [],
    )


def _result():
    eps = [_record(0, True, 30, 0.1), _record(1, False, 50, 0.3), _record(2, True, 3, None)]
    lat = {"median_ms": 7.5, "p95_ms": 9.0, "mean_ms": 7.7, "n_calls": 50, "warmup": 10, "threads": 1}
    settings = {"threads": 1, "control_dt": 0.0125, "action_low": [-1, -1], "action_high": [1, 1]}
    return EvalResult(
        episodes=eps, latency=lat, pcd_latency=None, rollout_latency=None, eval_s=12.0, settings=settings
    )


def test_aggregated_figures_and_results_roundtrip(tmp_path):
    res = _result()
    agg = res.aggregated()
    assert agg["success_rate"] == pytest.approx(2 / 3) and agg["pc_success"] == pytest.approx(200 / 3)
    # the 3-step episode has no score; mean and max over the scored ones
    assert agg["smoothness_mean"] == pytest.approx(0.2) and agg["smoothness_max"] == pytest.approx(0.3)
    assert (
        agg["latency_ms_median"] == 7.5
        and agg["latency_ms_p95"] == 9.0
        and agg["pcd_latency_ms_median"] is None
    )
    assert agg["steps_mean"] == pytest.approx(83 / 3)

    doc = build_results(res,
        method="colaflow", task="metaworld/reach-v3", seed=0, checkpoint="ckpt", config={"a": 1}
    )
    path = write_results(tmp_path, doc, res)
    raw = json.loads(path.read_text())  # strict JSON (no NaN)
    assert raw["schema_version"] == SCHEMA_VERSION and raw["n_episodes"] == 3
    assert [e["seed"] for e in raw["per_episode"]] == [0, 1, 2]
    assert raw["per_episode"][2]["smoothness"] is None
    assert set(raw["per_episode"][0]) >= {"seed", "success", "steps", "smoothness"}
    assert load_results(tmp_path) == raw  # a folder holding results.json is accepted
    acts = load_actions(tmp_path)
    np.testing.assert_array_equal(acts[1], res.episodes[1].actions)
    line = summary_line(raw)
    assert "66.7%" in line and "7.50 ms" in line and "0.2000" in line
    assert "n/a" in summary_table(raw)  # no point-cloud figure for this run


def test_bad_results_files_raise_clear_errors(tmp_path):
    res = _result()
    doc = build_results(res, method="m", task="metaworld/reach-v3", seed=0, checkpoint=None)
    path = write_results(tmp_path, doc)
    old = dict(doc, schema_version=0)
    path.write_text(json.dumps(old))
    with pytest.raises(ValueError, match="schema_version 0, this colaflow reads version 1"):
        load_results(path)
    bad = dict(doc)
    del bad["aggregated"]["latency_ms_p95"]
    path.write_text(json.dumps(bad))
    with pytest.raises(ValueError, match=r"aggregated\.latency_ms_p95"):
        load_results(path)
    path.write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        load_results(path)
    with pytest.raises(FileNotFoundError, match="no results file"):
        load_results(tmp_path / "missing")


def _doc(method, task, seed, success, latency, smooth):
    return {
        "schema_version": 1,
        "method": method,
        "task": task,
        "seed": seed,
        "checkpoint": None,
        "n_episodes": 50,
        "aggregated": {
            "pc_success": success,
            "latency_ms_median": latency,
            "smoothness_mean": smooth,
            "pcd_latency_ms_median": None,
        },
        "per_episode": [],
        "config": {},
    }


def _docs():
    return [
        _doc("dp3", "adroit/door", 0, 40.0, 50.0, 0.2),
        _doc("dp3", "adroit/door", 1, 60.0, 60.0, 0.2),
        _doc("dp3", "metaworld/reach-v3", 0, 80.0, 50.0, 0.1),
        _doc("dp3", "metaworld/reach-v3", 1, 100.0, 60.0, 0.1),
        _doc("colaflow", "adroit/door", 0, 70.0, 7.0, 0.05),
        _doc("colaflow", "metaworld/reach-v3", 0, 90.0, 8.0, 0.03),
    ]


def test_paper_table_averages_benchmarks_per_seed_and_compares_with_dp3():
    rows = {line.split(" | ")[0].strip("| "): line for line in paper_table(_docs()).splitlines()}
    header = rows["Method"]
    assert "Success in Adroit (%)" in header and header.index("Adroit") < header.index("MetaWorld")
    dp3 = [c.strip() for c in rows["dp3"].strip("|").split("|")]
    # seed 0: (40 + 80) / 2 = 60, seed 1: (60 + 100) / 2 = 80 -> 70 ± 10
    assert dp3[1:7] == ["50.0 ± 10.0", "90.0 ± 10.0", "70.0 ± 10.0", "+0.0", "55.0", "+0.0"]
    ours = [c.strip() for c in rows["colaflow"].strip("|").split("|")]
    assert ours[1:7] == ["70.0", "90.0", "80.0", "+10.0", "7.5", "-47.5"]
    assert ours[-1] == "1" and dp3[-1] == "2"  # training seeds
    no_base = paper_table(_docs()[4:])
    assert "| — |" in no_base  # Δ columns without dp3


def test_group_stats_and_duplicates():
    stats = group_stats(_docs())
    assert stats[("dp3", "adroit/door")]["pc_success"] == (50.0, 10.0)
    assert stats[("colaflow", "adroit/door")]["latency_ms_median"] == (7.0, 0.0)
    with pytest.raises(ValueError, match="two results files for method='dp3'"):
        group_stats(_docs() + [_docs()[0]])


def test_plots_are_written(tmp_path):
    a = np.linspace(-0.5, 0.5, 40)[:, None].repeat(5, axis=1)
    p = plot_actions(
        {"a": a, "b": -a}, tmp_path / "act.png", low=-np.ones(5), high=np.ones(5), dt=0.01, title="t"
    )
    assert p.stat().st_size > 5000
    with pytest.raises(ValueError, match="differ in action dims"):
        plot_actions({"a": a, "b": a[:, :2]}, tmp_path / "x.png", low=-1, high=1, dt=0.01)
    assert plot_smoothness_hist([0.1, 0.2, None, 0.15], tmp_path / "h.png").exists()
    with pytest.raises(ValueError, match="no smoothness scores"):
        plot_smoothness_hist([None], tmp_path / "h2.png")
    assert plot_report(group_stats(_docs()), tmp_path / "r.png").stat().st_size > 5000
