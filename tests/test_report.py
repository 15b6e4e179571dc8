"""Result records (benchmarks/results/) -> docs/results.md and the README's table; a finished sweep -> records."""

import json
from pathlib import Path

import pytest
from conftest import load_script
from omegaconf import OmegaConf

from colaflow.eval.results import REQUIRED_AGGREGATED, SCHEMA_VERSION

ROOT = Path(__file__).resolve().parents[1]
report = load_script("recipes/report.py")


def test_committed_results_doc_and_readme_table_are_what_the_records_render():
    stale = report.render_docs(check=True)
    assert stale == [], (f"{', '.join(p.name for p in stale)} differ from what benchmarks/results/ renders; "
                         "run python recipes/report.py --render")


def test_transcribed_means_agree_with_the_per_run_records_they_summarise():
    records = report.load_records()
    assert len(records) > 400 and {r["kind"] for r in records} == {"run", "aggregate"}
    assert report.transcription_mismatches(records) == []
    assert all(r["source"] and r["command"] and r["code"] for r in records)  # where each number came from


def _run(study, method, task, seed, success, variant="", control=False, **extra):
    return {"kind": "run", "study": study, "method": method, "variant": variant, "executor": "paper", "task": task,
            "suite": None, "seed": seed, "n_episodes": 50, "success": success, "budget": "10 steps",
            "code": "abc1234", "command": f"python recipes/colaflow_offline.py method={method} seed=S",
            "source": "a test", "config_hash": f"{method}{variant}", **({"control": True} if control else {}), **extra}


def _write(folder, name, records):
    folder.mkdir(parents=True, exist_ok=True)
    (folder / name).write_text("".join(json.dumps(r) + "\n" for r in records))


def test_a_tiny_study_renders_table_ii_per_task_cells_and_the_seed_paired_change(tmp_path):
    s, door, open_ = "Tiny study", "adroit/door", "metaworld/door-open-v3"
    recs = [_run(s, "dp3", door, 0, 20.0, control=True, smoothness=0.1), _run(s, "dp3", open_, 0, 80.0, control=True),
            _run(s, "dp3", door, 1, 30.0, control=True), _run(s, "dp3", open_, 1, 90.0, control=True),
            _run(s, "vqflow", door, 0, 40.0), _run(s, "vqflow", open_, 0, 70.0),
            _run(s, "vqflow", door, 1, 60.0), _run(s, "vqflow", open_, 1, 70.0)]
    _write(tmp_path, "01-tiny.jsonl", recs)
    text = report.render_results(report.load_records(tmp_path))
    row = next(line for line in text.splitlines() if line.startswith("VQ-Flow |"))
    # Table II: seed 0 (40 + 70) / 2 = 55, seed 1 (60 + 70) / 2 = 65 -> 60.0 ± 5.0; door 50 ± 10; paired
    # changes +20 -10 +30 -20 -> mean +5.0, s.e. = std(ddof=1) 23.80 / sqrt(4) = 11.9
    assert row.split(" | ") == ["VQ-Flow", "50.0±10.0", "70.0±0.0", "60.0±5.0", "50.0±10.0", "70.0±0.0", "+5.0±11.9 (4)"]
    control = next(line for line in text.splitlines() if line.startswith("DP3 (control) |"))
    assert control.split(" | ")[1:4] == ["25.0±5.0", "85.0±5.0", "55.0±5.0"]
    assert "## Tiny study" in text and "10 steps; executor paper; `01-tiny.jsonl`." in text

    # a transcribed mean over more seeds than the runs wins, marked †; the check flags one that disagrees
    agg = {**_run(s, "vqflow", door, None, 52.0), "kind": "aggregate", "scope": "task", "seeds": [0, 1, 2],
           "success_std": 9.0}
    agg.pop("seed")
    wrong = {**agg, "seeds": [0, 1], "success": 45.0}
    _write(tmp_path, "01-tiny.jsonl", recs + [agg])
    row = next(line for line in report.render_results(report.load_records(tmp_path)).splitlines()
               if line.startswith("VQ-Flow |"))
    assert "52.0±9.0†" in row.split(" | ")
    mismatches = report.transcription_mismatches(recs + [wrong])
    assert len(mismatches) == 1 and "runs 50.00 ± 10.00, transcribed 45.0" in mismatches[0]


def test_a_multi_object_task_shows_its_objects_placed_beside_its_success(tmp_path):
    s, long = "Long", "longhorizon/pick-place-3"
    _write(tmp_path, "01-long.jsonl", [_run(s, "colaflow_nowrist", long, 0, 0.0, objects_placed=1.5),
                                        _run(s, "colaflow_nowrist", long, 1, 20.0, objects_placed=2.0)])
    lines = report.render_results(report.load_records(tmp_path)).splitlines()
    assert "arm | longhorizon/pick-place-3 | pick-place-3: objects placed" in lines
    assert "CoLA-Flow | 10.0±10.0 | 1.75±0.25" in lines


def test_a_damaged_record_stops_with_its_file_and_line(tmp_path):
    _write(tmp_path, "01-x.jsonl", [_run("S", "dp3", "adroit/door", 0, 1.0)])
    with (tmp_path / "01-x.jsonl").open("a") as f:
        f.write('{"kind": "run", "study": "S"}\n')
    with pytest.raises(SystemExit, match=r"01-x.jsonl:2 lacks method, variant, executor"):
        report.load_records(tmp_path)


def _results_doc(task, seed, success, steps_flow=1500):
    config = {"task": task, "seed": seed, "out": f"/somewhere/{task}/seed{seed}", "suite": {"name": "quick"},
              "env": {"n_action_steps": 8, "temporal_ensemble": None},
              "data": {"dir": f"/data/{task}", "episodes": 30},
              "train": {"budget_s": 560, "budget_clock": "cpu", "steps": {"latent": 4000, "flow": steps_flow}},
              "eval": {"episodes": 50, "num_envs": 2}}
    agg = {k: 1.0 for k in REQUIRED_AGGREGATED}
    agg.update(pc_success=success, latency_ms_median=5.0, smoothness_mean=0.04)
    return {"schema_version": SCHEMA_VERSION, "method": "colaflow_nowrist", "task": task, "seed": seed,
            "checkpoint": None, "n_episodes": 50, "aggregated": agg, "per_episode": [], "config": config,
            "train_summary": {"flow/epochs_run": 59.0, "train_cpu_s": 480.0}}


def test_a_finished_sweep_becomes_records_once_with_its_launch_command(tmp_path):
    sweep, folder = tmp_path / "sweep", tmp_path / "results"
    tasks = ("adroit/door", "metaworld/door-open-v3")
    for task in tasks:
        for seed in (0, 1):
            run = sweep / "colaflow_nowrist" / task / f"seed{seed}"
            run.mkdir(parents=True)
            (run / "results.json").write_text(json.dumps(_results_doc(task, seed, 40.0 + 10 * seed)))
    OmegaConf.save({"task": "metaworld/door-open-v3", "seed": 0,
                    "hydra": {"overrides": {"task": ["suite=quick", "seed=0,1", "train.budget_s=560"]},
                              "sweeper": {"params": {"task": ",".join(tasks)}},
                              "runtime": {"choices": {"method": "colaflow_nowrist"}}}}, sweep / "multirun.yaml")
    path, added, skipped = report.add_records([str(sweep)], "My sweep", folder, code="abc1234", control=True)
    assert (path.name, added, skipped) == ("01-my-sweep.jsonl", 4, 0)
    records = report.load_records(folder)
    r = records[0]
    assert r["command"] == "python recipes/colaflow_offline.py -m suite=quick seed=0,1 train.budget_s=560"
    assert (r["executor"], r["budget"], r["suite"], r["policy_epochs"], r["train_cpu_s"]) == (
        "paper", "560 process-CPU seconds of training per run, 30 demonstrations", "quick", 59.0, 480.0)
    assert r["source"].startswith("the results.json of sweep/colaflow_nowrist/") and "/somewhere" not in json.dumps(r)
    # where a run was written does not change its hash; a setting that changes results does
    assert report.config_hash(_results_doc("x", 0, 1.0)["config"]) == report.config_hash(
        {**_results_doc("x", 0, 1.0)["config"], "out": "elsewhere", "data": {"dir": "b", "episodes": 30}})
    assert report.config_hash(_results_doc("x", 0, 1.0)["config"]) != report.config_hash(
        _results_doc("x", 0, 1.0, steps_flow=3000)["config"])

    # the same sweep again adds nothing; a rerun with another setting is a new record
    assert report.add_records([str(sweep)], "My sweep", folder, code="abc1234")[1:] == (0, 4)
    changed = sweep / "colaflow_nowrist" / "adroit/door" / "seed0" / "results.json"
    changed.write_text(json.dumps(_results_doc("adroit/door", 0, 70.0, steps_flow=3000)))
    assert report.add_records([str(sweep)], "My sweep", folder, code="abc1234")[1:] == (1, 3)

    text = report.render_results(report.load_records(folder)[:4])
    assert "## My sweep" in text
    row = next(line for line in text.splitlines() if line.startswith("CoLA-Flow (control) |"))
    assert row.split(" | ")[1:3] == ["45.0±5.0", "45.0±5.0"]  # per task: seed 0 40 %, seed 1 50 %


def test_a_results_file_outside_any_launch_needs_its_command(tmp_path):
    run = tmp_path / "eval"
    run.mkdir()
    (run / "results.json").write_text(json.dumps(_results_doc("adroit/door", 0, 10.0)))
    with pytest.raises(SystemExit, match="pass the command that made it with --command"):
        report.add_records([str(tmp_path)], "S", tmp_path / "results", code="abc1234")
    assert report.add_records([str(tmp_path)], "S", tmp_path / "results", code="abc1234",
                              command="python recipes/evaluate.py checkpoint=DIR")[1] == 1


def test_a_records_budget_names_only_the_stages_its_method_trained():
    config = {"train": {"steps": {"latent": 4000, "flow": 1500, "main": 1500}}, "data": {"episodes": 30}}
    doc = {**_results_doc("metaworld/door-open-v3", 0, 50.0), "config": config,
           "train_summary": {"latent/steps_run": 4000, "flow/steps_run": 1500, "flow/epochs_run": 59.0}}
    r = report.record_of(doc, study="s", command="c", code="abc1234", source="x")
    assert r["budget"] == "4000 latent steps + 1500 flow steps, 30 demonstrations"
    doc["train_summary"] = {"main/steps_run": 1500}
    assert report.record_of(doc, study="s", command="c", code="abc1234", source="x")["budget"] == (
        "1500 main steps, 30 demonstrations")
    assert report.budget_of(config) == "4000 latent steps + 1500 flow steps + 1500 main steps, 30 demonstrations"
    # an evaluation of another run's checkpoint trains nothing: the budget is its method's stages
    doc = {**doc, "train_summary": {}, "config": {**config, "method": {"id": "colaflow_nowrist", "variant_of": "colaflow"}}}
    assert report.record_of(doc, study="s", command="c", code="abc1234", source="x")["budget"] == (
        "4000 latent steps + 1500 flow steps, 30 demonstrations")


def test_recorded_commands_are_written_with_the_shared_option_groups():
    grasp = ("python recipes/colaflow_offline.py -m hydra/launcher=local suite=grasp seed=S "
             "sweep.max_parallel=1 threads=1 eval.num_envs=1 train.amp=true task=T")
    assert report._short_command(grasp) == '$GRASP seed=S "${ONE_LANE[@]}" train.amp=true task=T'
    quick = ("python recipes/colaflow_offline.py -m hydra/launcher=submitit_local suite=quick "
             "sweep.dir=SWEEP sweep.max_parallel=1 'data.dir=DATA/${task}'")
    assert report._short_command(quick) == '$MULTIRUN suite=quick "${SWEEP_1[@]}"'
    assert 'GRASP="python recipes/colaflow_offline.py' in report.RESULTS_INTRO
    assert "ONE_LANE=(sweep.max_parallel=1 threads=1 eval.num_envs=1)" in report.RESULTS_INTRO


def test_a_sweep_holding_a_runs_re_evaluation_is_refused_and_its_runs_added_apart(tmp_path):
    """A run's ``eval_euler4/`` is another arm: one --variant must not record it beside the training runs."""
    sweep, folder = tmp_path / "sweep", tmp_path / "results"
    run = sweep / "colaflow_nowrist" / "adroit/door" / "seed0"
    (run / "eval_euler4").mkdir(parents=True)
    (run / "results.json").write_text(json.dumps(_results_doc("adroit/door", 0, 40.0)))
    (run / "eval_euler4" / "results.json").write_text(
        json.dumps({**_results_doc("adroit/door", 0, 60.0), "method": "colaflow_nowrist+euler4"}))
    with pytest.raises(SystemExit, match="evaluations of different arms: 'euler4' .*'the training run'"):
        report.add_records([str(sweep)], "My sweep", folder, code="abc1234", command="python X task=T")
    assert not folder.exists()  # nothing written
    one = report.add_records([str(run / "results.json")], "My sweep", folder, code="abc1234", command="python X")
    other = report.add_records([str(run / "eval_euler4")], "My sweep", folder, code="abc1234", command="python Y",
                               variant="4 Euler steps")
    assert (one[1], other[1]) == (1, 1)
    assert [(r["variant"], r["success"]) for r in report.load_records(folder)] == [("", 40.0), ("4 Euler steps", 60.0)]
