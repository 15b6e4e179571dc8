"""Camera, depth -> point cloud, crop, FPS and FPSGroup on real MuJoCo scenes (MetaWorld, Adroit)."""

from __future__ import annotations

import warnings

import gymnasium as gym
import gymnasium_robotics
import metaworld  # noqa: F401  (registers Meta-World/MT1)
import mujoco
import numpy as np
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.data import Composite, LazyTensorStorage, ReplayBuffer, Unbounded
from torchrl.envs import GymWrapper, TransformedEnv
from torchrl.envs.utils import check_env_specs

from colaflow.transforms import (
    CameraParams,
    DepthToPointCloud,
    FPSGroup,
    MujocoCameraRenderer,
    MujocoRender,
    crop_points,
    farthest_point_sample,
    fps_group,
    gym_model_data,
    mujoco_camera_params,
    torch_farthest_point_sample,
    unproject_depth,
)

gym.register_envs(gymnasium_robotics)
torch.set_num_threads(1)

H = W = 128
DP3_CORNER2_POS = (0.6, 0.295, 0.8)  # DP3 moves MetaWorld's corner2 closer to the table (docs/architecture.md "Choices")
VISIBLE_GROUPS = np.array([1, 1, 1, 0, 0, 0], np.uint8)  # mjvOption's default visible geom groups
# The renderer tessellates curved primitives; mj_ray intersects them analytically.
CURVED = {
    mujoco.mjtGeom.mjGEOM_SPHERE,
    mujoco.mjtGeom.mjGEOM_CAPSULE,
    mujoco.mjtGeom.mjGEOM_ELLIPSOID,
    mujoco.mjtGeom.mjGEOM_CYLINDER,
}


@pytest.fixture(scope="module")
def metaworld_env():
    env = gym.make("Meta-World/MT1", env_name="assembly-v3", seed=0)
    env.reset(seed=0)
    model, data = gym_model_data(env)
    model.cam_pos[model.camera("corner2").id] = DP3_CORNER2_POS
    mujoco.mj_forward(model, data)
    yield env
    env.close()


@pytest.fixture(scope="module")
def metaworld_depth(metaworld_env):
    model, data = gym_model_data(metaworld_env)
    with MujocoCameraRenderer(model, data, "corner2", H, W) as r:
        return r.depth(), r.camera_params()


@pytest.fixture(scope="module")
def adroit_env():
    env = gym.make("AdroitHandDoor-v1")
    env.reset(seed=0)
    yield env
    env.close()


def table_top_z(model: mujoco.MjModel, data: mujoco.MjData) -> float:
    """Height of the MetaWorld table's visual box top (body 'tablelink')."""
    body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "tablelink")
    boxes = [
        g
        for g in range(model.ngeom)
        if model.geom_bodyid[g] == body and model.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX
    ]
    return max(float(data.geom_xpos[g][2] + model.geom_size[g][2]) for g in boxes)


def ray_errors(model, data, depth, params, n=50, seed=0):
    """|unprojected point - mj_ray hit| for n random pixels on flat surfaces away from depth edges."""
    points = unproject_depth(depth, params).reshape(params.height, params.width, 3)
    pad = np.pad(depth, 1, mode="edge")
    windows = np.lib.stride_tricks.sliding_window_view(pad, (3, 3))
    edge = (windows.max((-1, -2)) - windows.min((-1, -2))) > 0.01  # silhouette pixels
    rng = np.random.default_rng(seed)
    origin = params.position.astype(np.float64)
    geom = np.zeros(1, np.int32)
    errors = []
    for flat in rng.permutation(params.height * params.width):
        r, c = divmod(int(flat), params.width)
        if edge[r, c]:
            continue
        ray = params.pixel_rays(np.array([r]), np.array([c]))[0]
        unit = ray / np.linalg.norm(ray)
        dist = mujoco.mj_ray(model, data, origin, unit, VISIBLE_GROUPS, 1, -1, geom)
        if dist < 0 or dist > 5.0 or model.geom_type[geom[0]] in CURVED:
            continue  # ray hits nothing / far background / a tessellated primitive
        errors.append(np.linalg.norm(origin + dist * unit - points[r, c]))
        if len(errors) == n:
            break
    return np.array(errors)


def test_unproject_matches_mj_ray_metaworld(metaworld_env, metaworld_depth):
    model, data = gym_model_data(metaworld_env)
    depth, params = metaworld_depth
    errors = ray_errors(model, data, depth, params)
    assert len(errors) == 50
    assert errors.max() < 1e-3, errors.max()


def test_unproject_matches_mj_ray_adroit(adroit_env):
    model, data = gym_model_data(adroit_env)
    camera = "vil_camera"
    assert camera in [model.camera(i).name for i in range(model.ncam)]
    with MujocoCameraRenderer(model, data, camera, H, W) as r:
        depth, params = r.depth(), r.camera_params()
    errors = ray_errors(model, data, depth, params, seed=1)
    assert len(errors) == 50
    assert errors.max() < 1e-3, errors.max()


def test_camera_params_conventions(metaworld_env):
    model, data = gym_model_data(metaworld_env)
    p = mujoco_camera_params(model, data, "corner2", 96, 128)
    f = 96 / (2 * np.tan(np.radians(model.cam_fovy[model.camera("corner2").id]) / 2))
    np.testing.assert_allclose(p.intrinsics, [[f, 0, 63.5], [0, f, 47.5], [0, 0, 1]], rtol=1e-6)
    # The optical axis (+z, OpenCV) is MuJoCo's -z camera axis.
    mj_z = data.cam_xmat[model.camera("corner2").id].reshape(3, 3)[:, 2]
    np.testing.assert_allclose(p.cam_to_world[:3, 2], -mj_z, atol=1e-6)
    real = CameraParams.from_pinhole(f, f, 63.5, 47.5, p.cam_to_world, height=96, width=128)
    np.testing.assert_array_equal(real.intrinsics, p.intrinsics)
    with pytest.raises(ValueError, match="corner2"):
        mujoco_camera_params(model, data, "no_such_camera", 96, 128)
    with pytest.raises(ValueError, match="gripperPOV"):
        MujocoCameraRenderer(model, data, "no_such_camera", 84, 84)


def test_crop_removes_table(metaworld_env, metaworld_depth):
    model, data = gym_model_data(metaworld_env)
    depth, params = metaworld_depth
    top = table_top_z(model, data)
    points = unproject_depth(depth, params)
    on_table = np.abs(points[:, 2] - top) < 1e-3
    assert on_table.sum() > 1000  # the uncropped view does see the table plane
    lo, hi = (-0.5, 0.35, top + 0.005), (0.5, 1.0, top + 0.5)
    cropped = crop_points(points, lo, hi)
    assert 512 <= len(cropped) < len(points)
    assert cropped[:, 2].min() >= top + 0.005
    assert np.all((cropped >= np.float32(lo)) & (cropped <= np.float32(hi)))


def test_fps_distinct_and_deterministic(metaworld_env, metaworld_depth):
    model, data = gym_model_data(metaworld_env)
    depth, params = metaworld_depth
    top = table_top_z(model, data)
    box = dict(crop_min=(-0.5, 0.35, top + 0.005), crop_max=(0.5, 1.0, top + 0.5))
    t = DepthToPointCloud(params, n_points=512, **box)
    td = TensorDict(depth=torch.from_numpy(depth))
    out = t(td.clone())
    assert "depth" not in out.keys()
    pc = out["point_cloud"]
    assert pc.shape == (512, 3) and pc.dtype == torch.float32
    assert len(np.unique(pc.numpy(), axis=0)) == 512
    source = crop_points(unproject_depth(depth, params), box["crop_min"], box["crop_max"])
    assert np.isin(pc.numpy().view("V12"), source.view("V12")).all()  # every output is a real point
    torch.testing.assert_close(t(td.clone())["point_cloud"], pc, rtol=0, atol=0)

    # FPS spreads points: its coverage radius beats a random subset of the same size.
    def coverage(sub):
        return torch.cdist(torch.from_numpy(source), torch.as_tensor(sub)).min(1).values.max()

    random_sub = source[np.random.default_rng(0).choice(len(source), 512, replace=False)]
    assert coverage(pc.numpy()) < coverage(random_sub)


def test_padding_warns_once_and_empty_box_errors(metaworld_depth):
    depth, params = metaworld_depth
    cloud = crop_points(unproject_depth(depth, params), (-0.1, 0.5, 0.0), (0.1, 0.7, 0.3))
    n = len(cloud) + 100
    t = DepthToPointCloud(params, (-0.1, 0.5, 0.0), (0.1, 0.7, 0.3), n_points=n)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        a = t.cloud(depth)
        t.cloud(depth)
    assert len([w for w in caught if "padding" in str(w.message)]) == 1
    assert a.shape == (n, 3)
    assert len(np.unique(a, axis=0)) == len(cloud)  # all real points, some repeated
    empty = DepthToPointCloud(params, (5.0, 5.0, 5.0), (6.0, 6.0, 6.0))
    with pytest.raises(ValueError, match=r"crop box min=\(5.0, 5.0, 5.0\)"):
        empty.cloud(depth)
    with pytest.raises(ValueError, match="0 points"):
        farthest_point_sample(np.zeros((0, 3), np.float32), 4)


def test_torch_fps_matches_reference():
    pts = torch.from_numpy(np.random.default_rng(0).normal(size=(2, 200, 3)).astype(np.float32))
    idx = torch_farthest_point_sample(pts, 12)
    for b in range(2):  # textbook FPS, one pick at a time
        p = pts[b].numpy().astype(np.float64)
        chosen = [0]
        d = np.full(len(p), np.inf)
        for _ in range(11):
            d = np.minimum(d, ((p - p[chosen[-1]]) ** 2).sum(1))
            chosen.append(int(d.argmax()))
        assert idx[b].tolist() == chosen


def _cdist(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return torch.cdist(a, b, compute_mode="donot_use_mm_for_euclid_dist")


def _check_groups(points: torch.Tensor, centers: torch.Tensor, groups: torch.Tensor, k: int) -> None:
    neighbours = groups + centers.unsqueeze(-2)
    for cloud, cen, nb in zip(
        points.reshape(-1, *points.shape[-2:]),
        centers.reshape(-1, *centers.shape[-2:]),
        neighbours.reshape(-1, *neighbours.shape[-3:]),
        strict=True,
    ):
        d = _cdist(cen, cloud)  # [G, N]
        kth = d.sort(-1).values[:, :k]
        # every neighbour is an input point, and their distances are the k smallest ones
        nn_dist = _cdist(nb.reshape(-1, 3), cloud).min(-1).values
        assert nn_dist.max() < 1e-6
        torch.testing.assert_close((nb - cen[:, None]).norm(dim=-1), kth, atol=1e-5, rtol=0)
        assert (d.min(-1).values < 1e-6).all()  # centers are input points
        assert len(torch.unique(cen, dim=0)) == cen.shape[0]


def test_fps_group_batched_and_as_module(metaworld_depth):
    depth, params = metaworld_depth
    t = DepthToPointCloud(params, (-0.5, 0.35, 0.005), (0.5, 1.0, 0.5), n_points=512, drop_depth=False)
    base = t(TensorDict(depth=torch.from_numpy(depth)))["point_cloud"]
    jitter = torch.from_numpy(
        np.random.default_rng(0).normal(scale=0.01, size=(2, 2, 512, 3)).astype(np.float32)
    )
    points = base + jitter  # [B=2, To=2, N, 3]
    centers, groups = fps_group(points, 64, 16)
    assert centers.shape == (2, 2, 64, 3) and groups.shape == (2, 2, 64, 16, 3)
    _check_groups(points, centers, groups, 16)
    torch.testing.assert_close(centers[..., 0, :], points[..., 0, :])  # fixed start index
    # as a module of a TensorDictSequential
    head = TensorDictModule(lambda g: g.abs().amax((-1, -2, -3)), in_keys=["pcd_groups"], out_keys=["radius"])
    seq = TensorDictSequential(FPSGroup(), head)
    out = seq(TensorDict(point_cloud=points, batch_size=[2]))
    torch.testing.assert_close(out["pcd_groups"], groups)
    assert out["radius"].shape == (2, 2)


def test_fps_group_replay_buffer_transform():
    pts = torch.from_numpy(np.random.default_rng(1).uniform(size=(10, 256, 3)).astype(np.float32))
    rb = ReplayBuffer(storage=LazyTensorStorage(10), batch_size=4)
    rb.extend(TensorDict(point_cloud=pts, batch_size=[10]))
    rb.append_transform(FPSGroup(n_groups=32, k=8))
    sample = rb.sample()
    assert sample["pcd_centers"].shape == (4, 32, 3) and sample["pcd_groups"].shape == (4, 32, 8, 3)
    _check_groups(sample["point_cloud"], sample["pcd_centers"], sample["pcd_groups"], 8)


def test_specs_batched_leading_dims():
    spec = Composite(point_cloud=Unbounded(shape=(3, 2, 512, 3)), shape=(3,))
    out = FPSGroup().transform_observation_spec(spec.clone())
    assert out["pcd_centers"].shape == (3, 2, 64, 3) and out["pcd_groups"].shape == (3, 2, 64, 16, 3)
    with pytest.raises(KeyError, match="render depth first"):
        DepthToPointCloud(CameraParams(np.eye(3), np.eye(4), 4, 4)).transform_observation_spec(Composite())


def test_env_specs_and_reset_render():
    env = GymWrapper(gym.make("Meta-World/MT1", env_name="assembly-v3", seed=0))
    model, _ = gym_model_data(env)
    model.cam_pos[model.camera("corner2").id] = DP3_CORNER2_POS
    obs = env.observation_spec.clone()
    obs["observation"] = Unbounded(
        shape=obs["observation"].shape, dtype=obs["observation"].dtype
    )  # goal [0, 0]
    env.observation_spec = obs
    depth = MujocoRender(None, "corner2", "depth", H, W)
    tenv = TransformedEnv(env, depth)
    tenv.append_transform(MujocoRender(None, "gripperPOV", "rgb", 84, 84, out_key="wrist_image"))
    tenv.append_transform(MujocoRender(None, "corner2", "rgb", 84, 84, out_key="pixels"))
    tenv.append_transform(DepthToPointCloud(depth.camera_params, (-0.5, 0.35, 0.005), (0.5, 1.0, 0.5)))
    tenv.append_transform(FPSGroup())
    try:
        check_env_specs(tenv, seed=0)
        td = tenv.reset()
        assert "depth" not in td.keys() and td["point_cloud"].shape == (512, 3)
        assert td["wrist_image"].shape == (3, 84, 84) and td["wrist_image"].dtype == torch.uint8
        assert td["pixels"].float().std() > 5  # a real picture, not a blank frame
        assert not torch.equal(td["wrist_image"], td["pixels"])
        step = tenv.rand_step(td)
        assert step["next", "pcd_groups"].shape == (64, 16, 3)
    finally:
        tenv.close()
    assert depth.__dict__["_renderer"] is None  # closed with the env


def test_mujoco_render_lazy_with_model_data(metaworld_env):
    model, data = gym_model_data(metaworld_env)
    t = MujocoRender(lambda: (model, data), "gripperPOV", "rgb", 84, 84, out_key="wrist_image")
    assert t.__dict__["_renderer"] is None  # nothing is created before the first frame
    td = t._call(TensorDict())
    assert td["wrist_image"].shape == (3, 84, 84) and td["wrist_image"].dtype == torch.uint8
    d = MujocoRender(lambda: (model, data), "corner2", "depth", H, W)._call(TensorDict())["depth"]
    assert d.shape == (H, W) and d.dtype == torch.float32 and 0.1 < d.min() < 3.0
    t.close()
    with pytest.raises(ValueError, match="topview"):
        MujocoRender(lambda: (model, data), "nope", "depth", H, W)._call(TensorDict())


def test_focus_sample_fills_the_ball_around_the_focus_and_covers_the_rest():
    from colaflow.transforms import focus_sample

    rng = np.random.default_rng(0)
    scene = rng.uniform(-1.0, 1.0, (4000, 3)).astype(np.float32)
    centre = np.array([0.5, 0.5, 0.5], np.float32)
    in_ball = lambda pc: int((np.linalg.norm(pc - centre, axis=1) <= 0.4).sum())  # noqa: E731
    plain = farthest_point_sample(scene, 256)
    focused = focus_sample(scene, 256, centre, 64, 0.4)
    assert focused.shape == (256, 3)
    assert in_ball(focused) >= 64 > 4 * in_ball(plain)  # the ball holds ~3 % of the scene
    assert np.array_equal(focused[:192], farthest_point_sample(scene, 192))  # the rest: plain FPS of the scene
    assert np.array_equal(focused, focus_sample(scene, 256, centre, 64, 0.4))  # deterministic
    # fewer points in the ball than asked: all of them are kept, the scene fills up to n
    few = focus_sample(scene, 256, centre, 64, 0.2)
    n_near = int((np.linalg.norm(scene - centre, axis=1) <= 0.2).sum())
    assert 0 < n_near < 64 and few.shape == (256, 3)
    assert np.array_equal(few[:256 - n_near], farthest_point_sample(scene, 256 - n_near))
    # a focus far from every point: plain FPS
    assert np.array_equal(focus_sample(scene, 256, centre + 10.0, 64, 0.4), plain)
    with pytest.raises(ValueError, match="focus_points must lie in"):
        focus_sample(scene, 256, centre, 300, 0.2)


def test_depth_to_pointcloud_focuses_on_the_gripper_of_a_real_scene():
    import envs

    env = envs.make_env("metaworld/shelf-place-v3", seed=0, modalities=("point_cloud",), focus_points=128)
    plain = envs.make_env("metaworld/shelf-place-v3", seed=0, modalities=("point_cloud",))
    try:
        cloud = [t for t in env.transform if isinstance(t, DepthToPointCloud)][0]
        pc, ref = env.reset()["point_cloud"][-1].numpy(), plain.reset()["point_cloud"][-1].numpy()
        near = lambda p: int((np.linalg.norm(p - cloud.focus(), axis=1) <= 0.1).sum())  # noqa: E731
        assert pc.shape == ref.shape == (512, 3)
        assert near(pc) >= 2 * near(ref) > 0
    finally:
        env.close()
        plain.close()
    with pytest.raises(ValueError, match="focus_points must lie in"):
        envs.make_env("metaworld/shelf-place-v3", modalities=("point_cloud",), focus_points=600)
