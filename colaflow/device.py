"""Where a run computes: ``device=auto|cpu|cuda`` for training, evaluation and the latency benchmark.

``auto`` is CUDA when torch sees a GPU, else the CPU. The CPU path is the project's default and is
unchanged by this module: nothing is moved and no wrapper is added when the device is the CPU.
On CUDA the model and the training windows are moved there once (`place`), and a policy evaluated
in a CPU simulator runs behind `OnDevice`, which moves each observation to the GPU and the result
back to the CPU.
"""

from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

DEVICES = ("auto", "cpu", "cuda")


def resolve_device(name: str | torch.device | None) -> torch.device:
    """``auto`` -> CUDA if available, else CPU; ``cpu``; ``cuda`` or ``cuda:N`` (refused without a GPU)."""
    if isinstance(name, torch.device):
        name = str(name)
    name = "cpu" if name is None else str(name)
    kind = name.split(":", 1)[0]
    if kind not in DEVICES:
        raise ValueError(f"device={name!r} is not one of auto, cpu, cuda (or cuda:N); pick one of those")
    if kind == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if kind == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device={name} but torch sees no CUDA GPU here; use device=auto or device=cpu")
    return torch.device(name)


def place(device: torch.device, module: torch.nn.Module, *windows: Any) -> None:
    """Move a model and its training windows (``WindowIndex``) to ``device``, once, before training."""
    if device.type == "cpu":
        return
    module.to(device)
    for w in windows:
        if w is not None:
            w.to(device)


class OnDevice(TensorDictModuleBase):
    """Run a TensorDict module on ``device`` for callers that live on the CPU (an env's rollout).

    The input is copied to ``device``, the module runs there, and its outputs are written back
    into the caller's TensorDict on the caller's device. Latency measured through this wrapper
    includes both copies, as a robot would see it.
    """

    def __init__(self, module: TensorDictModuleBase, device: torch.device):
        super().__init__()
        self.module = module.to(device)
        self.device = torch.device(device)
        self.in_keys = list(getattr(module, "in_keys", []))
        self.out_keys = list(getattr(module, "out_keys", []))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        out = self.module(tensordict.to(self.device))
        home = tensordict.device or torch.device("cpu")
        keys = self.out_keys or list(out.keys(True, True))
        for k in keys:
            tensordict.set(k, out.get(k).to(home))
        return tensordict
