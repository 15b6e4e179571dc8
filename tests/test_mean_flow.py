"""MeanFlow (colaflow/modules/mean_flow.py): its total derivative, its target, a one-step toy that must
sample modes, and CoLA-Flow's latent flow trained with ``objective: meanflow`` on real data."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from conftest import TASK, TINY_COLAFLOW, train_tiny

from colaflow import keys
from colaflow.modules.consistency_flow import ConsistencyFlow
from colaflow.modules.mean_flow import MeanFlowObjective
from colaflow.modules.velocity_net import LatentVelocityNet

COND = {"local": 6, "center": 5, "state": 3}


def _conds(b: int, dtype=torch.float64) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(3)
    return {k: torch.randn(b, d, generator=g, dtype=dtype) for k, d in COND.items()}


def test_jvp_total_derivative_matches_finite_differences_through_c_in():
    """du/dtau along the path (tangents v, 1, 0) equals a central difference of the real net, c_in included."""
    torch.manual_seed(0)
    velocity = LatentVelocityNet(4, 4, COND, 16, 2, 8, film_hidden=8, film_zero_init=False, cond_input=True,
                                 interval_time=True)
    flow = ConsistencyFlow(velocity.double(), objective="meanflow")
    b, cond = 5, _conds(5)
    g = torch.Generator().manual_seed(1)
    x = torch.randn(b, 4, 4, generator=g, dtype=torch.float64)
    v = torch.randn(b, 4, 4, generator=g, dtype=torch.float64)
    tau = torch.tensor([0.05, 0.2, 0.4, 0.6, 0.9], dtype=torch.float64)
    s = torch.tensor([0.05, 0.7, 0.5, 1.0, 0.95], dtype=torch.float64)

    def u_fn(x_, tau_, s_):
        return flow.average_velocity(x_, tau_, s_, cond)

    u, du = MeanFlowObjective.total_derivative(u_fn, x, tau, s, v)
    h = 1e-6
    fd = (u_fn(x + h * v, tau + h, s) - u_fn(x - h * v, tau - h, s)) / (2 * h)
    assert torch.allclose(u, u_fn(x, tau, s), atol=1e-12)
    assert du.abs().max() > 1e-3  # a derivative that is not trivially zero
    assert torch.allclose(du, fd, rtol=1e-5, atol=1e-7), (du - fd).abs().max()
    # s is held fixed: the tangent in s is 0, so moving s alone changes the derivative's base point, not du
    grads = torch.autograd.grad(u.sum(), [p for p in flow.parameters()], allow_unused=True)
    assert any(gr is not None and gr.abs().sum() > 0 for gr in grads)  # u keeps its graph to the weights


def test_meanflow_target_is_zero_error_for_the_exact_average_velocity():
    """Data at one point a: the exact average velocity is (a - x) / (1 - tau) for every s; its loss is 0, and a
    velocity off by a constant is not."""
    a = torch.tensor([[0.7, -1.3]])
    mf = MeanFlowObjective(power=0.0)
    x1 = a.expand(256, 2)
    exact = mf.loss(lambda x, tau, s: (a - x) / (1 - tau)[:, None], x1, torch.Generator().manual_seed(0))
    off = mf.loss(lambda x, tau, s: (a - x) / (1 - tau)[:, None] + 0.1, x1, torch.Generator().manual_seed(0))
    assert exact["loss_meanflow"] < 1e-9
    assert off["loss_meanflow"] == pytest.approx(2 * 0.1 ** 2, rel=1e-4)  # ||0.1 * 1||^2 summed over 2 dims
    weighted = MeanFlowObjective().loss(lambda x, tau, s: (a - x) / (1 - tau)[:, None] + 0.1, x1,
                                        torch.Generator().manual_seed(0))
    assert weighted["loss_meanflow"] == pytest.approx(0.02 / (0.02 + 1e-3), rel=1e-4)  # sg(w) ||err||^2, p = 1


def test_meanflow_times_follow_the_paper():
    tau, s = MeanFlowObjective().sample_times(20000, torch.zeros(1), torch.Generator().manual_seed(0))
    assert ((0 < tau) & (tau <= s) & (s < 1)).all()
    assert (s == tau).float().mean().item() == pytest.approx(0.75, abs=0.015)  # 25 % of pairs with s != tau
    # logit-normal(-0.4, 1) in the paper's time (0 = data): 1 - s = the smaller of two draws, median below 0.5
    med_paper = torch.sigmoid(torch.tensor(-0.4)).item()
    single = 1 - tau[s == tau]  # with s = tau, 1 - tau is the larger of the two draws
    assert single.median().item() > med_paper and (1 - s[s != tau]).median().item() < med_paper
    with pytest.raises(ValueError, match="fm_fraction must lie in"):
        MeanFlowObjective(fm_fraction=1.5)


def _train_toy(objective: str, steps: int = 300, b: int = 128) -> torch.Tensor:
    """1-D data at -1 or +1 (equal odds, std 0.05) through the real token net; one-step samples."""
    torch.manual_seed(0)
    net = LatentVelocityNet(1, 1, {"c": 1}, 32, 1, 16, film_zero_init=False, interval_time=objective == "meanflow")
    flow = ConsistencyFlow(net, objective=objective)
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    g = torch.Generator().manual_seed(0)
    cond = torch.zeros(b, 1)
    for _ in range(steps):
        x1 = torch.randint(0, 2, (b,), generator=g) * 2.0 - 1 + 0.05 * torch.randn(b, generator=g)
        loss = sum(flow.loss(x1[:, None, None], cond, g).values())
        opt.zero_grad()
        loss.backward()
        opt.step()
    x0 = torch.randn(512, 1, 1, generator=torch.Generator().manual_seed(1))
    return flow.sample(x0, torch.zeros(512, 1), 1).flatten()


def test_one_step_meanflow_samples_the_modes_where_flow_matching_returns_the_mean():
    mf, fm = _train_toy("meanflow"), _train_toy("flow_matching")
    dist_mf = ((mf.abs() - 1).abs()).median()
    assert dist_mf < 0.35, dist_mf  # near +-1
    assert 0.3 < (mf > 0).float().mean() < 0.7  # both modes
    assert fm.abs().median() < 0.3  # flow matching's one step: the mean, 0


def meanflow_cfg() -> dict:
    return {**TINY_COLAFLOW, "objective": "meanflow", "cond_input": True, "film_zero_init": False}


def test_colaflow_with_meanflow_trains_saves_and_predicts_finite_chunks(tiny_dataset, tmp_path):
    import colaflow
    import envs
    from colaflow.io.checkpoint import load_checkpoint

    ckpt = train_tiny(tiny_dataset, tmp_path / "run" / "checkpoint", meanflow_cfg(), steps=3)
    method, cfg, _ = load_checkpoint(ckpt)
    assert cfg["method"]["objective"] == "meanflow" and method.flow.mean_flow is not None
    assert method.flow.velocity.interval is not None  # the second time input exists and was saved
    env = envs.make_env(TASK, n_obs_steps=2, episode_len=4)
    env.set_seed(0)
    obs = env.reset()
    env.close()
    policy = colaflow.load_policy(ckpt, seed=0)
    with torch.no_grad():
        chunk = policy.chunk_policy(obs.unsqueeze(0).copy()).get(keys.ACTION_CHUNK)
        three = colaflow.load_policy(ckpt, seed=0, sample_steps=3).chunk_policy(obs.unsqueeze(0).copy())
    assert chunk.shape == (1, 16, 4) and torch.isfinite(chunk).all()
    assert torch.isfinite(three.get(keys.ACTION_CHUNK)).all() and not torch.equal(three.get(keys.ACTION_CHUNK), chunk)
    terms = method.flow_loss_terms(_batch(tiny_dataset, method))
    assert set(terms) == {"loss_meanflow"} and torch.isfinite(terms["loss_meanflow"])


def _batch(dataset: Path, method):
    from colaflow.data.dataset import DemoDataset
    from colaflow.data.windows import WindowIndex

    frames = DemoDataset(dataset).frames
    return WindowIndex(frames, list(method.obs_keys), 2, 16).get(torch.arange(0, 40, 5))


def test_config_composes_the_meanflow_switch():
    from omegaconf import OmegaConf

    from colaflow.training.config_schema import compose  # registers the schemas the method yamls extend

    cfg = compose("colaflow_offline", ["method=colaflow_nowrist", "method.objective=meanflow",
                                       "method.meanflow_fm_fraction=0.5"])
    default = compose("colaflow_offline", ["method=colaflow_nowrist"])
    m, d = OmegaConf.to_container(cfg.method), OmegaConf.to_container(default.method)
    assert (m["objective"], m["meanflow_fm_fraction"], m["meanflow_power"]) == ("meanflow", 0.5, 1.0)
    assert d["objective"] == "flow_matching"
    from colaflow.policies.base import config_from_dict
    from colaflow.policies.colaflow import ColaFlowConfig

    with pytest.raises(ValueError, match="colaflow: meanflow c must be > 0"):
        config_from_dict(ColaFlowConfig, {**m, "meanflow_c": 0.0}).validate_flow("colaflow")
