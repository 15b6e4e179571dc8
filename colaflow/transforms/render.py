"""Headless MuJoCo camera rendering: a small renderer wrapper and a TorchRL transform around it.

Rendering runs on Mesa's CPU rasteriser through EGL here, so the scene effects a depth map or a
small RGB image does not need (shadows, reflections, skybox, fog, haze) are turned off: with them
on, an 84x84 RGB frame costs ~70 ms instead of ~10 ms (docs/architecture.md "Choices"). Multisampling is off too.
"""

from __future__ import annotations

import atexit
import os
import weakref

os.environ.setdefault("MUJOCO_GL", "egl")  # before mujoco creates a GL context

from collections.abc import Callable  # noqa: E402
from typing import Literal  # noqa: E402

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from tensordict import TensorDictBase  # noqa: E402
from torchrl.data import Bounded, Composite, Unbounded  # noqa: E402
from torchrl.envs import Transform  # noqa: E402

from colaflow.transforms.camera import CameraParams, camera_id, mujoco_camera_params  # noqa: E402

_OFF_FLAGS = (
    mujoco.mjtRndFlag.mjRND_SHADOW,
    mujoco.mjtRndFlag.mjRND_REFLECTION,
    mujoco.mjtRndFlag.mjRND_SKYBOX,
    mujoco.mjtRndFlag.mjRND_FOG,
    mujoco.mjtRndFlag.mjRND_HAZE,
)

ModelData = tuple[mujoco.MjModel, mujoco.MjData]
_OPEN: weakref.WeakSet[MujocoCameraRenderer] = weakref.WeakSet()


def _close_open_renderers() -> None:
    """Free GL contexts before the interpreter tears EGL down (it raises otherwise)."""
    for r in list(_OPEN):
        r.close()


_exit_hook_registered = False


def _track(renderer: MujocoCameraRenderer) -> None:
    # Registered after the first GL context exists, so it runs before mujoco.egl's own exit hook
    # (atexit is last-in, first-out) that terminates the EGL display.
    global _exit_hook_registered
    if not _exit_hook_registered:
        atexit.register(_close_open_renderers)
        _exit_hook_registered = True
    _OPEN.add(renderer)


def _use_requested_gl_backend() -> None:
    """Honour ``MUJOCO_GL=egl`` even when mujoco was imported (e.g. by metaworld) before it was set.

    mujoco picks its GL backend once, at import; imported first without ``MUJOCO_GL`` it takes GLFW,
    which needs a display. `mujoco.Renderer` reads ``mujoco.gl_context.GLContext`` when it is built,
    so pointing that at the EGL context is enough.
    """
    if os.environ.get("MUJOCO_GL", "").lower() != "egl":
        return
    current = getattr(mujoco.gl_context, "GLContext", None)
    if current is None or current.__module__ != "mujoco.egl":
        from mujoco.egl import GLContext as EGLContext

        mujoco.gl_context.GLContext = EGLContext


class MujocoCameraRenderer:
    """One named camera of one model at one image size; renders metric depth or RGB.

    ``data`` given here is the default scene state; ``depth(data)``/``rgb(data)`` may render another
    ``MjData`` of the same model. Close it (or use it as a context manager): Mesa's EGL may raise at
    interpreter exit otherwise.
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        data: mujoco.MjData | None,
        camera: str,
        height: int,
        width: int,
        multisample: bool = False,
    ) -> None:
        self.model = model
        self.data = data
        self.camera = camera
        self.camera_id = camera_id(model, camera)  # ValueError listing the cameras
        self.height, self.width = int(height), int(width)
        _use_requested_gl_backend()
        # MSAA is fixed when the GL context is made; off, llvmpipe rasterises one sample per pixel
        # instead of the model's offsamples (4 by default). The model's setting is restored after.
        samples = model.vis.quality.offsamples
        if not multisample:
            model.vis.quality.offsamples = 0
        try:
            self._renderer = mujoco.Renderer(model, height=self.height, width=self.width)
        finally:
            model.vis.quality.offsamples = samples
        for flag in _OFF_FLAGS:
            self._renderer.scene.flags[flag] = False
        self._depth_buf = np.empty((self.height, self.width), np.float32)
        self._rgb_buf = np.empty((self.height, self.width, 3), np.uint8)
        _track(self)

    def _scene(self, data: mujoco.MjData | None) -> None:
        if self._renderer is None:
            raise RuntimeError("MujocoCameraRenderer is closed")
        data = self.data if data is None else data
        if data is None:
            raise ValueError("no MjData: pass data to the constructor or to depth()/rgb()")
        self._renderer.update_scene(data, camera=self.camera_id)

    def depth(self, data: mujoco.MjData | None = None) -> np.ndarray:
        """Metric depth along the camera axis, float32 [H, W] (a new array)."""
        self._scene(data)
        self._renderer.enable_depth_rendering()
        self._renderer.render(out=self._depth_buf)
        return self._depth_buf.copy()

    def rgb(self, data: mujoco.MjData | None = None) -> np.ndarray:
        """Colour image, uint8 [H, W, 3] (a new array)."""
        self._scene(data)
        self._renderer.disable_depth_rendering()
        self._renderer.render(out=self._rgb_buf)
        return self._rgb_buf.copy()

    def camera_params(self, data: mujoco.MjData | None = None) -> CameraParams:
        """This camera's intrinsics and current pose (see `mujoco_camera_params`)."""
        data = self.data if data is None else data
        return mujoco_camera_params(self.model, data, self.camera, self.height, self.width)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def __enter__(self) -> MujocoCameraRenderer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # noqa: BLE001 - interpreter shutdown; nothing left to free safely
            pass


def gym_model_data(env: object) -> ModelData:
    """``(model, data)`` of a MuJoCo gymnasium env, or of the one a TorchRL GymWrapper wraps."""
    inner = getattr(env, "_env", env)  # torchrl GymWrapper keeps the gym env in `_env`
    inner = getattr(inner, "unwrapped", inner)
    model, data = getattr(inner, "model", None), getattr(inner, "data", None)
    if not isinstance(model, mujoco.MjModel) or not isinstance(data, mujoco.MjData):
        raise TypeError(
            f"{type(inner).__name__} has no MuJoCo model/data; pass model_data=lambda: (model, data)"
        )
    return model, data


class MujocoRender(Transform):
    """Writes a named MuJoCo camera's depth ([H, W] f32, metres) or RGB ([3, H, W] uint8).

    Renders on every step and on reset. The renderer is created on first use, so the transform
    can be built before (or inside) a ParallelEnv worker. ``model_data`` returns the scene to render;
    left ``None``, it is read from the parent TorchRL env (a GymWrapper around a MuJoCo env).
    The env must be unbatched (one scene per transform).
    """

    def __init__(
        self,
        model_data: Callable[[], ModelData] | None,
        camera: str,
        mode: Literal["depth", "rgb"] = "depth",
        height: int = 128,
        width: int = 128,
        out_key: str | None = None,
        multisample: bool = False,
    ) -> None:
        if mode not in ("depth", "rgb"):
            raise ValueError(f"mode must be 'depth' or 'rgb', got {mode!r}")
        out_key = out_key or ("depth" if mode == "depth" else "pixels")
        super().__init__(in_keys=[], out_keys=[out_key])
        self.camera, self.mode = camera, mode
        self.height, self.width = int(height), int(width)
        self.model_data = model_data
        self.multisample = multisample
        self.__dict__["_renderer"] = None

    def _scene(self) -> ModelData:
        if self.model_data is not None:
            return self.model_data()
        if self.parent is None:
            raise RuntimeError(
                "MujocoRender needs model_data=... or a parent env (append it to a TransformedEnv)"
            )
        return gym_model_data(self.parent.base_env)

    def renderer(self) -> MujocoCameraRenderer:
        """The (lazily created) renderer, bound to the current scene's model."""
        model, data = self._scene()
        r = self.__dict__["_renderer"]
        if r is None or r.model is not model:
            if r is not None:
                r.close()
            r = MujocoCameraRenderer(model, data, self.camera, self.height, self.width, self.multisample)
            self.__dict__["_renderer"] = r
        r.data = data
        return r

    def camera_params(self) -> CameraParams:
        """Current intrinsics and pose of the rendered camera; pass as ``DepthToPointCloud(camera_params=...)``."""
        model, data = self._scene()
        return mujoco_camera_params(model, data, self.camera, self.height, self.width)

    def render(self) -> torch.Tensor:
        """One frame of the current scene: depth [H, W] f32 or RGB [3, H, W] uint8."""
        r = self.renderer()
        if self.mode == "depth":
            return torch.from_numpy(r.depth())
        return torch.from_numpy(r.rgb()).permute(2, 0, 1).contiguous()

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        if next_tensordict.batch_dims:
            raise ValueError(
                f"MujocoRender renders one scene, got batch size {tuple(next_tensordict.batch_size)}; "
                "append it to each unbatched worker env, not to a batched env"
            )
        next_tensordict.set(self.out_keys[0], self.render())
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        shape = observation_spec.shape
        device = observation_spec.device
        if self.mode == "depth":
            spec = Unbounded(shape=(*shape, self.height, self.width), dtype=torch.float32, device=device)
        else:
            spec = Bounded(
                low=0, high=255, shape=(*shape, 3, self.height, self.width), dtype=torch.uint8, device=device
            )
        observation_spec[self.out_keys[0]] = spec
        return observation_spec

    def close(self) -> None:
        r = self.__dict__.get("_renderer")
        if r is not None:
            r.close()
            self.__dict__["_renderer"] = None

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # noqa: BLE001 - interpreter shutdown
            pass

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(camera={self.camera!r}, mode={self.mode!r}, "
            f"size={self.height}x{self.width}, out_key={self.out_keys[0]!r})"
        )
