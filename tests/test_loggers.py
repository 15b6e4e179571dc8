"""logger=csv|tensorboard|wandb: each TorchRL logger writes its files; the recipes pass the choice through."""

from __future__ import annotations

from pathlib import Path

import pytest
from omegaconf import OmegaConf

from colaflow.loggers import close_logger, log_scalars, make_logger

ROOT = Path(__file__).resolve().parents[1]


def _tb_scalars(folder: Path) -> dict[str, list[tuple[int, float]]]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(folder))
    acc.Reload()
    return {t: [(e.step, e.value) for e in acc.Scalars(t)] for t in acc.Tags()["scalars"]}


def test_csv_logger_writes_scalars(tmp_path):
    logger = make_logger("csv", tmp_path, "train")
    log_scalars(logger, {"loss": 0.25, "eval": {"success_rate": 0.5}, "name": "skipped", "bad": float("nan")}, step=7)
    close_logger(logger)
    scalars = tmp_path / "train" / "scalars"
    assert (scalars / "loss.csv").read_text() == "7,0.25\n"
    assert (scalars / "eval" / "success_rate.csv").read_text() == "7,0.5\n"
    assert not (scalars / "name.csv").exists() and not (scalars / "bad.csv").exists()


def test_tensorboard_logger_writes_event_files(tmp_path):
    logger = make_logger("tensorboard", tmp_path, "train", config={"task": "x"})
    for step in range(3):
        log_scalars(logger, {"loss": 1.0 / (step + 1)}, step=step)
    close_logger(logger)
    events = list((tmp_path / "train").glob("events.out.tfevents.*"))
    assert len(events) == 1
    got = _tb_scalars(tmp_path / "train")["loss"]
    assert [s for s, _ in got] == [0, 1, 2] and got[2][1] == pytest.approx(1 / 3)


def test_wandb_logger_writes_an_offline_run_folder(tmp_path, monkeypatch):
    monkeypatch.setenv("WANDB_SILENT", "true")
    logger = make_logger("wandb", tmp_path, "train", config={"seed": 3})
    log_scalars(logger, {"loss": 0.5}, step=1)
    close_logger(logger)
    runs = list((tmp_path / "wandb").glob("offline-run-*"))
    assert len(runs) == 1, list(tmp_path.rglob("*"))
    data = list(runs[0].glob("run-*.wandb"))
    assert len(data) == 1 and data[0].stat().st_size > 0


def test_unknown_logger_is_one_clear_error(tmp_path):
    with pytest.raises(ValueError, match="choose one of csv, tensorboard, wandb, none"):
        make_logger("mlflo", tmp_path, "train")
    assert make_logger("none", tmp_path, "train") is None


@pytest.mark.parametrize("recipe", ["colaflow_offline", "evaluate", "collect_demos", "deploy"])
def test_every_recipe_config_has_a_logger_choice(recipe):
    cfg = OmegaConf.load(ROOT / "recipes" / "configs" / f"{recipe}.yaml")
    assert cfg.logger in ("csv", "none")


def test_evaluate_recipe_logs_to_tensorboard(tmp_path):
    from conftest import load_script

    run = load_script("recipes/evaluate.py").run

    cfg = OmegaConf.load(ROOT / "recipes/configs/evaluate.yaml")
    del cfg["hydra"]
    cfg = OmegaConf.merge(cfg, OmegaConf.from_dotlist([
        "policy=expert", "task=metaworld/reach-v3", "episodes=1", "env.episode_len=20", f"out_dir={tmp_path}",
        "eval.latency_calls=2", "eval.latency_warmup=1", "eval.pcd_steps=1", "eval.plots=false",
        "eval.progress=false", "logger=tensorboard"]))
    results = run(cfg)
    got = _tb_scalars(tmp_path / "logs" / "eval")
    assert got["eval/success_rate"][0][1] == pytest.approx(results["aggregated"]["success_rate"])
