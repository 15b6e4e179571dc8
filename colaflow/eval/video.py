"""Episode videos from the global camera: frames from ``pixels`` (or a render), mp4 or gif files.

mp4 is written with imageio's ffmpeg plugin (``imageio-ffmpeg`` ships its own ffmpeg binary);
without an encoder the video falls back to an animated gif.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # before a renderer creates a GL context

from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402
from tensordict import TensorDictBase  # noqa: E402
from torchrl.envs import EnvBase, TransformedEnv  # noqa: E402

from colaflow import keys  # noqa: E402


class FrameSource:
    """RGB frames ``[H, W, 3]`` uint8 of an env's global view.

    Uses the env's ``pixels`` observation (last history frame) when the env writes one; otherwise
    renders ``camera`` of the underlying MuJoCo scene at ``size`` (created on first use, in the
    process that plays the episode).
    """

    def __init__(self, env: EnvBase, camera: str | None = None, size: tuple[int, int] = (256, 256)):
        self.env = env
        self.camera = camera
        self.size = (int(size[0]), int(size[1]))
        self.has_pixels = camera is None and keys.PIXELS in env.observation_spec.keys()
        self._renderer: Any = None

    def frame(self, td: TensorDictBase) -> np.ndarray:
        if self.has_pixels:
            img = td.get(keys.PIXELS)
            img = img.reshape(-1, *img.shape[-3:])[-1]  # drop history / batch dims
            return img.permute(1, 2, 0).cpu().numpy().astype(np.uint8)
        return self._render()

    def _render(self) -> np.ndarray:
        from colaflow.transforms import MujocoCameraRenderer, camera_names, gym_model_data

        base = self.env
        while isinstance(base, TransformedEnv):
            base = base.base_env
        model, data = gym_model_data(base)
        if self.camera is None:
            raise ValueError(
                f"the env writes no {keys.PIXELS!r} observation, so a video needs a camera to render: "
                f"pass video_camera= (eval.video_camera=) one of {camera_names(model)}"
            )
        if self._renderer is None:
            self._renderer = MujocoCameraRenderer(model, data, self.camera, *self.size)
        return self._renderer.rgb(data)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


def ffmpeg_available() -> bool:
    """Whether imageio can encode mp4 (an ffmpeg binary from imageio-ffmpeg or the system)."""
    try:
        import imageio_ffmpeg

        return Path(imageio_ffmpeg.get_ffmpeg_exe()).exists()
    except Exception:  # noqa: BLE001 - any failure means no encoder
        return False


def write_video(path: str | os.PathLike, frames: np.ndarray, fps: float, *, prefer_mp4: bool = True) -> Path:
    """Write frames ``[T, H, W, 3]`` uint8 as ``path`` with suffix .mp4, or .gif without an encoder.

    Returns the path written (its suffix says which format).
    """
    import imageio.v2 as imageio

    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
        raise ValueError(f"frames must be uint8 [T, H, W, 3]; got {frames.dtype} {tuple(frames.shape)}")
    if len(frames) == 0:
        raise ValueError("no frames to write")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if prefer_mp4 and ffmpeg_available():
        out = path.with_suffix(".mp4")
        # even sizes for yuv420p; macro_block_size=1 keeps the frame size as it is
        frames = frames[:, : frames.shape[1] // 2 * 2, : frames.shape[2] // 2 * 2]
        imageio.mimwrite(
            out, list(frames), fps=fps, codec="libx264", macro_block_size=1, pixelformat="yuv420p"
        )
        return out
    out = path.with_suffix(".gif")
    imageio.mimwrite(out, list(frames), duration=1000.0 / fps, loop=0)
    return out
