"""A trained checkpoint as a drop-in TorchRL policy: env.rollout, a collector over a batched env."""

from __future__ import annotations

import pytest
import torch
from torchrl.collectors import Collector
from torchrl.envs import SerialEnv

import colaflow
import envs
from colaflow import keys
from colaflow.io.checkpoint import CheckpointError
from colaflow.runtime.temporal_ensemble import TemporalEnsembleExecutor


def test_load_policy_works_with_env_rollout(tiny_checkpoint):
    kwargs = colaflow.policy_env_kwargs(tiny_checkpoint)
    assert kwargs["n_obs_steps"] == 2 and kwargs["modalities"] == ("point_cloud",)
    env = envs.make_env(**kwargs, episode_len=20)
    policy = colaflow.load_policy(tiny_checkpoint, env=env)
    env.set_seed(0)
    with torch.no_grad():
        td = env.rollout(20, policy)
    assert td.shape == (20,)
    a = td.get(keys.ACTION)
    assert a.shape == (20, 4) and torch.isfinite(a).all()
    # actions come from 16-step chunks executed 8 at a time: 3 chunks for 20 steps
    assert len({tuple(r.flatten().tolist()) for r in td.get(keys.ACTION_CHUNK)}) == 3
    env.close()


def test_load_policy_works_with_a_collector_over_a_batched_env(tiny_checkpoint):
    kwargs = colaflow.policy_env_kwargs(tiny_checkpoint)
    env = SerialEnv(2, lambda: envs.make_env(**kwargs, episode_len=12))
    policy = colaflow.load_policy(tiny_checkpoint)
    collector = Collector(env, policy, frames_per_batch=24, total_frames=24)
    batch = next(iter(collector))
    collector.shutdown()
    assert batch.get(keys.ACTION).shape[-1] == 4 and batch.numel() == 24
    assert torch.isfinite(batch.get(keys.ACTION)).all()


def test_load_policy_takes_a_batched_env_started_or_not_and_a_collector_runs_over_it(tiny_checkpoint):
    """``load_policy(ckpt, env=SerialEnv/ParallelEnv)``, started or not; a Collector over either batched env (2 envs,
    8 steps, one reset each) executes what each env alone gets from the same (noise-free) policy, step for step."""
    import functools

    from torchrl.envs import ParallelEnv

    kwargs = colaflow.policy_env_kwargs(tiny_checkpoint)
    make = functools.partial(envs.make_env, **kwargs, episode_len=6)
    serial = SerialEnv(2, make, create_env_kwargs=[{"seed": 3}, {"seed": 4}])
    policy = colaflow.load_policy(tiny_checkpoint, env=serial, noise_scale=0.0)  # not started
    collector = Collector(serial, policy, frames_per_batch=16, total_frames=16)
    batch = next(iter(collector))
    collector.shutdown()
    assert batch.shape == (2, 8) and int(batch.get(("next", keys.DONE)).sum()) == 2
    for row, seed in enumerate((3, 4)):
        env = make(seed=seed)
        with torch.no_grad():
            ref = env.rollout(8, colaflow.load_policy(tiny_checkpoint, noise_scale=0.0), break_when_any_done=False)
        env.close()
        assert torch.allclose(batch[row].get(keys.ACTION), ref.get(keys.ACTION), atol=1e-5), row
    assert not torch.allclose(batch[0].get(keys.POINT_CLOUD), batch[1].get(keys.POINT_CLOUD))  # two scenes
    assert not torch.allclose(batch[0, :5].get(keys.ACTION), batch[0, 1:6].get(keys.ACTION))  # the chunk's steps
    started = SerialEnv(2, make)
    started.start()
    assert isinstance(colaflow.load_policy(tiny_checkpoint, env=started), torch.nn.Module)
    started.close()
    parallel = ParallelEnv(2, make, create_env_kwargs=[{"seed": 3}, {"seed": 4}])  # not started: no workers yet
    policy = colaflow.load_policy(tiny_checkpoint, env=parallel, noise_scale=0.0)
    collector = Collector(parallel, policy, frames_per_batch=16, total_frames=16)  # the envs in worker processes
    in_workers = next(iter(collector))
    collector.shutdown()
    assert in_workers.shape == (2, 8)
    assert torch.allclose(in_workers.get(keys.ACTION), batch.get(keys.ACTION), atol=1e-5)
    focused = ParallelEnv(2, functools.partial(make, focus_points=64))  # the checks read the workers' env
    with pytest.raises(CheckpointError, match="trained on clouds with focus"):
        colaflow.load_policy(tiny_checkpoint, env=focused)


def test_the_temporal_ensemble_runs_in_a_torchrl_collector(tiny_checkpoint):
    """The ensembling executor is a drop-in TorchRL policy too: a Collector over a batched env with resets."""
    kwargs = colaflow.policy_env_kwargs(tiny_checkpoint)
    env = SerialEnv(2, lambda: envs.make_env(**kwargs, episode_len=10))
    policy = colaflow.load_policy(tiny_checkpoint, replan_interval=1, temporal_ensemble=0.01)
    collector = Collector(env, policy, frames_per_batch=24, total_frames=24)
    batch = next(iter(collector))
    collector.shutdown()
    assert batch.get(keys.ACTION).shape == (2, 12, 4) and torch.isfinite(batch.get(keys.ACTION)).all()
    assert (batch.get(keys.ACTION).abs() <= 1).all()  # a mean of clipped chunks stays inside the action box


def test_load_policy_refuses_a_checkpoint_for_another_action_size(tiny_checkpoint):
    env = envs.make_env("adroit/door", modalities=(), episode_len=5)
    with pytest.raises(CheckpointError, match="4-dim actions but the env takes"):
        colaflow.load_policy(tiny_checkpoint, env=env)
    env.close()


def test_sample_steps_reaches_the_flow_sampler(tiny_checkpoint):
    from colaflow.runtime.stages import ConsistencyFlowSample

    policy = colaflow.load_policy(tiny_checkpoint, sample_steps=3)
    samplers = [m for m in policy.chunk_policy.module if isinstance(m, ConsistencyFlowSample)]
    assert len(samplers) == 1 and samplers[0].sample_steps == 3


def reset_observation(checkpoint):
    """A seeded reset of the checkpoint's env (its task, frames and modalities)."""
    env = envs.make_env(**colaflow.policy_env_kwargs(checkpoint), episode_len=4)
    env.set_seed(0)
    obs = env.reset()
    env.close()
    return obs


def chunk_of(checkpoint, obs, **options):
    """The chunk the loaded policy's chunk stage predicts for ``obs`` (``options``: ``load_policy``'s)."""
    policy = colaflow.load_policy(checkpoint, **options)
    with torch.no_grad():
        return policy.chunk_policy(obs.unsqueeze(0).copy()).get(keys.ACTION_CHUNK)


def test_sampler_reaches_the_flow_and_only_changes_multi_step_chunks(tiny_checkpoint):
    obs = reset_observation(tiny_checkpoint)

    def chunk(**options):
        return chunk_of(tiny_checkpoint, obs, seed=3, **options)

    # one step is f(0, z0) for both samplers; with 3 steps Euler integrates the velocity instead of re-noising
    assert torch.equal(chunk(sample_steps=1, sampler="euler"), chunk(sample_steps=1, sampler="consistency"))
    euler, renoise = chunk(sample_steps=3, sampler="euler"), chunk(sample_steps=3, sampler="consistency")
    assert torch.isfinite(euler).all() and not torch.allclose(euler, renoise)
    with pytest.raises(ValueError, match="sampler='heun' must be one of consistency, euler"):
        colaflow.load_policy(tiny_checkpoint, sampler="heun")
    with pytest.raises(ValueError, match=r"sample_steps=0 must be an integer >= 1 \(flow evaluations per chunk\)"):
        colaflow.load_policy(tiny_checkpoint, sample_steps=0)


def test_noise_scale_zero_makes_the_chunk_a_function_of_the_observation(tiny_checkpoint):
    obs = reset_observation(tiny_checkpoint)

    def chunks(**options):
        return [chunk_of(tiny_checkpoint, obs, seed=seed, **options) for seed in (1, 2)]

    a, b = chunks()
    assert not torch.allclose(a, b)  # the paper's sampler: another noise seed, another chunk
    a, b = chunks(noise_scale=0.0)
    assert torch.equal(a, b)
    with pytest.raises(ValueError, match="noise_scale=-1.0 must be a number >= 0"):
        colaflow.load_policy(tiny_checkpoint, noise_scale=-1.0)


def test_an_env_cropping_its_cloud_otherwise_than_training_is_refused(tiny_checkpoint, tmp_path):
    import json
    import shutil

    kwargs = colaflow.policy_env_kwargs(tiny_checkpoint)
    meta = json.loads((tiny_checkpoint / "meta.json").read_text())
    lo, hi = meta["point_cloud_crop"]  # recorded from the dataset at training
    raised = envs.make_env(**kwargs, crop_min=(lo[0], lo[1], 0.2), crop_max=tuple(hi))
    with pytest.raises(CheckpointError, match="trained on clouds cropped to"):
        colaflow.load_policy(tiny_checkpoint, env=raised)
    # a checkpoint from before the box was recorded is judged by its cloud statistics
    old = tmp_path / "old"
    shutil.copytree(tiny_checkpoint, old)
    (old / "meta.json").write_text(json.dumps({k: v for k, v in meta.items() if k != "point_cloud_crop"}))
    with pytest.raises(CheckpointError, match="trained on clouds spanning"):
        colaflow.load_policy(old, env=raised)
    raised.close()
    same = envs.make_env(**kwargs)
    colaflow.load_policy(old, env=same)  # the box it was trained in
    same.close()


def test_a_checkpoint_executes_the_chunks_as_its_run_config_said(tiny_dataset, tmp_path):
    """The run config's ``executor`` section reaches the checkpoint (``meta.json`` and ``config.yaml``) and the
    loaded policy executes that way; ``load_policy``'s ``replan_interval`` / ``temporal_ensemble`` replace it.
    Without an executor section a run records ``ExecutorConfig()``, the shipped default."""
    import json

    from conftest import TASK, TINY_COLAFLOW

    from colaflow.io.checkpoint import read_config
    from colaflow.runtime.inference_config import ExecutorConfig
    from colaflow.training.setup import build_run
    from colaflow.training.trainer import TrainConfig, fit

    def train(ckpt, executor=None):
        torch.manual_seed(0)
        run = build_run(TINY_COLAFLOW, tiny_dataset, n_obs_steps=2)
        run_cfg = {"task": TASK, "method": TINY_COLAFLOW, "seed": 0, "env": {"n_obs_steps": 2}}
        fit(run.method, run.train, TrainConfig(steps={s: 1 for s in run.method.stages}, batch_size=4), ckpt,
            {**run_cfg, **({"executor": executor} if executor else {})}, run.meta, progress=False)
        return ckpt

    ckpt = train(tmp_path / "checkpoint", {"replan_interval": 4, "temporal_ensemble": None})
    assert json.loads((ckpt / "meta.json").read_text())["executor"] == {"replan_interval": 4, "temporal_ensemble": None,
                                                                         "snap_gripper": False}
    assert read_config(ckpt)["executor"] == {"replan_interval": 4, "temporal_ensemble": None, "snap_gripper": False}
    assert colaflow.load_policy(ckpt).replan_interval == 4
    assert not isinstance(colaflow.load_policy(ckpt), TemporalEnsembleExecutor)  # one chunk open loop
    assert colaflow.load_policy(ckpt, replan_interval=16).replan_interval == 16
    ens = colaflow.load_policy(ckpt, replan_interval=1, temporal_ensemble=0.01)  # ACT's temporal ensemble
    assert isinstance(ens, TemporalEnsembleExecutor) and ens.replan_interval == 1 and ens.temporal_ensemble == 0.01
    assert colaflow.load_policy(ckpt, temporal_ensemble=0).replan_interval == 4  # the checkpoint's schedule
    # without an executor section: the shipped default, the temporal ensemble re-planning every step
    ens_ckpt = train(tmp_path / "ens" / "checkpoint")
    assert ExecutorConfig() == ExecutorConfig(replan_interval=1, temporal_ensemble=0.0)
    loaded = colaflow.load_policy(ens_ckpt)
    assert isinstance(loaded, TemporalEnsembleExecutor) and loaded.replan_interval == 1 and loaded.temporal_ensemble == 0.0
    assert colaflow.load_policy(ens_ckpt, temporal_ensemble=-0.1).temporal_ensemble == -0.1
    paper = colaflow.load_policy(ens_ckpt, replan_interval=8, temporal_ensemble=None)  # the paper's executor
    assert not isinstance(paper, TemporalEnsembleExecutor) and paper.replan_interval == 8
    with pytest.raises(ValueError, match=r"temporal_ensemble=True must be a finite number \(ACT's weight"):
        colaflow.load_policy(ens_ckpt, temporal_ensemble=True)
    # coherence continues the executed chunk, which the ensemble does not keep: refused, the medoid is not
    with pytest.raises(ValueError, match="select='coherence' keeps the candidate continuing the chunk"):
        colaflow.load_policy(ens_ckpt, candidates=4)
    assert isinstance(colaflow.load_policy(ens_ckpt, candidates=4, select="mode"), TemporalEnsembleExecutor)
    assert colaflow.load_policy(ens_ckpt, candidates=4, temporal_ensemble=None).replan_interval == 1
    with pytest.raises(ValueError, match=r"replan_interval=0 must be an integer in \[1, 16\]"):
        colaflow.load_policy(ckpt, replan_interval=0)
    with pytest.raises(ValueError, match="replan_every is now replan_interval"):
        colaflow.load_policy(ckpt, replan_every=4)


class FixedCandidates(torch.nn.Module):
    """A stand-in for sampler + decoder: candidate ``i`` of each observation is the chunk ``chunks[i]``."""

    def __init__(self, chunks: torch.Tensor):
        super().__init__()
        self.chunks, self.calls = chunks, 0

    def forward(self, cond: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        n = self.chunks.shape[0]
        idx = torch.arange(cond.shape[0]) % n  # rows come repeated per observation: 0..n-1, 0..n-1, ...
        self.calls += 1
        return self.chunks[idx].reshape(cond.shape[0], 2, -1), self.chunks[idx]


def test_coherent_select_keeps_the_candidate_that_continues_the_executed_chunk():
    from tensordict import TensorDict
    from tensordict.nn import TensorDictModule

    from colaflow.modules.normalizer import MinMaxNormalizer
    from colaflow.runtime.chunk_select import ChunkSelect

    h, a = 16, 2
    norm = MinMaxNormalizer({keys.ACTION: (torch.full((a,), -2.0), torch.full((a,), 2.0))})  # unnormalised = 2 x normalised
    base = torch.linspace(-1, 1, h)[:, None].expand(h, a)
    cands = torch.stack([base + 0.3, base, base - 0.3, base.flip(0)])  # [4, H, A], normalised
    gen = FixedCandidates(cands)
    stage = ChunkSelect(TensorDictModule(gen, in_keys=["cond"], out_keys=[keys.LATENT, keys.ACTION_CHUNK_NORM]),
                           candidates=4, normalizer=norm, decay=0.9)
    prev = torch.cat([torch.zeros(8, a), base[:8]])  # its unexecuted half (steps 8..15) is candidate 1's first half
    td = TensorDict({"cond": torch.zeros(3, 5), keys.ACTION_CHUNK: 2 * prev.expand(3, h, a),
                     keys.CHUNK_COUNTER: torch.tensor([[8], [8], [16]], dtype=torch.int32),
                     keys.IS_INIT: torch.tensor([[False], [True], [False]])}, batch_size=[3])
    out = stage(td)
    chosen = out.get(keys.ACTION_CHUNK_NORM)
    torch.testing.assert_close(chosen[0], cands[1])  # continues the executed chunk
    torch.testing.assert_close(chosen[1], cands[0])  # a new episode: the cache is the last episode's
    torch.testing.assert_close(chosen[2], cands[0])  # nothing left unexecuted to continue
    assert out.get(keys.LATENT).shape == (3, 2, h * a // 2) and gen.calls == 1  # all candidates in one call
    # the weights decide between a candidate near on the next steps and one near later on
    near_now = torch.cat([base[:4], base[4:8] + 1.0, base[8:]])  # off by 1 on the 4 later overlapping steps
    near_later = torch.cat([base[:4] + 1.0, base[4:8], base[8:]])  # off by 1 on the 4 nearest
    s = stage.coherence(torch.stack([near_now, near_later])[None], prev[None], torch.tensor([8]))
    assert s[0, 0] < s[0, 1]
    flat = ChunkSelect(stage.generate, 4, norm, decay=1.0).coherence(
        torch.stack([near_now, near_later])[None], prev[None], torch.tensor([8]))
    torch.testing.assert_close(flat[0, 0], flat[0, 1])
    torch.testing.assert_close(flat[0, 0], torch.tensor(0.5 * 2**0.5))  # a 1.0 offset on both dims for 4 of 8 steps
    alone = stage(TensorDict({"cond": torch.zeros(2, 5)}, batch_size=[2]))  # a single call, no executor cache
    torch.testing.assert_close(alone.get(keys.ACTION_CHUNK_NORM), cands[[0, 0]])
    # mode: the medoid of the samples (candidate 1 sits between 0 and 2), on any call
    medoid = ChunkSelect(stage.generate, 4, norm, 0.9, *ChunkSelect.SELECTS["mode"])
    torch.testing.assert_close(medoid(td.clone()).get(keys.ACTION_CHUNK_NORM), cands[[1, 1, 1]])
    to_flipped = (base.flip(0) - base).norm(dim=-1).mean()
    torch.testing.assert_close(ChunkSelect.mode(cands[None])[0, 1], (2 * 0.3 * 2**0.5 + to_flipped) / 3)
    # both: coherence where a chunk is cached, the medoid where not
    prev_far = 2 * torch.cat([torch.zeros(8, a), base.flip(0)[:8]])  # its rest is candidate 3's first half
    both = ChunkSelect(stage.generate, 4, norm, 0.9, *ChunkSelect.SELECTS["both"])
    mixed = td.clone().set(keys.ACTION_CHUNK, prev_far.expand(3, h, a))
    torch.testing.assert_close(both(mixed).get(keys.ACTION_CHUNK_NORM), cands[[3, 1, 1]])
    with pytest.raises(ValueError, match="candidates must be a whole number >= 2"):
        ChunkSelect(stage.generate, 1, norm)
    with pytest.raises(ValueError, match="not both 0"):
        ChunkSelect(stage.generate, 4, norm, coherence_weight=0.0, mode_weight=0.0)


def test_candidates_reach_a_rollout_and_each_replan_keeps_the_most_coherent_chunk(tiny_checkpoint):
    """Through ``load_policy`` and TorchRL's chunk executor on a real env, every re-plan after the first step sees
    the cached chunk and its counter and keeps the candidate of lowest score."""
    from colaflow.runtime.chunk_select import ChunkSelect

    kwargs = colaflow.policy_env_kwargs(tiny_checkpoint)
    env = envs.make_env(**kwargs, episode_len=40)
    policy = colaflow.load_policy(tiny_checkpoint, env=env, seed=0, sample_steps=2, sampler="euler", candidates=6)
    stage = next(m for m in policy.modules() if isinstance(m, ChunkSelect))
    seen = []
    coherence = stage.coherence

    def record(cand, prev, taken):
        s = coherence(cand, prev, taken)
        seen.append((taken.clone(), s, cand))
        return s

    stage.coherence = record
    env.set_seed(0)
    with torch.no_grad():
        td = env.rollout(40, policy)
    assert len(seen) == 4  # re-plans at steps 8, 16, 24, 32; the first step has no cached chunk
    chunks, clip, norm = td.get(keys.ACTION_CHUNK), policy.chunk_policy.module[-1], stage.normalizer
    low, high = (norm.normalize(keys.ACTION, b) for b in (clip.low, clip.high))  # the spec's box, normalised
    picks = []
    for i, (taken, s, cand) in enumerate(seen):
        assert taken.tolist() == [8]
        executed = norm.normalize(keys.ACTION, chunks[8 * (i + 1)])  # the chunk cached at this re-plan
        torch.testing.assert_close(executed, cand[0, int(s.argmin())].clamp(low, high))
        picks.append(int(s.argmin()))
    assert len(set(picks)) > 1 or picks[0] != 0  # the choice is made, not always the first sample
    with pytest.raises(ValueError, match=r"candidates=0 must be an integer >= 1 \(chunks sampled per re-plan\)"):
        colaflow.load_policy(tiny_checkpoint, candidates=0)
    with pytest.raises(ValueError, match="select='best' must be one of coherence, mode, both"):
        colaflow.load_policy(tiny_checkpoint, candidates=4, select="best")
    medoid = colaflow.load_policy(tiny_checkpoint, candidates=4, select="mode")
    assert next(m for m in medoid.modules() if isinstance(m, ChunkSelect)).mode_weight == 1.0
    env.close()
