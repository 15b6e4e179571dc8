"""CoLA-Flow networks, losses, stages, method and chunk executor (small dims, CPU, real MetaWorld scenes)."""

from __future__ import annotations

import functools
import logging
import math

import pytest
import torch
from conftest import CountingChunkPolicy
from tensordict import TensorDict
from tensordict.nn import TensorDictSequential
from torchrl.envs import ParallelEnv, SerialEnv

import envs
from colaflow import keys
from colaflow.modules.consistency_flow import ConsistencyFlow
from colaflow.modules.film import FiLM, HierarchicalFiLM
from colaflow.modules.latent_vae import LatentActionDecoder, LatentActionEncoder, reparameterize
from colaflow.modules.normalizer import MinMaxNormalizer
from colaflow.modules.pointcloud_encoder import PointCloudEncoder
from colaflow.modules.resnet import ResNet18Encoder
from colaflow.modules.velocity_net import LatentVelocityNet, TokenConv1d
from colaflow.objectives.consistency_flow_loss import ConsistencyFlowLoss
from colaflow.objectives.latent_action_loss import LatentActionLoss
from colaflow.objectives.loss_module import loss_input
from colaflow.policies.base import ShapeMeta, config_from_dict
from colaflow.policies.colaflow import ColaFlowConfig, ColaFlowMethod
from colaflow.policies.latent_flow import COND_KEYS
from colaflow.runtime.executor import ChunkExecutor
from colaflow.runtime.stages import (
    ConsistencyFlowSample,
    FiLMDecode,
    Normalize,
    ObservationCheck,
    PointCloudEncode,
    Unnormalize,
)
from colaflow.transforms.fps_group import FPSGroup

torch.set_num_threads(1)
TASK = "metaworld/reach-v3"
A, S, TO = 4, 9, 2
PAPER_FLOW = dict(objective="consistency", normalize_point_cloud=False, film_zero_init=True, cond_input=False)
"""The paper's flow (``latent_flow/paper.yaml``), which these module tests check term by term."""
SMALL = dict(latent_dim=4, enc_embed_dim=16, enc_hidden_dim=16, dec_hidden_dim=32, local_dim=16, center_dim=8,
             pcd_channels=16, vel_hidden_dim=32, vel_blocks=1, time_dim=16, n_groups=16, group_size=8,
             wrist=False, **PAPER_FLOW)


def make_normalizer(agent_lo=-1.0, agent_hi=1.0) -> MinMaxNormalizer:
    return MinMaxNormalizer({
        keys.AGENT_POS: (torch.full((S,), agent_lo), torch.full((S,), agent_hi)),
        "action": (-torch.ones(A), torch.ones(A)),
    })


def make_method(seed: int = 0, **opts) -> ColaFlowMethod:
    torch.manual_seed(seed)
    sm = ShapeMeta(action_dim=A, agent_pos_dim=S, n_obs_steps=TO)
    return ColaFlowMethod.from_config({"id": "colaflow", **SMALL, **opts}, sm, make_normalizer(-2.0, 2.0))


def synthetic_batch(b: int, seed: int = 0) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    t = torch.linspace(0, 1, 16)
    phase = torch.rand(b, 1, 1, generator=g) * 6.28
    chunk = 0.8 * torch.sin(2 * t[None, :, None] + phase + torch.arange(A) * 0.5)
    return TensorDict(
        agent_pos=torch.randn(b, TO, S, generator=g),
        point_cloud=torch.rand(b, TO, 512, 3, generator=g),
        action_chunk=chunk,
        action_is_pad=torch.zeros(b, 16, dtype=torch.bool),
        batch_size=[b],
    )


# --- modules ---------------------------------------------------------------------------------


def test_module_shapes_with_and_without_batch_dims():
    enc = PointCloudEncoder(n_obs_steps=TO, local_dim=32, center_dim=8, channels=16)
    f_l, f_c = enc(torch.randn(3, TO, 16, 8, 3), torch.randn(3, TO, 16, 3))
    assert f_l.shape == (3, 32) and f_c.shape == (3, 8)
    f_l1, f_c1 = enc(torch.randn(TO, 16, 8, 3), torch.randn(TO, 16, 3))
    assert f_l1.shape == (32,) and f_c1.shape == (8,)
    with pytest.raises(ValueError, match="frames"):
        enc(torch.randn(3, 3, 16, 8, 3), torch.randn(3, 3, 16, 3))

    venc = LatentActionEncoder(A, horizon=16, n_segments=4, latent_dim=5, embed_dim=8, hidden_dim=8)
    mean, std = venc(torch.randn(2, 16, A))
    assert mean.shape == std.shape == (2, 4, 5) and (std > 0).all()
    dec = LatentActionDecoder(A, latent_dim=5, segment_len=4, hidden_dim=16, cond_dim=7)
    assert dec(mean, torch.randn(2, 7)).shape == (2, 16, A)
    with pytest.raises(ValueError, match="conditioning"):
        dec(mean)
    assert LatentActionDecoder(A, latent_dim=5, hidden_dim=16)(mean[0]).shape == (16, A)

    net = LatentVelocityNet(5, 4, {"local": 32, "center": 8, "state": 18}, hidden_dim=16, n_blocks=2, time_dim=8)
    v = net(mean, torch.rand(2), {"local": torch.randn(2, 32), "center": torch.randn(2, 8), "state": torch.randn(2, 18)})
    assert v.shape == (2, 4, 5)
    with pytest.raises(KeyError, match="center"):
        net(mean, torch.rand(2), {"local": torch.randn(2, 32), "state": torch.randn(2, 18)})

    img = ResNet18Encoder(group_norm=True, out_dim=12)
    assert img(torch.randint(0, 255, (2, 3, 84, 84), dtype=torch.uint8)).shape == (2, 12)
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in img.modules())


def test_token_conv_is_a_same_padded_conv1d():
    tc = TokenConv1d(6, 3)
    conv = torch.nn.Conv1d(6, 6, 3, padding=1)
    with torch.no_grad():  # Linear on [h_{k-1}, h_k, h_{k+1}] <-> conv weight [out, in, tap]
        conv.weight.copy_(tc.linear.weight.reshape(6, 3, 6).permute(0, 2, 1))
        conv.bias.copy_(tc.linear.bias)
    h = torch.randn(2, 4, 6)
    torch.testing.assert_close(tc(h), conv(h.transpose(1, 2)).transpose(1, 2))


def test_hierarchical_film_is_identity_at_init_and_applies_local_before_center():
    torch.manual_seed(0)
    film = HierarchicalFiLM([5, 3], channels=6, hidden=8)
    h, f_l, f_c = torch.randn(2, 4, 6), torch.randn(2, 5), torch.randn(2, 3)
    torch.testing.assert_close(film(h, f_l, f_c), h)
    for p in film.parameters():
        torch.nn.init.normal_(p, std=0.5)
    g_l, b_l = film.stages[0].mlp(f_l).chunk(2, -1)
    g_c, b_c = film.stages[1].mlp(f_c).chunk(2, -1)
    h1 = (1 + g_l[:, None]) * h + b_l[:, None]
    expected = (1 + g_c[:, None]) * h1 + b_c[:, None]
    torch.testing.assert_close(film(h, f_l, f_c), expected)
    center_first = (1 + g_l[:, None]) * ((1 + g_c[:, None]) * h + b_c[:, None]) + b_l[:, None]
    assert (film(h, f_l, f_c) - center_first).abs().max() > 1e-2  # order matters
    assert torch.equal(film.modulate(h, film.scale_shifts([f_l, f_c], extra=1)), film(h, f_l, f_c))
    with pytest.raises(ValueError, match="expects 2"):
        film(h, f_l)


def test_film_broadcasts_over_tokens():
    film = FiLM(3, 4)
    with torch.no_grad():
        film.mlp[-1].bias.copy_(torch.tensor([1.0, 0, 0, 0, 0.5, 0, 0, 0]))  # gamma_0 = 2, beta_0 = 0.5
    out = film(torch.ones(2, 5, 4), torch.zeros(2, 3))
    torch.testing.assert_close(out[..., 0], torch.full((2, 5), 2.5))
    torch.testing.assert_close(out[..., 1:], torch.ones(2, 5, 3))


# --- losses ----------------------------------------------------------------------------------


def vae_td(pred, target, mean, std, is_pad=None) -> TensorDict:
    """The latent action loss's input TensorDict under its default keys."""
    td = TensorDict({keys.ACTION_CHUNK_RECON: pred, keys.ACTION_CHUNK_NORM: target, keys.LATENT_MEAN: mean,
                     keys.LATENT_STD: std}, batch_size=[pred.shape[0]])
    if is_pad is not None:
        td.set(keys.ACTION_IS_PAD, is_pad)
    return td


def test_latent_action_loss_terms_on_known_inputs():
    loss = LatentActionLoss(beta=0.1, smooth_weight=2.0)
    pred = torch.zeros(1, 4, 2)
    target = torch.zeros(1, 4, 2)
    target[0, 0] = 1.0  # error 1 on step 0 (2 dims)
    target[0, 3] = 3.0  # padded step: ignored
    is_pad = torch.tensor([[False, False, False, True]])
    mean = torch.tensor([[[1.0, 0.0]]])
    std = torch.tensor([[[1.0, math.e]]])
    terms = loss(vae_td(pred, target, mean, std, is_pad))
    assert set(terms.keys()) == {"loss_recon", "loss_kl", "loss_smooth"} == set(loss.out_keys)
    assert terms["loss_recon"].item() == pytest.approx(2.0 / 6.0)  # 2 unit errors over 3 valid steps x 2 dims
    kl = (0.5 * 1.0 + (0.5 * (math.e**2 - 1) - 1.0)) / 2  # KL(N(1,1)) = 0.5; KL(N(0,e^2)) = (e^2-1)/2 - 1
    assert terms["loss_kl"].item() == pytest.approx(0.1 * kl, rel=1e-5)
    assert terms["loss_smooth"].item() == 0.0
    ramp = torch.tensor([0.0, 1.0, 4.0, 9.0]).reshape(1, 4, 1)  # second difference 2 everywhere
    smooth = loss(vae_td(ramp, ramp, mean[..., :1], std[..., :1]))["loss_smooth"]
    assert smooth.item() == pytest.approx(2.0 * 4.0)


def test_tiny_vae_overfits_a_few_chunks():
    torch.manual_seed(0)
    batch = synthetic_batch(8)
    target = batch["action_chunk"]
    enc = LatentActionEncoder(A, 16, 4, latent_dim=4, embed_dim=32, hidden_dim=32)
    dec = LatentActionDecoder(A, latent_dim=4, segment_len=4, hidden_dim=64)
    loss = LatentActionLoss(beta=1e-4, smooth_weight=1e-3)
    opt = torch.optim.Adam([*enc.parameters(), *dec.parameters()], lr=3e-3)
    first = None
    for _ in range(300):
        mean, std = enc(target)
        terms = loss(vae_td(dec(reparameterize(mean, std)), target, mean, std))
        first = first if first is not None else terms["loss_recon"].item()
        opt.zero_grad()
        sum(terms.values()).backward()
        opt.step()
    with torch.no_grad():
        mse = (dec(enc(target)[0]) - target).square().mean().item()
    assert first > 0.1 and mse < 0.01


def test_a_prepared_condition_gives_the_velocity_and_the_samples_of_the_raw_one():
    """The sampler computes the FiLM scales and shifts once per chunk; every step must give the same values."""
    torch.manual_seed(0)
    cond_dims = {"local": 12, "center": 6, "state": 4}
    net = LatentVelocityNet(3, 4, cond_dims, hidden_dim=16, n_blocks=2, time_dim=8, film_hidden=8,
                            film_zero_init=False, cond_input=True)
    cond = {name: torch.randn(5, d) for name, d in cond_dims.items()}
    x, tau = torch.randn(5, 4, 3), torch.rand(5)
    prepared = net.prepare_condition(cond)
    assert torch.equal(net(x, tau, prepared), net(x, tau, cond))
    with pytest.raises(ValueError, match="5 rows, x 2"):
        net(x[:2], tau[:2], prepared)

    class Unprepared(torch.nn.Module):  # the same net, its condition recomputed at every call
        def __init__(self):
            super().__init__()
            self.net = net

        def forward(self, *args):
            return self.net(*args)

    for sampler in ConsistencyFlow.SAMPLERS:
        flow, reference = ConsistencyFlow(net, sampler=sampler), ConsistencyFlow(Unprepared(), sampler=sampler)
        z = flow.sample(x, cond, steps=4)
        assert torch.equal(z, reference.sample(x, cond, steps=4))
        assert not torch.equal(z, flow.sample(x, cond, steps=1))  # the steps do change the sample


def test_consistency_flow_one_step_samples_move_to_the_conditional_target():
    """Two modes selected by the condition: z = +2 (c = +1) or -2 (c = -1), plus noise 0.3."""
    torch.manual_seed(0)
    net = LatentVelocityNet(2, 4, {"c": 1}, hidden_dim=32, n_blocks=1, time_dim=16)
    flow = ConsistencyFlow(net)
    loss_fn = ConsistencyFlowLoss(flow)
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    for _ in range(300):
        c = torch.randint(0, 2, (64, 1)).float() * 2 - 1
        x1 = 2.0 * c[:, :, None].expand(64, 4, 2) + 0.3 * torch.randn(64, 4, 2)
        terms = loss_fn(loss_input(x1, {"c": c}))
        opt.zero_grad()
        sum(terms.values()).backward()
        opt.step()
    assert set(terms.keys()) == {"loss_flow", "loss_velocity"}
    z0 = torch.randn(256, 4, 2)
    for sign in (1.0, -1.0):
        z = flow.sample(z0, {"c": torch.full((256, 1), sign)})
        assert abs(z.mean().item() - 2 * sign) < 0.6, z.mean().item()  # from 0 (the noise mean) toward ±2
        assert z.std().item() < 1.0  # the base noise (std 1) was contracted toward the mode


# --- stages ----------------------------------------------------------------------------------


def test_observation_check_errors_name_the_key_and_the_fix():
    sm = ShapeMeta(action_dim=A, agent_pos_dim=S, n_obs_steps=TO)
    check = ObservationCheck.from_shape_meta(sm, [keys.AGENT_POS, keys.POINT_CLOUD])
    good = synthetic_batch(2).exclude(keys.ACTION_CHUNK, keys.ACTION_IS_PAD)
    check(good)
    check(good[0])  # unbatched
    with pytest.raises(KeyError, match="'point_cloud'.*DepthToPointCloud"):
        check(good.exclude(keys.POINT_CLOUD))
    bad = good.clone()
    bad[keys.AGENT_POS][0, 1, 2] = float("nan")
    with pytest.raises(ValueError, match="'agent_pos' contains 1 NaN/inf"):
        check(bad)
    wrong = good.clone().set(keys.POINT_CLOUD, torch.rand(2, TO, 100, 3))
    with pytest.raises(ValueError, match=r"expected shape \[2, 2, 512, 3\].*received \[2, 2, 100, 3\]"):
        check(wrong)
    with pytest.raises(ValueError, match="floating dtype"):
        check(good.clone().set(keys.AGENT_POS, torch.zeros(2, TO, S, dtype=torch.long)))


def test_chunk_policy_shapes_seeding_and_unbatched_input():
    m = make_method().eval()
    obs = synthetic_batch(3).exclude(keys.ACTION_CHUNK, keys.ACTION_IS_PAD)
    with torch.no_grad():
        out = m.chunk_policy(seed=0)(obs.copy())
        again = m.chunk_policy(seed=0)(obs.copy())
        other = m.chunk_policy(seed=1)(obs.copy())
        one = m.chunk_policy(seed=0)(obs[0].copy())
    assert out[keys.ACTION_CHUNK].shape == (3, 16, A) and out[keys.LATENT].shape == (3, 4, 4)
    assert set(out.keys()) == set(obs.keys()) | {keys.ACTION_CHUNK, keys.LATENT}  # intermediates are dropped
    torch.testing.assert_close(out[keys.ACTION_CHUNK], again[keys.ACTION_CHUNK], rtol=0, atol=0)
    assert (out[keys.LATENT] - other[keys.LATENT]).abs().max() > 1e-3
    assert one[keys.ACTION_CHUNK].shape == (16, A)
    # the unbatched call draws the first noise row of the batched one -> the same chunk
    torch.testing.assert_close(one[keys.ACTION_CHUNK], out[keys.ACTION_CHUNK][0], atol=1e-5, rtol=1e-5)
    assert keys.ACTION_CHUNK not in obs.keys() and keys.AGENT_POS_NORM not in obs.keys()  # input untouched


def test_hand_composed_sequence_matches_method_chunk_policy():
    m = make_method().eval()
    obs = synthetic_batch(2).exclude(keys.ACTION_CHUNK, keys.ACTION_IS_PAD)
    seq = TensorDictSequential(
        ObservationCheck.from_shape_meta(m.shape_meta, [keys.AGENT_POS, keys.POINT_CLOUD]),
        Normalize(m.normalizer, [keys.AGENT_POS], [keys.AGENT_POS_NORM]),
        FPSGroup(16, 8),
        PointCloudEncode(m.pcd_encoder),
        ConsistencyFlowSample(m.flow, (4, 4), COND_KEYS, m.standardizer, seed=5),
        FiLMDecode(m.decoder),
        Unnormalize(m.normalizer, [keys.ACTION_CHUNK_NORM], [keys.ACTION_CHUNK], ["action"]),
    )
    with torch.no_grad():
        a = seq(obs.copy())[keys.ACTION_CHUNK]
        b = m.chunk_policy(seed=5)(obs.copy())[keys.ACTION_CHUNK]
        c = m.predict_chunk(obs, generator=torch.Generator().manual_seed(5))
    torch.testing.assert_close(a, b, rtol=0, atol=0)
    torch.testing.assert_close(c, b, rtol=0, atol=0)


# --- method ----------------------------------------------------------------------------------


def test_config_validation_names_the_bad_value():
    sm = ShapeMeta(action_dim=A, agent_pos_dim=S)
    for opts, match in [
        ({"n_segments": 3}, "n_segments=3 must divide"),
        ({"beta": -1.0}, "beta is a loss weight"),
        ({"delta": 1.5}, "delta must lie in"),
        ({"pcd_encoder": "pointnet"}, "pcd_encoder must be"),
        ({"n_groups": 1024}, "cannot exceed"),
        ({"latent_dim": 0}, "latent_dim must be >= 1"),
        ({"laten_dim": 4}, "unknown option"),
        ({"sampler": "heun"}, "colaflow: sampler='heun' must be one of consistency, euler"),
    ]:
        with pytest.raises(ValueError, match=match):
            ColaFlowMethod.from_config({"id": "colaflow", **opts}, sm, make_normalizer())
    with pytest.raises(ValueError, match=r"colaflow: sample_steps=0 must be an integer >= 1"):
        ColaFlowConfig(sample_steps=0).validate(sm)
    assert config_from_dict(ColaFlowConfig, {"id": "colaflow", "beta": 0.5}).beta == 0.5


def test_state_dict_round_trip_restores_the_policy():
    m = make_method(seed=0).eval()
    m.begin_stage("flow", [synthetic_batch(8)])
    fresh = make_method(seed=1).eval()
    obs = synthetic_batch(2).exclude(keys.ACTION_CHUNK, keys.ACTION_IS_PAD)
    with torch.no_grad():
        ref = m.chunk_policy(seed=3)(obs.copy())[keys.ACTION_CHUNK]
        before = fresh.chunk_policy(seed=3)(obs.copy())[keys.ACTION_CHUNK]
        fresh.load_state_dict(m.state_dict())
        after = fresh.predict_chunk(obs, generator=torch.Generator().manual_seed(3))
    assert (ref - before).abs().max() > 1e-3
    torch.testing.assert_close(after, ref, rtol=0, atol=0)
    assert not any(k.startswith("_policy") for k in m.state_dict())  # stages do not duplicate weights


def test_two_stage_training_freezes_the_vae_and_scales_flow_targets():
    m = make_method()
    batches = [synthetic_batch(16, seed=i) for i in range(3)]
    opt = torch.optim.AdamW(m.stage_parameters("latent"), lr=3e-3)
    m.begin_stage("latent", batches)
    for i in range(20):
        terms = m.compute_loss("latent", batches[i % 3])
        opt.zero_grad()
        sum(terms.values()).backward()
        opt.step()
    assert set(terms) == {"loss_recon", "loss_kl", "loss_smooth"}
    with pytest.raises(RuntimeError, match="begin_stage"):
        m.compute_loss("flow", batches[0])
    vae_before = {k: v.clone() for k, v in m.encoder.state_dict().items()}
    m.begin_stage("flow", batches)
    assert not any(p.requires_grad for p in m.encoder.parameters())
    assert all(p.requires_grad for p in m.flow.parameters())
    assert "standardizer.mean" in m.state_dict() and bool(m.standardizer.fitted)
    with torch.no_grad():
        mu = torch.cat([m.encoder(m.normalizer.normalize("action", b["action_chunk"]))[0] for b in batches])
        scaled = m.standardizer.scale(mu)
    torch.testing.assert_close(scaled.mean(0), torch.zeros(4, 4), atol=1e-4, rtol=0)
    torch.testing.assert_close(scaled.std(0), torch.ones(4, 4), atol=1e-3, rtol=0)
    opt = torch.optim.AdamW(m.stage_parameters("flow"), lr=1e-3)
    flow_params = {id(p) for p in m.stage_parameters("flow")}
    assert not flow_params & {id(p) for p in m.encoder.parameters()}
    m.train()
    for i in range(3):
        terms = m.compute_loss("flow", batches[i])
        opt.zero_grad()
        sum(terms.values()).backward()
        opt.step()
    assert set(terms) == {"loss_flow", "loss_velocity"}
    for k, v in m.encoder.state_dict().items():
        torch.testing.assert_close(v, vae_before[k], rtol=0, atol=0)
    # the pre-grouped batch (replay-buffer FPSGroup) gives the same loss as grouping inside
    grouped = FPSGroup(16, 8)(batches[0].copy())
    torch.manual_seed(1)
    la = m.compute_loss("flow", batches[0])["loss_flow"]
    torch.manual_seed(1)
    lb = m.compute_loss("flow", grouped)["loss_flow"]
    torch.testing.assert_close(la, lb)
    with pytest.raises(ValueError, match="stages"):
        m.compute_loss("vae", batches[0])
    with pytest.raises(ValueError, match="'action_is_pad': expected dtype torch.bool"):
        m.compute_loss("latent", batches[0].clone().set(keys.ACTION_IS_PAD, torch.zeros(16, 16)))


def test_dp3_encoder_variant_feeds_one_feature_to_both_film_stages():
    m = make_method(pcd_encoder="dp3").eval()
    obs = synthetic_batch(2).exclude(keys.ACTION_CHUNK, keys.ACTION_IS_PAD)
    with torch.no_grad():
        out = m.chunk_policy(seed=0)(obs.copy())
        f_l, f_c = m.pcd_encoder(obs[keys.POINT_CLOUD])
    assert out[keys.ACTION_CHUNK].shape == (2, 16, A)
    assert f_l is f_c and f_l.shape == (2, 16)
    assert "pcd_encoder.encoder.mlp.0.weight" in m.state_dict()


def test_resnet_weights_local_file_and_missing_imagenet(tmp_path, caplog, monkeypatch):
    from safetensors.torch import save_file
    from torchvision.models import resnet18

    monkeypatch.setattr(torch.hub, "get_dir", lambda: str(tmp_path / "hub"))
    monkeypatch.setattr("colaflow.modules.resnet._warned_missing", False)
    with caplog.at_level(logging.WARNING, logger="colaflow.modules.resnet"):
        ResNet18Encoder("imagenet")
        ResNet18Encoder("imagenet")
    lines = [r.getMessage() for r in caplog.records if "ImageNet weights" in r.getMessage()]
    assert len(lines) == 1 and "not found locally" in lines[0] and "random init" in lines[0]
    ref = resnet18()
    state = {k: v.contiguous() for k, v in ref.state_dict().items()}
    save_file(state, str(tmp_path / "r18.safetensors"))
    torch.save(state, tmp_path / "r18.pth")
    for name in ("r18.safetensors", "r18.pth"):
        enc = ResNet18Encoder(tmp_path / name)
        torch.testing.assert_close(enc.net.conv1.weight, ref.conv1.weight)
    with pytest.raises(FileNotFoundError):
        ResNet18Encoder(tmp_path / "nope.safetensors")


def test_wrist_method_conditions_the_decoder_on_the_wrist_image():
    m = make_method(wrist=True, wrist_weights=None, wrist_feature_dim=8).eval()
    obs = synthetic_batch(2).exclude(keys.ACTION_CHUNK, keys.ACTION_IS_PAD)
    obs.set(keys.WRIST_IMAGE, torch.randint(0, 255, (2, TO, 3, 84, 84), dtype=torch.uint8))
    for film in m.decoder.films:  # make the (identity-initialised) wrist FiLM active
        torch.nn.init.normal_(film.mlp[-1].weight, std=0.1)
    with torch.no_grad():
        a = m.chunk_policy(seed=0)(obs.copy())[keys.ACTION_CHUNK]
        obs2 = obs.clone()
        obs2[keys.WRIST_IMAGE][:, -1] = 255 - obs2[keys.WRIST_IMAGE][:, -1]
        b = m.chunk_policy(seed=0)(obs2)[keys.ACTION_CHUNK]
    assert a.shape == (2, 16, A) and (a - b).abs().max() > 1e-4
    with pytest.raises(KeyError, match="wrist_image"):
        m.predict_chunk(obs.exclude(keys.WRIST_IMAGE))
    terms = m.compute_loss("latent", synthetic_batch(2).set(keys.WRIST_IMAGE, obs[keys.WRIST_IMAGE]))
    assert torch.isfinite(sum(terms.values()))


# --- executor on a real MetaWorld env --------------------------------------------------------


def state_env(episode_len=40):
    return envs.make_env(TASK, seed=0, n_obs_steps=TO, config=envs.EnvConfig.state_only(episode_len=episode_len))


def test_chunk_executor_replans_every_8_steps_on_unbatched_and_batched_envs():
    pol = CountingChunkPolicy()
    ex = ChunkExecutor(pol)
    assert ex.chunk_policy is pol
    env = state_env()
    r = env.rollout(20, policy=ex)
    assert r.batch_size == (20,) and pol.calls == 3  # steps 0, 8, 16
    torch.testing.assert_close(r["action"][:, 0], (torch.arange(20) % 8) / 100)
    torch.testing.assert_close(r["action"][:, 1], (torch.arange(20) // 8 + 1) / 100)
    # a reset (episode of 12 steps) replans at once: chunks at steps 0, 8, 12, 20
    pol.calls = 0
    short = state_env(episode_len=12)
    r = short.rollout(24, policy=ex, break_when_any_done=False)
    assert pol.calls == 4
    torch.testing.assert_close(r["action"][:, 0] * 100, torch.tensor([*range(8), *range(4)] * 2).float())
    env.close()
    short.close()
    # batched env; env 0 resets after 12 steps and replans alone (partial re-plan), env 1 runs on
    pol.calls = 0
    benv = SerialEnv(2, [functools.partial(state_env, 12), state_env])
    r = benv.rollout(20, policy=ex, break_when_any_done=False)
    assert r.batch_size == (2, 20) and pol.calls == 4  # steps 0 and 8 (both), 12 (env 0), 16 (env 1)
    idx = r["action"][..., 0] * 100
    torch.testing.assert_close(idx[0], torch.tensor([*range(8), *range(4), *range(8)]).float())
    torch.testing.assert_close(idx[1], torch.tensor([*range(8), *range(8), *range(4)]).float())
    benv.close()
    with pytest.raises(KeyError, match="InitTracker"):
        ex(TensorDict(agent_pos=torch.zeros(TO, S)))


def test_chunk_executor_keeps_its_chunk_across_parallel_env_steps():
    """ParallelEnv drops non-spec keys between steps; the executor restores its cache."""
    pol = CountingChunkPolicy()
    penv = ParallelEnv(2, [functools.partial(state_env, 12), state_env])
    r = penv.rollout(20, policy=ChunkExecutor(pol), break_when_any_done=False)
    penv.close()
    assert pol.calls == 4
    idx = r["action"][..., 0] * 100
    torch.testing.assert_close(idx[0], torch.tensor([*range(8), *range(4), *range(8)]).float())
    torch.testing.assert_close(idx[1], torch.tensor([*range(8), *range(8), *range(4)]).float())


def test_colaflow_chunk_executor_runs_on_a_rendered_metaworld_scene():
    env = envs.make_env(TASK, seed=0, n_obs_steps=TO, episode_len=20,
                        modalities=(keys.POINT_CLOUD,))
    m = make_method().eval()
    ex = ChunkExecutor(m.chunk_policy(seed=0))
    with torch.no_grad():
        r = env.rollout(10, policy=ex)
    env.close()
    assert r[keys.ACTION].shape == (10, A) and torch.isfinite(r[keys.ACTION]).all()
    # the executed actions are the first 8 of the first chunk, then the first 2 of the second
    torch.testing.assert_close(r[keys.ACTION][:8], r[keys.ACTION_CHUNK][0, :8])
    torch.testing.assert_close(r[keys.ACTION][8:], r[keys.ACTION_CHUNK][8, :2])
    assert (r[keys.ACTION_CHUNK][0] != r[keys.ACTION_CHUNK][8]).any()


def test_channels_last_wrist_encoder_equals_the_nchw_layout_to_float_rounding():
    obs = synthetic_batch(2).exclude(keys.ACTION_CHUNK, keys.ACTION_IS_PAD)
    obs.set(keys.WRIST_IMAGE, torch.randint(0, 255, (2, TO, 3, 84, 84), dtype=torch.uint8))
    m = make_method(wrist=True, wrist_weights=None, wrist_feature_dim=8, wrist_channels_last=False).eval()
    for film in m.decoder.films:  # make the (identity-initialised) wrist FiLM active
        torch.nn.init.normal_(film.mlp[-1].weight, std=0.1)
    nhwc = make_method(wrist=True, wrist_weights=None, wrist_feature_dim=8, wrist_channels_last=True).eval()
    nhwc.load_state_dict(m.state_dict())  # the same weights, kept channels-last
    assert nhwc.wrist_encoder.net.conv1.weight.is_contiguous(memory_format=torch.channels_last)
    assert not m.wrist_encoder.net.conv1.weight.is_contiguous(memory_format=torch.channels_last)
    with torch.no_grad():
        want = m.chunk_policy(seed=0)(obs.copy())[keys.ACTION_CHUNK]
        got = nhwc.chunk_policy(seed=0)(obs.copy())[keys.ACTION_CHUNK]
        obs2 = obs.clone()
        obs2[keys.WRIST_IMAGE][:, -1] = 255 - obs2[keys.WRIST_IMAGE][:, -1]
        other = nhwc.chunk_policy(seed=0)(obs2)[keys.ACTION_CHUNK]
    assert torch.allclose(got, want, atol=1e-5)
    assert (other - got).abs().max() > 1e-4  # the wrist image still matters: the comparison is not vacuous


def test_wrist_encoder_beside_the_flow_on_a_second_thread_gives_the_sequential_chunk():
    import threading

    from colaflow.runtime.stages import Beside, WristEncode

    obs = synthetic_batch(2).exclude(keys.ACTION_CHUNK, keys.ACTION_IS_PAD)
    obs.set(keys.WRIST_IMAGE, torch.randint(0, 255, (2, TO, 3, 84, 84), dtype=torch.uint8))
    m = make_method(wrist=True, wrist_weights=None, wrist_feature_dim=8).eval()
    for film in m.decoder.films:
        torch.nn.init.normal_(film.mlp[-1].weight, std=0.1)
    with torch.no_grad():
        want = m.chunk_policy(seed=0)(obs.copy())[keys.ACTION_CHUNK]
        m.config.wrist_thread = True
        policy = m.chunk_policy(seed=0)
        beside = [s for s in policy.module if isinstance(s, Beside)]
        assert len(beside) == 1 and isinstance(beside[0].side, WristEncode)
        assert not any(isinstance(s, WristEncode) for s in policy.module)
        threads = []
        hook = beside[0].side.module.register_forward_hook(lambda *a: threads.append(threading.current_thread().name))
        got = policy(obs.copy())[keys.ACTION_CHUNK]
        hook.remove()
    assert threads == ["colaflow-beside"]  # the wrist encoder ran on the second thread
    assert torch.equal(got, want)
