"""Experts that write `action` for an env made by `envs.make_env` (docs/architecture.md "Environments").

MetaWorld: the package's scripted `Sawyer<Task>V3Policy` on `observation`. Adroit: the heuristic
controllers of `envs.experts.adroit`, which read privileged simulator state from the gym env.
"""

from __future__ import annotations

from tensordict.nn import TensorDictModuleBase
from torchrl.envs import EnvBase, GymWrapper, TransformedEnv

from envs.experts.metaworld import StateExpert, make_metaworld_expert
from envs.registry import parse_task


def gym_env_of(env: EnvBase):
    """The gymnasium env under a TransformedEnv/GymWrapper made by `envs.make_env`."""
    base = env.base_env if isinstance(env, TransformedEnv) else env
    if not isinstance(base, GymWrapper):
        raise TypeError(
            f"expected an env from envs.make_env (a TransformedEnv over a GymWrapper), got {type(base).__name__}; "
            "build the expert per worker env, not for a batched env"
        )
    return base._env


def make_expert(task: str, env: TransformedEnv) -> TensorDictModuleBase:
    """Expert for `task` acting in `env` (made by `envs.make_env(task)`); writes `action` float32."""
    suite, name = parse_task(task)
    if suite == "metaworld":
        return make_metaworld_expert(name)
    from envs.experts.adroit import make_adroit_expert

    gym_env = gym_env_of(env)
    act = make_adroit_expert(name, gym_env)
    return StateExpert(act, action_dim=gym_env.action_space.shape[0])


__all__ = ["StateExpert", "gym_env_of", "make_expert"]
