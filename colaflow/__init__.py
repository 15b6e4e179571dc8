"""colaflow: CoLA-Flow Policy (continuous latent action flow matching) as TorchRL components."""

from colaflow.version import __version__


def load_policy(checkpoint_dir, **kwargs):
    """A trained policy as a TorchRL policy (``ChunkExecutor``); see ``colaflow.api.load_policy``."""
    from colaflow.api import load_policy as _load

    return _load(checkpoint_dir, **kwargs)


def policy_env_kwargs(checkpoint_dir):
    """``envs.make_env`` kwargs matching a checkpoint; see ``colaflow.api.policy_env_kwargs``."""
    from colaflow.api import policy_env_kwargs as _kw

    return _kw(checkpoint_dir)


__all__ = ["__version__", "load_policy", "policy_env_kwargs"]
