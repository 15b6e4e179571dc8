"""Typed configs: the run config and every method are Hydra structured configs, so a misspelt key fails at
composition in one line with the valid keys, and every method option is settable and shown."""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys

import pytest
from conftest import ROOT
from omegaconf import OmegaConf

from colaflow.errors import ConfigError
from colaflow.policies.registry import method_class, registry_id
from colaflow.runtime.inference_config import ExecutorConfig, SamplingConfig
from colaflow.training.config_schema import CONFIGS, check_command_line, check_schema, compose

METHOD_YAMLS = sorted(p.stem for p in (CONFIGS / "method").glob("*.yaml"))


@pytest.mark.parametrize("method_id", METHOD_YAMLS)
def test_every_method_yaml_composes_to_every_option_of_its_class(method_id):
    cfg = OmegaConf.to_container(compose("colaflow_offline", [f"method={method_id}"]).method, resolve=True)
    options = [f.name for f in dataclasses.fields(method_class(registry_id(cfg)).config_class)]
    assert list(cfg) == ["id", "variant_of", *options] and cfg["id"] == method_id
    assert OmegaConf.missing_keys(compose("colaflow_offline", [f"method={method_id}"])) == set()


def test_the_python_defaults_are_the_shipped_defaults():
    """``ExecutorConfig()``, ``SamplingConfig()`` and ``LatentFlowConfig()`` are what the main job runs."""
    from colaflow.policies.latent_flow import LatentFlowConfig

    cfg = compose("colaflow_offline")
    assert OmegaConf.to_container(cfg.executor) == dataclasses.asdict(ExecutorConfig()) == {
        "replan_interval": 1, "temporal_ensemble": 0.0, "snap_gripper": False}
    method = OmegaConf.to_container(cfg.method)
    assert {k: method[k] for k in dataclasses.asdict(SamplingConfig())} == dataclasses.asdict(SamplingConfig())
    flow = {f.name: getattr(LatentFlowConfig(), f.name) for f in dataclasses.fields(LatentFlowConfig)}
    assert {k: method[k] for k in flow if k != "wrist"} == {k: list(v) if isinstance(v, tuple) else v
                                                            for k, v in flow.items() if k != "wrist"}
    paper = compose("colaflow_offline", ["+preset=paper"]).executor
    assert (paper.replan_interval, paper.temporal_ensemble) == (8, None)


@pytest.mark.parametrize("argv, message", [
    (["train.lrr=1"], r"^train.lrr: train \(TrainSection\) has no key 'lrr' \(did you mean lr\?\); its keys: lr, "),
    (["method.latnet_dim=3"], r"^method.latnet_dim: method \(ColaFlowConfig\) has no key 'latnet_dim' \(did you mean "
                              r"latent_dim\?\); its keys: id, variant_of, sample_steps, "),
    (["++method.latnet_dim=3"], r"^method.latnet_dim: method 'colaflow_nowrist' \(ColaFlowConfig\) has no key"),
    (["+train.lrr=1"], r"^train.lrr: train has no key 'lrr'"),
    (["method=dp3", "method.latent_dim=4"], r"^method.latent_dim: method \(DP3Config\) has no key 'latent_dim'"),
    (["-m", "method=dp3,colaflow", "method.sample_steps=2"], r"method \(DP3Config\) has no key 'sample_steps'"),
    (["method.latent_dim=x"], r"^method.latent_dim=x: Value 'x' of type 'str' could not be converted to Integer$"),
    (["method=colaflw"], r"^method=colaflw: no such config; method is one of colaflow, colaflow_dp3enc, "),
    (["env.n_action_steps=4"], r"^env.n_action_steps is now executor.replan_interval$"),
    (["executor.replan_every=4"], r"^executor.replan_every: executor \(ExecutorConfig\) has no key 'replan_every'"),
])
def test_a_bad_key_fails_at_composition_in_one_line_with_the_valid_keys(argv, message):
    with pytest.raises(ConfigError, match=message) as err:
        check_command_line("colaflow_offline", argv)
    assert "\n" not in str(err.value)


def test_every_method_option_is_settable_without_a_plus():
    check_command_line("colaflow_offline", ["method.latent_dim=8", "method.sampler=euler", "executor.replan_interval=4",
                                            "+preset=paper", "method=colaflow_paper", "method.objective=flow_matching"])
    check_command_line("colaflow_offline", ["-m", "method=dp3,colaflow_nowrist", "seed=0,1", "task=adroit/door"])
    cfg = compose("colaflow_offline", ["method=vqflow", "method.codebook_size=32"])
    assert cfg.method.codebook_size == 32 and cfg.method.objective == "flow_matching"


def test_evaluate_takes_the_inference_settings_by_their_names():
    cfg = compose("evaluate", ["checkpoint=x", "executor.replan_interval=8", "executor.temporal_ensemble=null",
                               "sampling.sample_steps=4"])
    load = ROOT / "recipes" / "evaluate.py"
    assert load.exists()
    from conftest import load_script

    given = load_script("recipes/evaluate.py").given_settings(cfg)
    assert given == {"replan_interval": 8, "temporal_ensemble": None, "sample_steps": 4}  # the rest: the checkpoint's
    with pytest.raises(ConfigError, match=r"^replan_every is now executor.replan_interval$"):
        check_command_line("evaluate", ["checkpoint=x", "replan_every=8"])
    with pytest.raises(ConfigError, match=r"^sampling.sample_step: sampling \(SamplingOverrides\) has no key"):
        check_command_line("evaluate", ["checkpoint=x", "sampling.sample_step=4"])


def test_check_schema_refuses_keys_no_schema_has():
    cfg = OmegaConf.to_container(compose("colaflow_offline"), resolve=False)
    check_schema(cfg)
    cfg["method"]["vel_hiden_dim"] = 8
    with pytest.raises(ConfigError, match=r"method.vel_hiden_dim: .* \(did you mean vel_hidden_dim\?\)"):
        check_schema(cfg)


def test_the_recipe_stops_on_a_typo_in_one_line_before_anything_is_made(tmp_path):
    """A real process: exit 2, one line on stderr with the valid keys, no data or run folder created."""
    data, out = tmp_path / "data", tmp_path / "out"
    proc = subprocess.run([sys.executable, "recipes/colaflow_offline.py", "method.latnet_dim=3", f"data.dir={data}",
                           f"out={out}"], cwd=ROOT, capture_output=True, text=True, timeout=300,
                          env={**os.environ, "PYTHONPATH": str(ROOT), "PYTHONWARNINGS": "ignore"})
    assert proc.returncode == 2, proc.stderr[-2000:]
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert lines[-1].startswith("error: method.latnet_dim: method (ColaFlowConfig) has no key 'latnet_dim' (did you "
                                "mean latent_dim?); its keys: id, variant_of,")
    assert not data.exists() and not out.exists()
