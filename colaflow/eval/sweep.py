"""Sweeps over task x method x seed: which runs are finished, which a sweep expects, which are missing.

A sweep is a Hydra multirun of ``recipes/colaflow_offline.py`` (docs/usage.md, "Sweeps").
Every run writes ``<out>/results.json``; a run whose results file exists and was made with the same
configuration is finished and is not redone, so an interrupted sweep resumes by running it again.
The runs a sweep expects are read back from the configs of its launches (``RecordLaunch`` keeps each,
Hydra's ``multirun.yaml`` the latest), expanded by Hydra's own sweeper, so the report can say how many
are missing.
"""

from __future__ import annotations

import os
from collections import Counter
from collections.abc import Iterable, Mapping
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np
from hydra.experimental.callback import Callback
from omegaconf import DictConfig, OmegaConf

from colaflow.config_tree import flatten, under
from colaflow.eval.results import load_results
from colaflow.io.recorded import complete_run_config, upgrade_run_config

IGNORED_KEYS = frozenset(
    {"out", "suite", "sweep", "resources", "skip_finished", "data.overwrite", "train.resume",
     "train.checkpoint_every", "train.log_every"}
)
"""Config keys that do not change a run's results (where it is written, how it is scheduled)."""
EVAL_KEYS = ("episodes", "seed0", "latency_calls", "video_episodes", "batch_episodes")
"""Evaluation settings a results file must share with the config (``eval.num_envs`` gives the same
episodes, ``eval.progress`` only draws a bar). ``eval.batch_episodes`` counts: lockstep episodes match their
serial runs only up to float rounding, which a long contact-rich episode can turn into another outcome."""
EVAL_DEFAULTS = {"batch_episodes": 1}
"""`EVAL_KEYS` a results file may lack, with the value it then was made with."""
ADDED_KEYS = {"device": "cpu", "train.amp": False, "train.augment.scene_shift": 0.0, "env.n_points": 512, "env.focus_points": 0,
              "env.focus_radius": 0.1, "data.action_noise": 0.0, "data.noise_hold": 8}
"""Settings added after results files were first written, with the value that reproduces what runs
did before the key existed: a results file without the key matches a config holding that value
(``device=auto`` counts as ``cpu`` where torch sees no GPU). The executor and the method options are
completed by ``colaflow.io.recorded`` (``upgrade_run_config``) before the comparison."""


def _current(key: str, value: Any) -> Any:
    if key == "device" and value == "auto":
        import torch

        return "cuda" if torch.cuda.is_available() else "cpu"
    return value



def _ignored(key: str) -> bool:
    return under(key, IGNORED_KEYS)


def config_differences(saved: Mapping[str, Any], current: Mapping[str, Any]) -> list[str]:
    """``key: saved -> current`` for every setting that differs between a results file's ``config``
    and a run's resolved config (`IGNORED_KEYS` aside; of ``eval`` only `EVAL_KEYS`)."""
    saved, current = dict(saved), dict(current)
    s_eval, c_eval = saved.pop("eval", {}) or {}, current.pop("eval", {}) or {}
    s_eval, c_eval = {**EVAL_DEFAULTS, **s_eval}, {**EVAL_DEFAULTS, **c_eval}
    diffs = [f"eval.{k}: {s_eval.get(k)!r} -> {c_eval.get(k)!r}" for k in EVAL_KEYS if s_eval.get(k) != c_eval.get(k)]
    fs, fc = flatten(saved), flatten(current)
    for key in sorted(set(fs) | set(fc)):
        if _ignored(key):
            continue
        a, b = fs.get(key, "<unset>"), fc.get(key, "<unset>")
        if a == "<unset>" and key in ADDED_KEYS and _current(key, b) == ADDED_KEYS[key]:
            continue
        if a != b:
            diffs.append(f"{key}: {a!r} -> {b!r}")
    return diffs


def finished_results(out_dir: str | os.PathLike, run_cfg: Mapping[str, Any]) -> dict[str, Any] | None:
    """The results document of a finished run at ``out_dir`` made with ``run_cfg``, else None.

    Raises ``FileExistsError`` when ``out_dir/results.json`` exists but was made with another
    configuration: redoing it would overwrite a different experiment's results.
    """
    path = Path(out_dir) / "results.json"
    if not path.is_file():
        return None
    doc = load_results(path)
    diffs = config_differences(upgrade_run_config(doc["config"]), complete_run_config(run_cfg))
    if diffs:
        shown = "; ".join(diffs[:4]) + (f"; and {len(diffs) - 4} more" if len(diffs) > 4 else "")
        raise FileExistsError(
            f"{path} was made with another configuration ({shown}); choose another out= (or sweep.dir=), "
            "or delete that run folder to redo it"
        )
    return doc


# --- what a sweep expects --------------------------------------------------------------------------
def sweep_jobs(overrides: Iterable[str], sweeper_params: Mapping[str, str] | None = None) -> list[list[str]]:
    """The override list of every job of a multirun, expanded by Hydra's basic sweeper (the same
    order in which it launches them): ``sweeper_params`` first, then the command-line overrides."""
    from hydra._internal.core_plugins.basic_sweeper import BasicSweeper
    from hydra.core.override_parser.overrides_parser import OverridesParser

    args = [f"{k}={v}" for k, v in (sweeper_params or {}).items()] + list(overrides)
    parsed = OverridesParser.create().parse_overrides(args)
    return [list(job) for batch in BasicSweeper.split_arguments(parsed, None) for job in batch]


LAUNCHES = "launches"
"""Folder of a sweep that keeps every launch's config: Hydra's ``multirun.yaml`` holds only the latest,
and two lanes into one folder (the UNet baselines need their own overrides) would forget the first."""


class RecordLaunch(Callback):
    """Hydra callback (``hydra.callbacks`` of ``colaflow_offline.yaml``): each multirun's config, as Hydra
    saves it to ``multirun.yaml``, is also kept as ``<sweep dir>/launches/<UTC time>-<pid>.yaml``."""

    def on_multirun_start(self, config: DictConfig, **kwargs: Any) -> None:
        folder = Path(str(config.hydra.sweep.dir)) / LAUNCHES
        folder.mkdir(parents=True, exist_ok=True)
        stamp = datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%S")
        OmegaConf.save(config, folder / f"{stamp}-{os.getpid()}.yaml")


def launch_jobs(path: Path) -> tuple[list[str], list[tuple[tuple[str, str, int], list[str]]]]:
    """``(overrides, [((method, task, seed), job overrides), ...])`` of a launch config (``launches/*.yaml``,
    ``multirun.yaml``), read as written: the overrides are the command line's text, never resolved (an
    ``${oc.env:X}`` in them would read the reader's environment), and the defaults ``task``/``seed`` resolve only
    the file's own keys (``colaflow.resolvers``). A method, task or seed that is no plain value is a ``ConfigError``."""
    from colaflow.errors import ConfigError
    from colaflow.resolvers import check_resolvers

    cfg = OmegaConf.load(path)
    raw = OmegaConf.to_container(cfg, resolve=False)
    hydra = raw.get("hydra") or {}
    overrides = [str(o) for o in (hydra.get("overrides") or {}).get("task") or []]
    params = (hydra.get("sweeper") or {}).get("params") or {}
    fix = "launch the sweep with the value itself"
    check_resolvers({"task": raw.get("task"), "seed": raw.get("seed")}, str(path), fix=fix)
    defaults = {"method": str((hydra.get("runtime") or {}).get("choices", {}).get("method")),
                "task": str(cfg.task), "seed": cfg.seed}
    jobs = []
    for job in sweep_jobs(overrides, params):
        values = {**defaults, **{k.lstrip("+"): v for k, v in (o.split("=", 1) for o in job)}}
        for name in ("method", "task", "seed"):
            if "${" in str(values[name]):
                raise ConfigError(f"{path}: the launch sets {name}={values[name]!r}, which the report reads without "
                                  f"resolving anything; {fix}")
        jobs.append(((values["method"], values["task"], int(values["seed"])), job))
    return overrides, jobs


def _launch_runs(path: Path) -> list[tuple[str, str, int]]:
    return [run for run, _ in launch_jobs(path)[1]]


def expected_runs(sweep_dir: str | os.PathLike) -> list[tuple[str, str, int]] | None:
    """``(method, task, seed)`` of every run the sweep in ``sweep_dir`` was launched with (every launch
    in ``launches/`` and the ``multirun.yaml`` of the latest), or None when it holds neither."""
    sweep_dir = Path(sweep_dir)
    configs = sorted((sweep_dir / LAUNCHES).glob("*.yaml")) + [sweep_dir / "multirun.yaml"]
    configs = [p for p in configs if p.is_file()]
    if not configs:
        return None
    return list(dict.fromkeys(r for p in configs for r in _launch_runs(p)))


def find_results(root: str | os.PathLike) -> list[Path]:
    """Every ``results.json`` below ``root`` (an evaluation folder of a checkpoint included)."""
    return sorted(p for p in Path(root).rglob("results.json") if ".submitit" not in p.parts)


def missing_runs(
    expected: Iterable[tuple[str, str, int]], docs: Iterable[Mapping[str, Any]]
) -> list[tuple[str, str, int]]:
    """The expected ``(method, task, seed)`` runs that no results document covers."""
    have = {(d["method"], d["task"], d["seed"]) for d in docs}
    return [r for r in expected if r not in have]


def run_wall_s(doc: Mapping[str, Any]) -> float | None:
    """Wall seconds a finished run took to train (learning-curve probes included) and evaluate, or
    None for a results file without them (an evaluation of a checkpoint)."""
    train, evaluate = doc.get("train_s"), (doc.get("aggregated") or {}).get("eval_s")
    return None if train is None or evaluate is None else float(train) + float(evaluate)


def time_left(
    missing: Iterable[tuple[str, str, int]], docs: Iterable[Mapping[str, Any]]
) -> dict[str, tuple[int, float | None]]:
    """Per method of the missing runs: how many are missing, and the median wall seconds of that
    method's finished runs among ``docs`` (None when none has them), the basis of a sweep's estimate."""
    walls: dict[str, list[float]] = {}
    for d in docs:
        if (s := run_wall_s(d)) is not None:
            walls.setdefault(d["method"], []).append(s)
    counts = Counter(method for method, _, _ in missing)
    return {m: (n, float(np.median(walls[m])) if m in walls else None) for m, n in counts.items()}
