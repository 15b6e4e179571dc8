"""Observation history: a leading time dim [To, ...] on observation keys (docs/architecture.md "Keys", architecture.md).

Built from TorchRL's own transforms: `UnsqueezeTransform` adds the time dim, `CatFrames` (padding
"same") stacks the last `To` frames, repeating the first frame after a reset. The dim is present for
`To = 1` as well, so policies see one layout whatever the history length.
"""

from __future__ import annotations

from collections.abc import Mapping

from torchrl.envs import CatFrames, Transform, UnsqueezeTransform


def history_transforms(key_ndims: Mapping[str, int], n_obs_steps: int) -> list[Transform]:
    """Transforms giving every key in `key_ndims` (key -> number of per-frame dims) a [To, ...] history.

    Keys are grouped by their number of dims, since `CatFrames` stacks along one (negative) dim.
    """
    if n_obs_steps < 1:
        raise ValueError(f"n_obs_steps must be >= 1, got {n_obs_steps}.")
    groups: dict[int, list[str]] = {}
    for key, ndim in key_ndims.items():
        groups.setdefault(int(ndim), []).append(key)
    out: list[Transform] = []
    for ndim, group in sorted(groups.items()):
        dim = -(ndim + 1)
        out.append(UnsqueezeTransform(dim=dim, in_keys=list(group), out_keys=list(group)))
        if n_obs_steps > 1:
            out.append(CatFrames(N=n_obs_steps, dim=dim, in_keys=list(group), out_keys=list(group), padding="same"))
    return out
