"""The gripper switches of the latent-flow methods: ``gripper_weight`` on the gripper dims' reconstruction
error, ``gripper_head`` (a binary head emitting exactly -1 / +1), the gripper dims read from the dataset."""

from __future__ import annotations

import pytest
import torch
from conftest import ROOT, TINY_COLAFLOW
from omegaconf import OmegaConf
from tensordict import TensorDict
from torch.nn import functional as F

from colaflow import keys
from colaflow.modules.latent_vae import LatentActionDecoder
from colaflow.objectives.latent_action_loss import LatentActionLoss
from colaflow.policies.base import ShapeMeta
from colaflow.policies.colaflow import ColaFlowConfig, ColaFlowMethod
from colaflow.training.config_schema import compose
from colaflow.training.setup import build_run

PICK = "metaworld/pick-place-v3"


@pytest.fixture(scope="module")
def pick_dataset(tmp_path_factory):
    """2 successful expert episodes of pick-place (point cloud only): the gripper opens, then closes."""
    from envs.collect import collect

    out = tmp_path_factory.mktemp("data") / "pick"
    collect(PICK, 2, out, seed0=100000, episode_len=100, modalities=("point_cloud",), progress=False)
    return out


def _batch(seed: int = 0) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    b, length, a = 2, 5, 4
    is_pad = torch.zeros(b, length, dtype=torch.bool)
    is_pad[1, 3:] = True
    return TensorDict({keys.ACTION_CHUNK_RECON: torch.randn(b, length, a, generator=g),
                       keys.ACTION_CHUNK_NORM: torch.randn(b, length, a, generator=g),
                       keys.LATENT_MEAN: torch.zeros(b, 1, 2), keys.LATENT_STD: torch.ones(b, 1, 2),
                       keys.ACTION_IS_PAD: is_pad}, batch_size=[b])


def test_gripper_weight_scales_the_gripper_error_as_computed_by_hand():
    td = _batch()
    err = (td[keys.ACTION_CHUNK_RECON] - td[keys.ACTION_CHUNK_NORM]).square()
    real = ~td[keys.ACTION_IS_PAD]  # 8 real steps of 4 dims
    arm, grip = err[..., :3][real].sum(), err[..., 3][real].sum()
    plain = LatentActionLoss(0.0, 0.0)(td)["loss_recon"]
    assert torch.allclose(plain, (arm + grip) / (8 * 4))
    weighted = LatentActionLoss(0.0, 0.0, gripper_dims=(3,), gripper_weight=4.0)(td)["loss_recon"]
    assert torch.allclose(weighted, (arm + 4.0 * grip) / (8 * 4)) and not torch.allclose(weighted, plain)
    # weight 1, or no gripper dims: the plain mean, bit for bit
    assert LatentActionLoss(0.0, 0.0, gripper_dims=(3,), gripper_weight=1.0)(td)["loss_recon"] == plain
    assert LatentActionLoss(0.0, 0.0, gripper_dims=(), gripper_weight=4.0)(td)["loss_recon"] == plain


def test_gripper_head_loss_replaces_the_regression_by_bce_as_computed_by_hand():
    td = _batch(1)
    logits = torch.randn(2, 5, 1, generator=torch.Generator().manual_seed(2))
    closed = td[keys.ACTION_CHUNK_NORM][..., 3:] > 0
    td.update({keys.GRIPPER_LOGITS: logits, keys.GRIPPER_CLOSED: closed})
    out = LatentActionLoss(0.0, 0.0, gripper_dims=(3,), gripper_weight=2.0, gripper_head=True)(td)
    err = (td[keys.ACTION_CHUNK_RECON] - td[keys.ACTION_CHUNK_NORM]).square()
    real = ~td[keys.ACTION_IS_PAD]
    assert torch.allclose(out["loss_recon"], err[..., :3][real].sum() / (8 * 4))  # gripper error not counted
    bce = F.binary_cross_entropy_with_logits(logits, closed.float(), reduction="none")[..., 0]
    assert torch.allclose(out["loss_gripper"], 2.0 * bce[real].sum() / (8 * 4))


def test_decoder_head_emits_exactly_plus_minus_one_and_keeps_the_arm_dims():
    torch.manual_seed(0)
    dec = LatentActionDecoder(4, latent_dim=3, segment_len=4, hidden_dim=8, binary_dims=(3,))
    chunk, logits = dec.decode(torch.randn(5, 4, 3))
    assert chunk.shape == (5, 16, 4) and logits.shape == (5, 16, 1)
    assert set(chunk[..., 3].unique().tolist()) <= {-1.0, 1.0}
    assert torch.equal(chunk[..., 3] > 0, logits[..., 0] > 0)
    assert chunk[..., :3].requires_grad and (chunk[..., :3].abs() != 1).all()
    with pytest.raises(ValueError, match="binary_dims"):
        LatentActionDecoder(4, binary_dims=(4,))


def _compose(overrides):
    return OmegaConf.to_container(compose("colaflow_offline", overrides, ROOT / "recipes" / "configs").method, resolve=True)


def test_switches_compose_and_read_the_gripper_dims_from_the_dataset(pick_dataset):
    from colaflow.data.dataset import load_demo_meta

    assert load_demo_meta(pick_dataset)["gripper_dims"] == [3]
    cfg = _compose(["method.gripper_weight=4"])
    assert cfg["gripper_weight"] == 4 and cfg["id"] == "colaflow_nowrist"
    run = build_run({**cfg, **{k: v for k, v in TINY_COLAFLOW.items() if k not in ("id", "variant_of")}},
                    pick_dataset, n_obs_steps=2)
    loss = run.method.latent_loss
    assert run.method.shape_meta.gripper_dims == (3,) and loss.gripper_weight == 4.0 and not loss.gripper_head
    default = _compose([])
    assert default["id"] == "colaflow_nowrist" and (default["gripper_weight"], default["gripper_head"]) == (1.0, False)


def test_switches_are_a_no_op_with_a_note_without_gripper_dims(capsys):
    from colaflow.modules.normalizer import MinMaxNormalizer

    sm = ShapeMeta(action_dim=4, agent_pos_dim=9)
    norm = MinMaxNormalizer({keys.ACTION: (-torch.ones(4), torch.ones(4)), keys.AGENT_POS: (-torch.ones(9), torch.ones(9)),
                             keys.POINT_CLOUD: (-torch.ones(3), torch.ones(3))})
    cfg = {k: v for k, v in TINY_COLAFLOW.items() if k not in ("id", "variant_of")}
    m = ColaFlowMethod(sm, norm, ColaFlowConfig(**cfg, gripper_weight=4.0, gripper_head=True))
    assert "change nothing" in capsys.readouterr().out
    assert m.decoder.binary_out is None and m.latent_loss.dim_weight(4) is None
    assert ShapeMeta(action_dim=4, agent_pos_dim=9, gripper_dims=[3]).gripper_dims == (3,)  # a checkpoint's list
    with pytest.raises(ValueError, match="gripper_weight"):
        ColaFlowMethod(sm, norm, ColaFlowConfig(**cfg, gripper_weight=-1.0))


def test_gripper_head_trains_to_the_demos_gripper_side_on_a_real_dataset(pick_dataset):
    torch.manual_seed(0)
    cfg = {**TINY_COLAFLOW, "gripper_head": True}
    run = build_run(cfg, pick_dataset, n_obs_steps=2)
    m = run.method
    assert m.decoder.binary_dims == (3,) and "loss_gripper" in m.latent_loss.loss_keys
    opt = torch.optim.Adam(list(m.stage_parameters("latent")), lr=3e-3)
    m.begin_stage("latent", [])
    idx = torch.arange(len(run.train))
    for step in range(150):
        batch = run.train.get(idx[torch.randint(len(idx), (32,), generator=torch.Generator().manual_seed(step))])
        terms = m.compute_loss("latent", batch)
        opt.zero_grad()
        sum(terms.values()).backward()
        opt.step()
    batch = run.train.get(idx)
    metrics = m.validation_metrics("latent", batch)
    raw = batch[keys.ACTION_CHUNK][..., 3]
    closed = raw > 0  # the demos command 0 (open) and 1 (closed)
    assert 0.1 < closed.float().mean() < 0.9 and metrics["gripper_acc"] > 0.95
    with torch.no_grad():
        mean = m.encoder(m.normalized_chunk(batch))[0]
        decoded = m.normalizer.unnormalize(keys.ACTION, m.decoder(mean))
    assert set(decoded[..., 3].unique().tolist()) <= {0.0, 1.0}  # exactly the demos' two commands


def test_a_gripper_head_checkpoint_reloads_and_its_chunks_hold_the_demos_commands(pick_dataset, tmp_path):
    from conftest import train_tiny

    from colaflow.io.checkpoint import load_checkpoint

    ckpt = train_tiny(pick_dataset, tmp_path / "run" / "checkpoint", {**TINY_COLAFLOW, "gripper_head": True})
    method, _, meta = load_checkpoint(ckpt)
    assert meta["shape_meta"]["gripper_dims"] == [3] and method.decoder.binary_dims == (3,)
    run = build_run({**TINY_COLAFLOW, "gripper_head": True}, pick_dataset, n_obs_steps=2)
    obs = run.train.get(torch.arange(0, 40, 8)).exclude(keys.ACTION_CHUNK, keys.ACTION_IS_PAD)
    chunk = method.predict_chunk(obs, generator=torch.Generator().manual_seed(0))
    assert chunk.shape == (5, 16, 4) and set(chunk[..., 3].unique().tolist()) <= {0.0, 1.0}


def test_vqflow_reads_the_same_switches(pick_dataset):
    cfg = {"id": "vqflow", "latent_dim": 4, "enc_hidden_dim": 16, "codebook_size": 16, "dec_hidden_dim": 16,
           "local_dim": 16, "center_dim": 8, "pcd_channels": 16, "n_groups": 16, "group_size": 8,
           "vel_hidden_dim": 16, "vel_blocks": 1, "time_dim": 8, "gripper_head": True, "gripper_weight": 2.0}
    run = build_run(cfg, pick_dataset, n_obs_steps=2)
    terms = run.method.compute_loss("latent", run.train.get(torch.arange(8)))
    assert set(terms) == {"loss_recon", "loss_vq", "loss_gripper"} and terms["loss_gripper"] > 0
    assert run.method.decoder.binary_dims == (3,) and run.method.autoencoder_loss.gripper_weight == 2.0
