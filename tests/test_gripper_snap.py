"""``executor.snap_gripper``: each gripper dimension executed at the nearer of its two demonstrated levels."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModuleBase

import colaflow
from colaflow import keys
from colaflow.io.checkpoint import load_checkpoint
from colaflow.runtime.executor import chunk_executor
from colaflow.runtime.gripper_snap import GripperSnap, gripper_snap
from colaflow.runtime.inference_config import ExecutorConfig, check_settings


class RampChunks(TensorDictModuleBase):
    """Chunks whose gripper (dim 3) ramps from -1 to 0.6 over the 16 steps and whose arm dims are 0.1 x step."""

    in_keys, out_keys = ["obs"], [keys.ACTION_CHUNK]

    def forward(self, td):
        steps = torch.arange(16, dtype=torch.float32)
        chunk = torch.stack([0.01 * steps, 0.02 * steps, -0.01 * steps, -1 + 1.6 * steps / 15], -1)
        td.set(keys.ACTION_CHUNK, chunk.expand(*td.batch_size, 16, 4).clone())
        return td


def _actions(executor, steps: int = 12) -> torch.Tensor:
    out = []
    for t in range(steps):
        td = TensorDict({"obs": torch.zeros(2, 1), keys.IS_INIT: torch.full((2, 1), t == 0)}, batch_size=[2])
        out.append(executor(td).get(keys.ACTION))
    return torch.stack(out)


def test_the_gripper_goes_to_the_nearer_level_and_the_arm_passes_unchanged():
    snap = GripperSnap(4, [3], [-1.0], [0.6])
    action = torch.tensor([[0.3, -0.2, 0.1, -1.0], [0.3, -0.2, 0.1, -0.25], [0.3, -0.2, 0.1, -0.15],
                           [0.3, -0.2, 0.1, 0.3], [0.3, -0.2, 0.1, 0.9]])
    got = snap(action)
    assert got[:, 3].tolist() == pytest.approx([-1.0, -1.0, 0.6, 0.6, 0.6])  # the midpoint is -0.2
    assert torch.equal(got[:, :3], action[:, :3])
    assert GripperSnap.from_spec(4, snap.spec()).spec() == {"dims": [3], "low": [-1.0], "high": pytest.approx([0.6])}
    held = GripperSnap(4, [3], [1.0], [1.0])(action)  # a gripper the demonstrations never moved: its one level
    assert held[:, 3].tolist() == [1.0] * 5


@pytest.mark.parametrize("bad", [dict(dims=[4], low=[-1.0], high=[1.0]), dict(dims=[3], low=[1.0], high=[-1.0]),
                                 dict(dims=[3], low=[float("nan")], high=[1.0]), dict(dims=[], low=[], high=[])])
def test_levels_that_cannot_be_snapped_to_are_refused(bad):
    with pytest.raises(ValueError, match="GripperSnap needs"):
        GripperSnap(4, bad["dims"], bad["low"], bad["high"])
    with pytest.raises(ValueError, match="snap_gripper='yes' must be true or false"):
        check_settings({"snap_gripper": "yes"})


@pytest.mark.parametrize("executor", [ExecutorConfig(1, 0.0, snap_gripper=True), ExecutorConfig(8, None, snap_gripper=True)],
                         ids=["ensemble", "open-loop"])
def test_both_executors_execute_only_the_two_levels_and_the_same_arm_actions(executor):
    snap = GripperSnap(4, [3], [-1.0], [0.6])
    plain = _actions(chunk_executor(RampChunks(), 16, ExecutorConfig(executor.replan_interval, executor.temporal_ensemble)))
    snapped = _actions(chunk_executor(RampChunks(), 16, executor, snap=snap))
    assert torch.equal(snapped[..., :3], plain[..., :3])
    assert set(snapped[..., 3].flatten().tolist()) <= {-1.0, torch.tensor(0.6).item()}
    assert ((plain[..., 3] > -1) & (plain[..., 3] < 0.6)).any()  # the unsnapped executor issued levels in between
    assert torch.equal(snapped[..., 3] > -1, plain[..., 3] >= -0.2)  # it closes where the executed value crosses the midpoint
    with pytest.raises(ValueError, match="snap_gripper=false"):
        chunk_executor(RampChunks(), 16, ExecutorConfig(1, 0.0), snap=snap)


def test_a_trained_checkpoint_snaps_to_its_datasets_levels(tiny_checkpoint):
    method, _, _ = load_checkpoint(tiny_checkpoint)
    lo, hi = method.normalizer.stats(keys.ACTION)
    snap = gripper_snap(method, True)
    assert snap.dims == (3,) and snap.spec()["low"] == [float(lo.reshape(-1)[3])]
    assert snap.spec()["high"] == [float(hi.reshape(-1)[3])]
    assert gripper_snap(method, False) is None
    policy = colaflow.load_policy(tiny_checkpoint, snap_gripper=True)
    assert policy.snap is not None and colaflow.load_policy(tiny_checkpoint).snap is None
