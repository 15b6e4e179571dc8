"""MetaWorld's own scripted experts (`metaworld.policies.Sawyer<Task>V3Policy`) as TensorDict modules."""

from __future__ import annotations

import warnings

import numpy as np
import torch
from metaworld.policies import ENV_POLICY_MAP
from metaworld.policies.policy import Policy
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from colaflow import keys


def scripted_policy(name: str) -> Policy:
    """The package's scripted policy for MetaWorld task `name` (e.g. 'peg-insert-side-v3')."""
    try:
        return ENV_POLICY_MAP[name]()
    except KeyError:
        raise ValueError(f"MetaWorld has no scripted policy for {name!r}; known: {sorted(ENV_POLICY_MAP)}") from None


class StateExpert(TensorDictModuleBase):
    """Reads the raw state `observation` [..., D], writes `action` [..., A] float32 in [-1, 1].

    `act` maps one float64 state vector to one action; any batch shape is looped over.
    """

    def __init__(self, act, action_dim: int) -> None:
        super().__init__()
        self.in_keys = [keys.STATE]
        self.out_keys = [keys.ACTION]
        self.act = act
        self.action_dim = int(action_dim)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs = tensordict.get(keys.STATE)
        flat = obs.detach().cpu().reshape(-1, obs.shape[-1]).numpy().astype(np.float64)
        actions = np.stack([np.asarray(self.act(o), dtype=np.float64).reshape(self.action_dim) for o in flat])
        actions = np.clip(actions, -1.0, 1.0).astype(np.float32)
        out = torch.from_numpy(actions).reshape(*obs.shape[:-1], self.action_dim).to(obs.device)
        tensordict.set(keys.ACTION, out)
        return tensordict


def make_metaworld_expert(name: str) -> StateExpert:
    """Expert for MetaWorld task `name`: the scripted policy on the env's `observation`."""
    policy = scripted_policy(name)

    def act(obs: np.ndarray) -> np.ndarray:
        # The policies warn on every large P-gain response; the env clips actions to [-1, 1] anyway.
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message="Constant\\(s\\) may be too high")
            return policy.get_action(obs)

    return StateExpert(act, action_dim=4)
