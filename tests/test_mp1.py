"""MP1 (MeanFlow over raw chunks, one network evaluation) and the dispersive loss, on real door-open data."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch
from conftest import TASK, TINY_COLAFLOW, train_tiny

from colaflow import keys
from colaflow.modules.unet1d import ConditionalUnet1D
from colaflow.objectives.dispersive_loss import DispersiveLoss, dispersive
from colaflow.objectives.loss_module import loss_input
from colaflow.training.config_schema import compose_method_config

CONFIGS = Path(__file__).resolve().parents[1] / "recipes" / "configs"
TINY_MP1 = {**compose_method_config("mp1", CONFIGS), "down_dims": [16, 32], "diffusion_step_embed_dim": 16}


def _reset_obs():
    import envs

    env = envs.make_env(TASK, n_obs_steps=2, episode_len=4)
    env.set_seed(0)
    obs = env.reset()
    env.close()
    return obs


def test_mp1_loads_from_a_checkpoint_and_predicts_with_one_network_evaluation(tiny_dataset, tmp_path):
    import colaflow
    from colaflow.io.checkpoint import load_checkpoint

    ckpt = train_tiny(tiny_dataset, tmp_path / "run" / "checkpoint", TINY_MP1, steps=3)
    method, cfg, _ = load_checkpoint(ckpt)
    assert cfg["method"]["id"] == "mp1" and method.flow.mean_flow.fm_fraction == 0.5
    assert method.flow.velocity.unet.interval_encoder is not None  # the second time embedding was saved
    policy = colaflow.load_policy(ckpt, seed=0)
    unet = next(m for m in policy.modules() if isinstance(m, ConditionalUnet1D))
    calls = []
    unet.register_forward_hook(lambda *_: calls.append(1))
    obs = _reset_obs()
    with torch.no_grad():
        chunk = policy.chunk_policy(obs.unsqueeze(0).copy()).get(keys.ACTION_CHUNK)
    assert len(calls) == 1  # one network evaluation per chunk
    assert chunk.shape == (1, 16, 4) and torch.isfinite(chunk).all()
    again = method.predict_chunk(obs.unsqueeze(0).select(*method.obs_keys), torch.Generator().manual_seed(0))
    assert torch.allclose(chunk, again.clamp(-1, 1), atol=1e-6)  # the normal API (clipped to the action box) agrees
    with pytest.raises(ValueError, match="has no sample_steps option"):
        colaflow.load_policy(ckpt, sample_steps=2)


@pytest.fixture(scope="module")
def batch(tiny_dataset):
    from colaflow.data.dataset import DemoDataset
    from colaflow.data.windows import WindowIndex, minmax_stats

    frames = DemoDataset(tiny_dataset).frames
    stats = minmax_stats(frames, [keys.AGENT_POS, keys.ACTION, keys.POINT_CLOUD])
    windows = WindowIndex(frames, [keys.AGENT_POS, keys.POINT_CLOUD], 2, 16)
    return stats, windows.get(torch.linspace(0, len(windows) - 1, 8).long())


def _mp1(stats, **options):
    from colaflow.modules.normalizer import MinMaxNormalizer
    from colaflow.policies.base import ShapeMeta
    from colaflow.policies.registry import build_method

    torch.manual_seed(0)
    return build_method({**TINY_MP1, **options}, ShapeMeta(action_dim=4, agent_pos_dim=9, n_obs_steps=2),
                        MinMaxNormalizer(stats))


def test_mp1_losses_guidance_and_switches(batch):
    stats, b = batch
    m = _mp1(stats)
    terms = m.compute_loss("main", b)
    assert set(terms) == {"loss_meanflow", "loss_dispersive"} and all(torch.isfinite(v) for v in terms.values())
    assert -math.log(8) - 1e-5 <= terms["loss_dispersive"] / 0.5 <= 0  # log mean exp over 8 x 8 pairs
    assert set(_mp1(stats, dispersive_weight=0.0).compute_loss("main", b)) == {"loss_meanflow"}
    guided = _mp1(stats, cfg_scale=2.0)
    opt = torch.optim.Adam(guided.parameters(), lr=1e-3)
    for _ in range(3):
        loss = sum(guided.compute_loss("main", b).values())
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert torch.isfinite(loss) and torch.isfinite(guided.predict_chunk(b[:2].select(*guided.obs_keys))).all()
    with pytest.raises(ValueError, match="cfg_scale must be > 0"):
        _mp1(stats, cfg_scale=0.0)
    with pytest.raises(ValueError, match="fm_fraction must lie in"):
        _mp1(stats, fm_fraction=2.0)


def test_dispersive_loss_value_and_gradient():
    same = torch.ones(5, 3)
    assert dispersive(same, 0.5).abs() < 1e-6  # all embeddings equal: log 1
    z = torch.tensor([[0.0, 0.0], [1.0, 1.0]], requires_grad=True)
    expected = math.log((2 + 2 * math.exp(-(2 / 2) / 0.5)) / 4)  # squared distance 2 over 2 features
    val = dispersive(z, 0.5)
    assert val.item() == pytest.approx(expected, rel=1e-6)
    val.backward()
    assert (z.grad[0] > 0).all() and (z.grad[1] < 0).all()  # descending it moves the two points apart
    td = loss_input(torch.zeros(2, 1), {"a": z.detach()[:, :1], "b": z.detach()[:, 1:], "c": torch.zeros(2, 7)})
    two = DispersiveLoss(2.0, 0.5, names=("a", "b"))(td)["loss_dispersive"]
    assert two.item() == pytest.approx(2 * expected, rel=1e-6)  # the named features only, weighted
    with pytest.raises(ValueError, match="dispersive weight must be > 0"):
        DispersiveLoss(0.0, 0.5)


def test_colaflow_dispersive_switch_adds_a_term_that_reaches_the_encoder(tiny_dataset, tmp_path, batch):
    from colaflow.io.checkpoint import load_checkpoint

    stats, b = batch
    cfg = {**TINY_COLAFLOW, "dispersive_weight": 0.1}
    method, _, _ = load_checkpoint(train_tiny(tiny_dataset, tmp_path / "ckpt", cfg, steps=2))
    method.train()
    terms = method.flow_loss_terms(b)
    assert set(terms) >= {"loss_dispersive"} and torch.isfinite(terms["loss_dispersive"])
    terms["loss_dispersive"].backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in method.pcd_encoder.parameters())
    assert all(p.grad is None for p in method.flow.parameters())  # the term reads the conditions only
