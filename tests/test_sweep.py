"""Task suites, skip-finished, Hydra multiruns with the Submitit launcher, the SLURM script, the report."""

import json
import os
import re
import signal
import stat
import subprocess
import sys
import time
from datetime import datetime
from pathlib import Path

import pytest
from conftest import load_script
from omegaconf import OmegaConf

import envs
from colaflow.eval.results import REQUIRED_AGGREGATED, SCHEMA_VERSION
from colaflow.eval.sweep import config_differences, expected_runs, finished_results, sweep_jobs
from colaflow.eval.tables import (
    common_runs,
    group_table,
    incomplete_seeds,
    paper_table,
    seed_group_stats,
    task_table,
)
from colaflow.training.run_folder import MARKER

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "recipes" / "configs"
ENV = {**os.environ, "PYTHONPATH": str(ROOT), "PYTHONWARNINGS": "ignore"}

# Flow Policy's 37 simulation tasks (zql-kk/FlowPolicy, FlowPolicy/flow_policy_3d/config/task/*.yaml)
FLOWPOLICY_METAWORLD = """assembly button-press-wall button-press coffee-pull dial-turn disassemble door-close
door-open door-unlock drawer-close faucet-close faucet-open hammer hand-insert handle-press handle-pull lever-pull
peg-insert-side peg-unplug-side pick-place-wall pick-place plate-slide-back-side plate-slide-back plate-slide-side
plate-slide push reach-wall reach shelf-place soccer stick-pull stick-push window-close window-open""".split()
# DP3's MetaWorld groups (from Seo et al.); every MetaWorld task not listed is "easy"
DP3_GROUPS = {
    "metaworld_medium": "basketball bin-picking box-close coffee-pull coffee-push hammer peg-insert-side push-wall "
                        "soccer sweep sweep-into".split(),
    "metaworld_hard": "assembly hand-insert pick-out-of-hole pick-place push push-back".split(),
    "metaworld_very_hard": "shelf-place disassemble stick-pull stick-push pick-place-wall".split(),
}


def _suite(name):
    cfg = OmegaConf.load(CONFIGS / "suite" / f"{name}.yaml")
    return {g: list(t) for g, t in cfg.suite.groups.items()}, cfg.hydra.sweeper.params.task.split(",")


def _dp3_group(task):
    if task.startswith("adroit/"):
        return "adroit"
    name = task.removeprefix("metaworld/").removesuffix("-v3")
    return next((g for g, names in DP3_GROUPS.items() if name in names), "metaworld_easy")


def test_paper37_is_flow_policys_task_list_with_dp3_groups():
    groups, swept = _suite("paper37")
    tasks = [t for ts in groups.values() for t in ts]
    assert sorted(swept) == sorted(tasks) and len(set(tasks)) == len(tasks) == 37
    assert sorted(groups["adroit"]) == ["adroit/door", "adroit/hammer", "adroit/pen"]
    assert sorted(t for t in tasks if t.startswith("metaworld/")) == sorted(
        f"metaworld/{n}-v3" for n in FLOWPOLICY_METAWORLD)
    assert {g: len(t) for g, t in groups.items()} == {
        "adroit": 3, "metaworld_easy": 21, "metaworld_medium": 4, "metaworld_hard": 4, "metaworld_very_hard": 5}
    assert all(_dp3_group(t) == g for g, ts in groups.items() for t in ts)
    assert set(tasks) <= set(envs.list_tasks())


def test_quick_suite_is_a_small_part_of_paper37_with_the_same_groups():
    groups, swept = _suite("quick")
    tasks = [t for ts in groups.values() for t in ts]
    assert sorted(swept) == sorted(tasks) and len(tasks) == 6
    p37, _ = _suite("paper37")
    assert all(t in p37[g] for g, ts in groups.items() for t in ts)
    assert len(groups["adroit"]) == 2
    assert all(groups.get(g) for g in ("metaworld_medium", "metaworld_hard", "metaworld_very_hard"))


def test_unnamed_suite_has_dp3_groups_and_no_task_of_the_quick_suite():
    groups, swept = _suite("unnamed")
    tasks = [t for ts in groups.values() for t in ts]
    assert sorted(swept) == sorted(tasks) and len(set(tasks)) == len(tasks) == 5
    assert all(_dp3_group(t) == g for g, ts in groups.items() for t in ts)
    quick, _ = _suite("quick")
    assert not set(tasks) & {t for ts in quick.values() for t in ts}
    assert set(tasks) <= set(envs.list_tasks())


def test_grasp_suite_covers_every_group_and_both_adroit_object_tasks():
    groups, swept = _suite("grasp")
    tasks = [t for ts in groups.values() for t in ts]
    assert sorted(swept) == sorted(tasks) and len(set(tasks)) == len(tasks)
    assert sorted(groups["adroit"]) == ["adroit/hammer", "adroit/pen"]
    assert sum(t.startswith("metaworld/") for t in tasks) >= 8
    assert all(groups.get(g) for g in ("metaworld_easy", "metaworld_medium", "metaworld_hard", "metaworld_very_hard"))
    assert all(_dp3_group(t) == g for g, ts in groups.items() for t in ts)
    p37, _ = _suite("paper37")
    assert set(tasks) <= {t for ts in p37.values() for t in ts}


def _compose(overrides, **kwargs):
    from colaflow.training.config_schema import compose

    return compose("colaflow_offline", overrides, CONFIGS, **kwargs)


def test_suite_sends_runs_into_the_sweep_folder_and_a_plain_run_stays_where_it_was():
    cfg = _compose(["suite=quick", "method=dp3", "task=adroit/door", "seed=2"])
    assert cfg.out == "outputs/sweeps/quick/dp3/adroit/door/seed2" and cfg.suite.name == "quick"
    assert _compose([]).out == "outputs/colaflow_nowrist/metaworld/door-open-v3/seed0"


def test_sweep_jobs_follow_hydras_basic_sweeper():
    jobs = sweep_jobs(["method=a,b", "seed=0,1", "suite=quick"], {"task": "adroit/door,metaworld/reach-v3"})
    assert len(jobs) == 8 and jobs[0] == ["task=adroit/door", "method=a", "seed=0", "suite=quick"]
    assert jobs[-1] == ["task=metaworld/reach-v3", "method=b", "seed=1", "suite=quick"]
    # a task on the command line replaces the suite's list
    assert len(sweep_jobs(["task=adroit/door"], {"task": "adroit/door,adroit/pen"})) == 1


def _results_doc(cfg, success=50.0, smooth=0.1):
    run_cfg = OmegaConf.to_container(cfg, resolve=True)
    agg = {k: 1.0 for k in REQUIRED_AGGREGATED}
    agg.update(pc_success=success, success_rate=success / 100, smoothness_mean=smooth, latency_ms_median=5.0)
    return {"schema_version": SCHEMA_VERSION, "method": cfg.method.id, "task": cfg.task, "seed": cfg.seed,
            "checkpoint": None, "n_episodes": cfg.eval.episodes, "aggregated": agg, "per_episode": [],
            "config": run_cfg}


def _leave_finished_run(cfg, **doc_kw):
    """``cfg.out`` as a finished run leaves it: its ``results.json`` for ``cfg`` and the run-folder marker."""
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(_results_doc(cfg, **doc_kw)))
    (out / MARKER).write_text(json.dumps({"format": "colaflow-run", "version": 1}))


def test_finished_results_match_the_config_and_refuse_another(tmp_path):
    cfg = _compose(["task=adroit/door", "train.steps.flow=7", f"out={tmp_path}"])
    assert finished_results(tmp_path, OmegaConf.to_container(cfg, resolve=True)) is None  # nothing there yet
    (tmp_path / "results.json").write_text(json.dumps(_results_doc(cfg)))
    same = _compose(["task=adroit/door", "train.steps.flow=7", f"out={tmp_path}", "eval.num_envs=1",
                     "eval.progress=false", "suite=quick"])  # none of these changes the results
    assert finished_results(tmp_path, OmegaConf.to_container(same, resolve=True))["task"] == "adroit/door"
    other = _compose(["task=adroit/door", "train.steps.flow=8", "eval.episodes=3", f"out={tmp_path}"])
    with pytest.raises(FileExistsError, match=r"another configuration \(eval.episodes: 50 -> 3; train.steps.flow: 7 -> 8\)"):
        finished_results(tmp_path, OmegaConf.to_container(other, resolve=True))
    assert config_differences({"a": {"b": 1}}, {"a": {"b": 1, "c": 2}}) == ["a.c: '<unset>' -> 2"]


def test_results_written_with_the_old_names_still_count_as_finished(tmp_path):
    """A results file of the version before the executor had its own section and the method config every option
    (``env.n_action_steps`` / ``env.temporal_ensemble``, only the yaml's method keys) matches the same run today."""
    cfg = _compose(["task=adroit/door", "train.steps.flow=7", f"out={tmp_path}"])
    doc = _results_doc(cfg)
    old = json.loads(json.dumps(doc["config"]))
    executor = old.pop("executor")
    old["env"].update(n_action_steps=executor["replan_interval"], temporal_ensemble=int(executor["temporal_ensemble"]))
    old["method"] = {"objective": "flow_matching", "normalize_point_cloud": True, "film_zero_init": False,
                     "cond_input": True, "id": "colaflow_nowrist", "variant_of": "colaflow", "wrist": False}
    (tmp_path / "results.json").write_text(json.dumps({**doc, "config": old}))
    assert finished_results(tmp_path, OmegaConf.to_container(cfg, resolve=True))["task"] == "adroit/door"
    paper = _compose(["task=adroit/door", "train.steps.flow=7", f"out={tmp_path}", "executor.replan_interval=8"])
    with pytest.raises(FileExistsError, match=r"executor.replan_interval: 1 -> 8"):
        finished_results(tmp_path, OmegaConf.to_container(paper, resolve=True))


def _span(log: str) -> tuple[datetime, datetime]:
    """Start and end of a submitit job from its log's first and last ``submitit INFO (time)`` lines."""
    stamps = re.findall(r"submitit INFO \((\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d+)\)", log)
    return tuple(datetime.strptime(s, "%Y-%m-%d %H:%M:%S,%f") for s in (stamps[0], stamps[-1]))


def _run(cmd, **kw):
    return subprocess.run([sys.executable, *cmd], cwd=ROOT, env=ENV, capture_output=True, text=True, **kw)


def test_a_multirun_without_a_suite_writes_its_runs_under_sweep_dir(tmp_path):
    """Two ablation sweeps of one method must not share run folders: a real multirun (Hydra's basic
    launcher) with no suite= finds its finished runs under sweep.dir, not under outputs/; out= still wins;
    the runs the folder expects are those of both launches into it."""
    sweep, elsewhere = tmp_path / "ablation", tmp_path / "mine"
    (tmp_path / "no_demos").write_text("not a dataset: a run that is not skipped stops at once (one-line error)")
    for seed in (0, 1):
        cfg = _compose(["task=adroit/door", "train.steps.flow=3", f"sweep.dir={sweep}", f"seed={seed}",
                        f"data.dir={tmp_path / 'no_demos'}", f"out={sweep}/colaflow_nowrist/adroit/door/seed{seed}"])
        _leave_finished_run(cfg)
    common = [str(ROOT / "recipes/colaflow_offline.py"), "-m", "task=adroit/door", "train.steps.flow=3",
              f"sweep.dir={sweep}", f"data.dir={tmp_path / 'no_demos'}"]

    def multirun(*extra):  # from tmp_path, so that a run sent to outputs/ lands there, not in the repository
        return subprocess.run([sys.executable, *common, *extra], cwd=tmp_path, env=ENV, capture_output=True,
                              text=True, timeout=300)

    proc = multirun("seed=0,1")
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = proc.stdout + proc.stderr
    for seed in (0, 1):
        assert f"finished: {sweep}/colaflow_nowrist/adroit/door/seed{seed}/results.json matches this config" in out
    assert not (tmp_path / "outputs").exists()

    mine = _compose(["task=adroit/door", "train.steps.flow=3", f"sweep.dir={sweep}", "seed=0",
                     f"data.dir={tmp_path / 'no_demos'}", f"out={elsewhere}"])
    _leave_finished_run(mine)
    proc = multirun("seed=0", f"out={elsewhere}")
    assert proc.returncode == 0 and f"finished: {elsewhere}/results.json matches" in proc.stdout + proc.stderr
    # Hydra's multirun.yaml now holds the second launch only; every launch's config is kept beside it
    assert len(list((sweep / "launches").glob("*.yaml"))) == 2
    assert expected_runs(sweep) == [("colaflow_nowrist", "adroit/door", 0), ("colaflow_nowrist", "adroit/door", 1)]


def test_local_launcher_gives_each_run_its_resources_not_the_plugins_hour():
    """hydra/launcher=local is Submitit's local launcher with resources.timeout_min and resources.gpus; the
    plugin's own submitit_local would stop every run after 60 minutes (and hide the GPU)."""
    def launcher(overrides):
        return _compose(overrides, return_hydra_config=True).hydra.launcher

    plugin, ours = launcher(["hydra/launcher=submitit_local"]), launcher(["hydra/launcher=local"])
    assert ours._target_ == plugin._target_ and plugin.timeout_min == 60
    assert (ours.timeout_min, ours.gpus_per_node) == (720, 0)
    moved = launcher(["hydra/launcher=local", "resources.timeout_min=1500", "resources.gpus=1"])
    assert (moved.timeout_min, moved.gpus_per_node) == (1500, 1)


@pytest.mark.slow
def test_submitit_local_sweep_skips_finished_runs_in_batches_and_refuses_a_changed_config(tmp_path):
    """A real multirun through hydra-submitit-launcher: every run already has matching results, so each
    job process skips it; two runs at a time (sweep.max_parallel=2); then one results file made with
    other settings makes its job fail with the differing keys; the report reads the real multirun.yaml."""
    sweep = tmp_path / "sweep"
    common = ["suite=quick", f"sweep.dir={sweep}", "train.steps.flow=3"]
    tasks, methods = ["metaworld/door-open-v3", "adroit/hammer"], ["colaflow_nowrist", "dp3"]
    for i, (t, m) in enumerate((t, m) for t in tasks for m in methods):
        cfg = _compose([*common, f"task={t}", f"method={m}", "seed=0"])
        _leave_finished_run(cfg, success=10.0 * i)
    cmd = ["recipes/colaflow_offline.py", "-m", "hydra/launcher=local", *common,
           f"task={','.join(tasks)}", f"method={','.join(methods)}", "seed=0"]
    proc = _run(cmd, timeout=400)
    assert proc.returncode == 0, proc.stderr[-3000:]
    logs = [p.read_text() for p in sorted((sweep / ".submitit").glob("*/*_log.out"))]
    assert len(logs) == 4 and all("matches this config; skipping" in t for t in logs)
    assert (proc.stdout + proc.stderr).count("Submitit 'local' sweep output dir") == 2  # two batches ...
    spans = [_span(t) for t in logs]
    assert max(sum(a <= t < b for a, b in spans) for t, _ in spans) <= 2  # ... so never more than 2 at once
    runs = expected_runs(sweep)
    assert sorted(runs) == sorted((m, t, 0) for t in tasks for m in methods)

    table = load_script("recipes/report.py").main([str(sweep)])
    md = (sweep / "report" / "report.md").read_text()
    # 4 finished runs, 12 expected: each (method, seed) seen x the 6 tasks of suite=quick
    assert "**PARTIAL**: 8 of 12 expected runs are missing" in md and "| dp3 | adroit/door | 0 | not started |" in md
    assert "| dp3 | 30.0 | 10.0 | 20.0 | +0.0 |" in table  # Adroit (hammer 30), MetaWorld (door-open 10)
    assert (sweep / "report" / "smoothness.png").stat().st_size > 5000

    bad = json.loads((sweep / "dp3/adroit/hammer/seed0/results.json").read_text())
    bad["config"]["train"]["steps"]["flow"] = 4
    (sweep / "dp3/adroit/hammer/seed0/results.json").write_text(json.dumps(bad))
    proc = _run(cmd, timeout=400)
    assert proc.returncode != 0
    assert "was made with another configuration (train.steps.flow: 4 -> 3)" in proc.stderr + proc.stdout


def _fake_cluster_bin(folder: Path, capture: Path) -> None:
    """``srun`` (submitit only checks that it exists) and an ``sbatch`` that keeps the script it gets."""
    folder.mkdir()
    scripts = {"srun": "#!/bin/sh\nexit 0\n",
               "sbatch": f"#!/bin/sh\ncp \"$1\" {capture}\necho 'Submitted batch job 4242'\n"}
    for name, text in scripts.items():
        (folder / name).write_text(text)
        (folder / name).chmod(stat.S_IRWXU)


def test_slurm_launcher_writes_the_run_resources_into_the_sbatch_script(tmp_path):
    """hydra/launcher=slurm end to end up to sbatch (a stand-in that records the generated script)."""
    capture = tmp_path / "job.sh"
    _fake_cluster_bin(tmp_path / "bin", capture)
    env = {**ENV, "PATH": f"{tmp_path / 'bin'}{os.pathsep}{os.environ['PATH']}"}
    cmd = [sys.executable, "recipes/colaflow_offline.py", "-m", "hydra/launcher=slurm", "suite=quick",
           "method=colaflow_nowrist,dp3", "seed=0", "sweep.max_parallel=null", f"sweep.dir={tmp_path / 'sw'}",
           "resources.gpus=1", "resources.cpus=4", "resources.mem_gb=32", "resources.timeout_min=600",
           "hydra.launcher.partition=gpu", "device=cuda"]
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True)
    try:
        deadline = time.monotonic() + 900
        while not capture.exists() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.5)
        time.sleep(0.5)
    finally:
        if proc.poll() is None:  # it now waits for the cluster to run the jobs
            os.killpg(proc.pid, signal.SIGTERM)
        out = proc.communicate(timeout=60)[0]
    assert capture.exists(), out[-3000:]
    script = capture.read_text()
    for line in ("#SBATCH --cpus-per-task=4", "#SBATCH --gpus-per-node=1", "#SBATCH --mem=32GB",
                 "#SBATCH --time=600", "#SBATCH --partition=gpu", "#SBATCH --array=0-11%12",
                 "#SBATCH --job-name=colaflow_offline"):
        assert line in script, script
    assert "-m submitit.core._submit" in script and str(tmp_path / "sw" / ".submitit") in script


def test_group_table_is_the_mean_over_tasks_per_seed_then_over_seeds():
    def doc(m, t, s, v):
        return {"method": m, "task": t, "seed": s, "aggregated": {"pc_success": v}}

    docs = [doc("a", "x", 0, 10.0), doc("a", "y", 0, 30.0), doc("a", "x", 1, 40.0), doc("a", "y", 1, 40.0),
            doc("a", "z", 0, 90.0)]
    stats = seed_group_stats(docs, {"g1": ["x", "y"], "g2": ["z"]})
    assert stats["a"]["g1"] == (30.0, 10.0, 2) and stats["a"]["g2"] == (90.0, 0.0, 1)
    assert group_table(docs, {"g1": ["x", "y"], "g2": ["z"]}).splitlines()[2] == "| a | 30.0 ± 10.0 | 90.0 | 2 |"


def test_a_seed_that_has_not_finished_every_task_is_left_out_of_the_means_and_named():
    """A partial sweep: seed 1 finished only the easy task; averaging it as a suite mean would read 90 % for a
    method whose complete seed scores 50 %."""
    def doc(t, s, v):
        return {"method": "fp", "task": t, "seed": s,
                "aggregated": {"pc_success": v, "latency_ms_median": 1.0, "smoothness_mean": 0.1}}

    docs = [doc("metaworld/a", 0, 80.0), doc("metaworld/b", 0, 20.0), doc("adroit/c", 0, 50.0),
            doc("metaworld/a", 1, 90.0)]
    docs[3]["aggregated"]["latency_ms_median"] = 9.0  # not in the time column either
    assert incomplete_seeds(docs, {"metaworld/a", "metaworld/b", "adroit/c"}) == {1: (1, 3)}
    table = paper_table(docs)
    row = [c.strip() for c in table.splitlines()[2].strip("|").split("|")]
    assert row[1:4] == ["50.0", "50.0", "50.0"] and row[-1] == "1"  # seed 0 only: (80 + 20) / 2, 50, 50
    assert row[5] == "1.0"
    assert table.endswith("Left out of the means (PARTIAL seeds, not every task finished): fp seed 1 (1 of 3 tasks).")
    groups = {"easy": ["metaworld/a"], "hard": ["metaworld/b"], "pair": ["metaworld/a", "metaworld/b"]}
    stats = seed_group_stats(docs, groups)
    assert stats["fp"]["easy"] == (85.0, 5.0, 2) and stats["fp"]["pair"] == (50.0, 0.0, 1)
    assert group_table(docs, groups).endswith("fp seed 1 from pair (1 of 2 tasks).")
    assert "Left out" not in paper_table(docs[:3]) and "Left out" not in group_table(docs[:3], groups)


def test_task_table_shows_each_seed_and_the_policy_stage_epochs_and_training_time_each_method_had():
    def doc(m, s, v, summary):
        return {"method": m, "task": "metaworld/hammer-v3", "seed": s, "train_summary": summary,
                "aggregated": {"pc_success": v, "latency_ms_median": 4.0, "smoothness_mean": 0.05}}

    docs = [doc("colaflow_nowrist", 0, 80.0, {"latent/epochs_run": 200.0, "flow/epochs_run": 20.0, "train_cpu_s": 500.0}),
            doc("colaflow_nowrist", 1, 60.0, {"latent/epochs_run": 200.0, "flow/epochs_run": 22.0, "train_cpu_s": 700.0}),
            doc("dp3", 0, 50.0, {"main/epochs_run": 20.0, "train_cpu_s": 900.0}),
            doc("flowpolicy", 0, 10.0, {})]  # a run from before the epoch record
    rows = {r.split(" | ")[2]: r for r in task_table(docs).splitlines()[2:]}
    assert rows["colaflow_nowrist"].endswith(
        "| 70.0 ± 10.0 | 0: 80 / 1: 60 | 4.00 ± 0.00 | 0.0500 ± 0.0000 | 21.0 | 600 | 2 |")
    assert rows["dp3"].endswith("| 50.0 | 0: 50 | 4.00 | 0.0500 | 20.0 | 900 | 1 |")
    assert rows["flowpolicy"].endswith("| n/a | n/a | 1 |")


def test_like_for_like_keeps_only_the_task_seed_pairs_every_method_finished():
    def doc(m, t, s, v):
        return {"method": m, "task": t, "seed": s, "aggregated": {"pc_success": v}}

    docs = [doc("a", "x", 0, 10.0), doc("b", "x", 0, 20.0), doc("a", "y", 0, 90.0), doc("b", "x", 1, 50.0)]
    common = common_runs(docs)
    assert sorted((d["method"], d["task"], d["seed"]) for d in common) == [("a", "x", 0), ("b", "x", 0)]
    assert common_runs(docs[:2]) == docs[:2]


def test_report_compares_two_sweeps_of_one_method_seed_paired(tmp_path):
    """An ablation sweep has the default's method id: --label sweep keeps the two apart, --paired
    differences only the (task, seed) runs both finished, and a wrong label fails before writing."""
    def write(sweep, task, seed, success, mse, latency):
        cfg = _compose(["suite=quick", f"sweep.dir={tmp_path / sweep}", f"task={task}", f"seed={seed}"])
        doc = _results_doc(cfg, success=success, smooth=latency / 80)
        doc["aggregated"]["latency_ms_median"] = latency
        doc["train_summary"] = {"flow/val_chunk_mse": mse}
        Path(cfg.out).mkdir(parents=True)
        (Path(cfg.out) / "results.json").write_text(json.dumps(doc))

    for seed, (base, var) in enumerate([(40.0, 50.0), (60.0, 40.0)]):
        write("default", "metaworld/hammer-v3", seed, base, 0.04, 8.0)
        write("last", "metaworld/hammer-v3", seed, var, 0.03, 6.0)
    write("default", "adroit/door", 0, 10.0, 0.02, 8.0)
    write("last", "adroit/door", 0, 30.0, 0.01, 4.0)
    write("last", "adroit/door", 1, 99.0, 0.01, 4.0)  # no default run with seed 1: not paired
    report = load_script("recipes/report.py").main
    sweeps = [str(tmp_path / "default"), str(tmp_path / "last")]
    out = tmp_path / "cmp"
    table = report([*sweeps, "--label", "sweep", "--paired", "colaflow_nowrist@default", "--out", str(out)])
    assert "| colaflow_nowrist@default |" in table and "| colaflow_nowrist@last |" in table
    md = (out / "report.md").read_text()
    rows = {r.split(" | ")[1]: r for r in md.splitlines() if r.startswith("| colaflow_nowrist@last | ")}
    assert rows["metaworld/hammer-v3"] == ("| colaflow_nowrist@last | metaworld/hammer-v3 | 2 | 0: +10, 1: -20 | "
                                           "-5.0 ± 15.0 | 0.75 | 0.75 | 0.75 |")
    assert rows["adroit/door"] == "| colaflow_nowrist@last | adroit/door | 1 | 0: +20 | +20.0 | 0.50 | 0.50 | 0.50 |"
    # three pairs: +10, -20, +20 -> mean +3.3, sample std 20.8, s.e. 12.0
    assert "| **all pairs** | 3 | 2 up, 1 down, 0 equal | **+3.3** (s.e. 12.0) |" in rows["**all pairs**"]
    with pytest.raises(SystemExit, match="no runs of the baseline 'colaflow_nowrist'.*colaflow_nowrist@default"):
        report([*sweeps, "--label", "sweep", "--paired", "colaflow_nowrist", "--out", str(tmp_path / "bad")])
    assert not (tmp_path / "bad").exists()
    with pytest.raises(SystemExit, match="single run, pass its sweep folder"):
        report([str(tmp_path / "default" / "colaflow_nowrist" / "adroit" / "door" / "seed0"), "--label", "sweep"])


def test_report_says_what_each_missing_runs_folder_holds_and_the_time_they_need(tiny_dataset, tmp_path):
    """The missing runs of a sweep folder, each as its folder really is: one the trainer interrupted (the
    checkpoint's stage and step, which a rerun resumes), one trained but not evaluated, one whose holder is a live process holding the
    run-folder lock, one whose holder was killed (its stale pid is not "running"), one with a damaged
    checkpoint, the rest never started; the estimate is the median wall time of the finished runs."""
    from conftest import TINY_COLAFLOW, train_tiny

    from colaflow.training.setup import build_run
    from colaflow.training.trainer import TrainConfig, TrainingInterrupted, fit

    sweep = tmp_path / "sweep"
    for seed, (train_s, eval_s) in enumerate([(500.0, 100.0), (900.0, 300.0), (2000.0, 400.0)]):
        cfg = _compose(["suite=quick", f"sweep.dir={sweep}", "task=metaworld/door-open-v3", f"seed={seed}"])
        doc = _results_doc(cfg)
        doc["train_s"], doc["aggregated"]["eval_s"] = train_s, eval_s  # 600, 1200, 2400 s: median 20 min
        Path(cfg.out).mkdir(parents=True)
        (Path(cfg.out) / "results.json").write_text(json.dumps(doc))
    runs = sweep / "colaflow_nowrist"
    torch_run = build_run(TINY_COLAFLOW, tiny_dataset, n_obs_steps=2)
    with pytest.raises(TrainingInterrupted):
        fit(torch_run.method, torch_run.train, TrainConfig(steps={"latent": 2, "flow": 3}, batch_size=4),
            runs / "adroit/hammer/seed0/checkpoint", {"task": "adroit/hammer", "method": TINY_COLAFLOW, "seed": 0},
            torch_run.meta, progress=False, stop_after=3)
    train_tiny(tiny_dataset, runs / "metaworld/shelf-place-v3/seed2/checkpoint")  # trained, killed before its evaluation
    (runs / "adroit/door/seed1/checkpoint").mkdir(parents=True)
    (runs / "adroit/door/seed1/checkpoint/meta.json").write_text("{\"progress\": ")  # cut short
    hold = ("import sys, time; from colaflow.training.run_folder import RunFolderLock; "
            "RunFolderLock(sys.argv[1]).acquire(); print('locked', flush=True); time.sleep(600)")
    holders = [subprocess.Popen([sys.executable, "-c", hold, str(runs / t / "seed0")], cwd=ROOT, env=ENV,
                                stdout=subprocess.PIPE, text=True) for t in ("adroit/door", "metaworld/hammer-v3")]
    try:
        assert [h.stdout.readline().strip() for h in holders] == ["locked", "locked"]
        holders[1].kill()
        holders[1].wait()
        load_script("recipes/report.py").main([str(sweep)])
    finally:
        for h in holders:
            h.kill()
            h.wait()
    md = (sweep / "report" / "report.md").read_text()
    assert "**PARTIAL**: 15 of 18 expected runs are missing" in md
    rows = {tuple(r.split(" | ")[1:3]): r.split(" | ")[3].rstrip(" |") for r in md.split("## Missing runs")[1].splitlines()
            if r.startswith("| colaflow_nowrist | ")}
    assert rows[("adroit/hammer", "0")] == "stopped, checkpoint at stage 'flow' (2 of 2) step 1: a rerun resumes it"
    assert rows[("adroit/door", "0")] == f"running (pid {holders[0].pid}), no checkpoint yet"
    assert rows[("metaworld/hammer-v3", "0")] == "started, no checkpoint: a rerun starts it over"
    assert rows[("adroit/door", "1")].endswith("unreadable (Expecting value: line 1 column 14 (char 13)): a rerun refuses it")
    assert rows[("metaworld/shelf-place-v3", "2")] == "stopped after training: a rerun evaluates its checkpoint"
    assert rows[("metaworld/assembly-v3", "2")] == "not started" and len(rows) == 15
    assert "colaflow_nowrist: 15 x 20 min = 5.0 h." in md
