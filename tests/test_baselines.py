"""Baselines and ablations behind the one method contract, on real MuJoCo data.

Every baseline builds from its yaml config (tiny widths), trains a few steps per stage on windows of
a real 3-episode door-open dataset, predicts finite chunks in the action range, and drives a real
env step through the chunk executor. Unit tests pin the shared pieces (UNet, DDIM sampler, point
encoders, crops) to values that a wrong implementation would miss.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from conftest import load_script
from tensordict import TensorDict

from colaflow import keys
from colaflow.data.dataset import DemoDataset
from colaflow.data.windows import WindowIndex, minmax_stats
from colaflow.modules.dp3_encoder import DP3Encoder, PointStateEncoder
from colaflow.modules.idp3_encoder import IDP3Encoder
from colaflow.modules.normalizer import MinMaxNormalizer
from colaflow.modules.unet1d import ConditionalUnet1D
from colaflow.objectives.diffusion_loss import DiffusionLoss
from colaflow.objectives.loss_module import loss_input
from colaflow.policies.base import ShapeMeta
from colaflow.policies.dp import crop_images
from colaflow.policies.registry import build_method
from colaflow.training.config_schema import compose_method_config

CONFIGS = Path(__file__).resolve().parents[1] / "recipes" / "configs" / "method"
SM = ShapeMeta(action_dim=4, agent_pos_dim=9, n_obs_steps=2)
UNET_TINY = {"down_dims": [16, 32], "diffusion_step_embed_dim": 16}
TINY = {
    "dp3": UNET_TINY,
    "idp3": {**UNET_TINY, "idp3_h_dim": 16},
    "dp": UNET_TINY,
    "flowpolicy": UNET_TINY,
    "mp1": UNET_TINY,
    "rdp": {**UNET_TINY, "fast_dim": 8},
    "rdp_vq": {**UNET_TINY, "fast_dim": 8},
    "vqflow": {"latent_dim": 4, "enc_hidden_dim": 16, "codebook_size": 16, "dec_hidden_dim": 16, "local_dim": 16,
               "center_dim": 8, "pcd_channels": 16, "pcd_blocks": 1, "n_groups": 16, "group_size": 8,
               "vel_hidden_dim": 16, "vel_blocks": 1, "time_dim": 8},
}
ALL_OBS = [keys.AGENT_POS, keys.POINT_CLOUD, keys.WRIST_IMAGE, keys.PIXELS]
IMAGE_STAGES = {("dp", "main"), ("rdp", "latent"), ("rdp_vq", "latent")}  # ResNet-18 backprop: fewer, smaller steps


def method_cfg(cfg_id: str) -> dict:
    cfg = compose_method_config(cfg_id, CONFIGS.parent)
    assert cfg["id"] == cfg_id
    return {**cfg, **TINY[cfg_id]}


@pytest.fixture(scope="module")
def data(tiny_dataset):
    frames = DemoDataset(tiny_dataset).frames
    stats = minmax_stats(frames, [keys.AGENT_POS, keys.ACTION, keys.POINT_CLOUD])
    windows = WindowIndex(frames, ALL_OBS, SM.n_obs_steps, SM.horizon)
    batch = windows.get(torch.linspace(0, len(windows) - 1, 8).long())
    return stats, batch


@pytest.fixture(scope="module")
def env():
    from envs import make_env

    e = make_env("metaworld/door-open-v3", n_obs_steps=SM.n_obs_steps, seed=0)
    yield e
    e.close()


def seeded_loss(method, stage: str, batch) -> float:
    torch.manual_seed(123)  # the same noise / times / crops before and after training
    with torch.no_grad():
        return float(sum(method.compute_loss(stage, batch).values()))


@pytest.mark.parametrize("cfg_id", list(TINY))
def test_baseline_trains_predicts_and_steps_a_real_env(cfg_id, data, env):
    from colaflow.runtime.executor import ChunkExecutor

    torch.manual_seed(0)
    stats, batch = data
    method = build_method(method_cfg(cfg_id), SM, MinMaxNormalizer(stats))
    for stage in method.stages:
        method.train()
        method.begin_stage(stage, [batch])
        params = list(method.stage_parameters(stage))
        assert params and all(p.requires_grad for p in params)
        opt = torch.optim.Adam(params, lr=3e-3)
        images = (cfg_id, stage) in IMAGE_STAGES
        train = batch[:4] if images else batch
        before = seeded_loss(method, stage, train)
        for _ in range(6 if images else 12):
            terms = method.compute_loss(stage, train)
            assert all(k.startswith("loss_") and torch.isfinite(v) for k, v in terms.items())
            opt.zero_grad()
            sum(terms.values()).backward()
            opt.step()
        after = seeded_loss(method, stage, train)
        assert after < before, (cfg_id, stage, before, after)
    method.eval()
    obs = batch[:3].select(*method.obs_keys)
    chunk = method.predict_chunk(obs)
    assert chunk.shape == (3, SM.horizon, SM.action_dim) and torch.isfinite(chunk).all()
    lo, hi = stats[keys.ACTION]
    if cfg_id in ("dp3", "idp3", "dp"):  # DDIM clips the clean sample to [-1, 1] -> the action range
        assert (chunk >= lo - 1e-4).all() and (chunk <= hi + 1e-4).all()
    g = torch.Generator().manual_seed(5)
    again = method.predict_chunk(obs, torch.Generator().manual_seed(5))
    assert torch.allclose(method.predict_chunk(obs, g), again)  # the generator drives all sampling noise
    # the chunk policy is a TensorDict module; one real env step through the executor
    policy = ChunkExecutor(method.chunk_policy(), n_steps=SM.horizon, replan_interval=8)
    with torch.no_grad():
        rollout = env.rollout(2, policy, break_when_any_done=False)
    assert rollout[keys.ACTION].shape == (2, SM.action_dim)
    assert torch.isfinite(rollout[keys.ACTION]).all()
    assert torch.equal(rollout[keys.ACTION][1], rollout[keys.ACTION_CHUNK][1][1])  # 2nd step = chunk's 2nd action


def test_unknown_method_and_option_errors(data):
    stats, _ = data
    with pytest.raises(ValueError, match="Known methods.*dp3.*flowpolicy"):
        build_method({"id": "dp4"}, SM, MinMaxNormalizer(stats))
    with pytest.raises(ValueError, match="unknown option.*'down_dim'.*valid options"):
        build_method({"id": "dp3", "down_dim": [8]}, SM, MinMaxNormalizer(stats))
    with pytest.raises(ValueError, match="encoder must be 'dp3' or 'idp3'"):
        build_method({"id": "dp3", "encoder": "pointnet"}, SM, MinMaxNormalizer(stats))
    with pytest.raises(ValueError, match=r"statistics for \['point_cloud'\]"):
        no_pcd = {k: v for k, v in stats.items() if k != keys.POINT_CLOUD}
        build_method({"id": "flowpolicy"}, SM, MinMaxNormalizer(no_pcd))
    with pytest.raises(ValueError, match="divisible"):  # 16 steps cannot be compressed 8x twice
        build_method({"id": "rdp", "conv_layer_num": 4, **UNET_TINY}, SM, MinMaxNormalizer(stats))


def test_idp3_name_selects_the_multistage_encoder(data):
    stats, _ = data
    m = build_method(method_cfg("idp3"), SM, MinMaxNormalizer(stats))
    assert isinstance(m.obs_encoder.point_encoder, IDP3Encoder) and m.id == "idp3"
    assert m.diffusion.num_train_timesteps == 50 and m.diffusion.prediction_type == "sample"
    d = build_method(method_cfg("dp3"), SM, MinMaxNormalizer(stats))
    assert isinstance(d.obs_encoder.point_encoder, DP3Encoder) and d.obs_encoder.out_dim == 64 + 64


def test_latent_methods_refuse_to_predict_before_their_statistics_are_fitted(data):
    stats, batch = data
    for cfg_id in ("rdp", "vqflow"):
        m = build_method(method_cfg(cfg_id), SM, MinMaxNormalizer(stats)).eval()
        with pytest.raises(RuntimeError, match="not fitted"):
            m.predict_chunk(batch[:1].select(*m.obs_keys))


def test_rdp_latent_is_continuous_by_default_and_vq_is_a_flag(data):
    stats, batch = data
    rdp = build_method(method_cfg("rdp"), SM, MinMaxNormalizer(stats))
    assert not rdp.config.use_vq and (rdp.latent_steps, rdp.latent_dim) == (4, 16)
    assert set(rdp.compute_loss("latent", batch)) == {"loss_recon", "loss_kl"}
    vq = build_method(method_cfg("rdp_vq"), SM, MinMaxNormalizer(stats))
    assert vq.config.use_vq and vq.latent_dim == 4
    assert set(vq.compute_loss("latent", batch)) == {"loss_recon", "loss_vq"}
    rdp.begin_stage("main", [batch])  # the frozen tokenizer's latents span [-1, 1] after normalisation
    z, _ = rdp.encode(rdp.normalizer.normalize(keys.ACTION, batch[keys.ACTION_CHUNK]), sample=False)
    zn = rdp.latent_normalizer.normalize("rdp_latent", z)
    assert zn.min() >= -1.5 and zn.max() <= 1.5 and zn.abs().amax() > 0.5
    assert not any(p.requires_grad for p in rdp.at_encoder.parameters())


def test_unet_shapes_conditioning_and_length_check():
    torch.manual_seed(0)
    net = ConditionalUnet1D(input_dim=3, global_cond_dim=5, diffusion_step_embed_dim=8, down_dims=(8, 16, 16))
    x, cond = torch.randn(2, 16, 3), torch.randn(2, 5)
    y = net(x, torch.tensor([3, 7]), cond)
    assert y.shape == x.shape
    assert not torch.allclose(y, net(x, torch.tensor([3, 7]), cond + 1.0))  # FiLM reads the condition
    assert not torch.allclose(y, net(x, torch.tensor([50, 90]), cond))  # and the step
    with pytest.raises(ValueError, match="divisible by 4"):
        net(torch.randn(2, 14, 3), 1, cond)
    with pytest.raises(ValueError, match=r"global_cond must be \[2, 5\]"):
        net(x, 1, torch.randn(2, 4))


@pytest.mark.parametrize("prediction_type", ["sample", "epsilon"])
def test_ddim_sampler_recovers_the_data_with_an_oracle_denoiser(prediction_type):
    """For data concentrated at ``c`` the ideal denoiser is known in closed form; 10 DDIM steps from
    pure noise must then land on ``c`` (checks the scheduler wiring and the sampling loop)."""
    c = torch.tensor([[0.3, -0.7], [0.1, 0.9]]).expand(4, 2, 2)

    class Oracle(torch.nn.Module):
        def forward(self, x, t, cond):
            if prediction_type == "sample":
                return c.expand_as(x)
            ab = loss.train_scheduler.alphas_cumprod[t.long()].reshape(-1, 1, 1)
            return (x - ab.sqrt() * c) / (1 - ab).sqrt()

    loss = DiffusionLoss(Oracle(), prediction_type=prediction_type, num_inference_steps=10)
    out = loss.sample(torch.randn(4, 2, 2), cond=torch.zeros(4, 1))
    assert torch.allclose(out, c, atol=1e-4)
    assert float(loss(loss_input(c.clone(), torch.zeros(4, 1)))["loss_diffusion"]) < 1e-8  # the oracle: zero loss


def test_point_encoders_are_permutation_invariant_and_sized():
    torch.manual_seed(0)
    pts = torch.randn(2, 128, 3)
    perm = pts[:, torch.randperm(128)]
    for enc, dim in ((DP3Encoder(), 64), (IDP3Encoder(h_dim=16, out_channels=24), 24)):
        f = enc(pts)
        assert f.shape == (2, dim) and enc.out_dim == dim
        assert torch.allclose(f, enc(perm), atol=1e-5)
        assert not torch.allclose(f[0], f[1])
    both = PointStateEncoder(DP3Encoder(), state_dim=9)
    assert both(pts, torch.randn(2, 9)).shape == (2, 128)
    with pytest.raises(ValueError, match=r"\[B, N, 3\]"):
        DP3Encoder()(torch.randn(2, 128, 6))


def test_crops_are_windows_of_the_image():
    img = torch.arange(2 * 3 * 84 * 84, dtype=torch.float32).reshape(2, 3, 84, 84)
    centre = crop_images(img, 76, random=False)
    assert torch.equal(centre, img[..., 4:80, 4:80])
    crops = crop_images(img, 76, random=True, generator=torch.Generator().manual_seed(0))
    for i in range(2):
        top = int((crops[i, 0, 0, 0] - img[i, 0, 0, 0]) // 84)
        left = int((crops[i, 0, 0, 0] - img[i, 0, 0, 0]) % 84)
        assert torch.equal(crops[i], img[i, :, top : top + 76, left : left + 76])
    with pytest.raises(ValueError, match="exceeds"):
        crop_images(img, 90, random=False)


def test_chunk_policy_accepts_unbatched_observations(data):
    stats, batch = data
    m = build_method(method_cfg("dp3"), SM, MinMaxNormalizer(stats)).eval()
    one = batch[0].select(*m.obs_keys)
    out = m.chunk_policy(seed=0)(TensorDict(dict(one.items()), batch_size=[]))
    assert out[keys.ACTION_CHUNK].shape == (SM.horizon, SM.action_dim)
    with pytest.raises(KeyError, match="point_cloud"):
        m.predict_chunk(batch[:1].select(keys.AGENT_POS))


def test_latency_benchmark_times_every_method_and_keeps_other_doc_sections(tmp_path):
    benchmark_latency = load_script("benchmarks/benchmark_latency.py")

    doc = tmp_path / "bench.md"
    doc.write_text("# Benchmarks\n\nkept section\n")
    abl = "colaflow_nowrist:vel_blocks=2,group_size=8"  # an ablation is the config id plus overrides
    argv = ["--methods", "colaflow_nowrist", "flowpolicy", abl, "--rounds", "2", "--warmup", "1", "--write", str(doc)]
    res = benchmark_latency.main(argv)
    assert set(res) == {"colaflow_nowrist", "flowpolicy", abl}
    assert res[abl]["params"] < res["colaflow_nowrist"]["params"]  # one velocity block fewer
    cfg = benchmark_latency.method_config(abl, "cpu")
    assert cfg["vel_blocks"] == 2 and cfg["group_size"] == 8
    with pytest.raises(SystemExit, match="'vel_block=2' is not KEY=VALUE with an option of method 'colaflow_nowrist'"):
        benchmark_latency.method_config("colaflow_nowrist:vel_block=2", "cpu")
    assert all(r["n_calls"] == 2 and 0 < r["median_ms"] <= r["p95_ms"] for r in res.values())
    text = doc.read_text()
    assert "kept section" in text and "| flowpolicy |" in text and "torch threads = 1" in text
    benchmark_latency.main(argv)  # rewriting replaces the block instead of appending a second one
    assert doc.read_text().count("<!-- latency:begin cpu -->") == 1
    # --add-records: one record per timed policy, which the report reads and renders as the study's table
    report = load_script("recipes/report.py")
    folder = tmp_path / "records"
    res = benchmark_latency.main(["--methods", "colaflow_nowrist", abl, "--rounds", "2", "--warmup", "1",
                                  "--add-records", "Latency check", "--records", str(folder)])
    records = report.load_records(folder)
    assert [(r["method"], r["variant"], r["measurement"]) for r in records] == [
        ("colaflow_nowrist", "", "CPU widths"), ("colaflow_nowrist", "vel_blocks=2,group_size=8", "CPU widths")]
    assert [r["latency_ms"] for r in records] == [round(res[n]["median_ms"], 2) for n in ("colaflow_nowrist", abl)]
    assert records[0]["config_hash"] != records[1]["config_hash"] and "--add-records" in records[0]["command"]
    text = report.render_results(records)
    assert "## Latency check" in text and f"| {records[1]['latency_ms']:.2f}" in text
