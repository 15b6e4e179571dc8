"""Method registry: ``method.name`` in a config selects a ``PolicyMethod`` class.

Each entry is ``"module.path:ClassName"`` and is imported lazily, so a method's optional
dependencies are only needed when it is used. The class must provide
``from_config(cfg: dict, shape_meta: ShapeMeta, normalizer: MinMaxNormalizer) -> PolicyMethod``.
Variants (ablations) are configs that reuse a class with other options; see
``recipes/configs/method/``.
"""

from __future__ import annotations

import difflib
import importlib
from collections.abc import Mapping
from typing import Any

from colaflow.modules.normalizer import MinMaxNormalizer
from colaflow.policies.base import PolicyMethod, ShapeMeta

METHODS: dict[str, str] = {
    "colaflow": "colaflow.policies.colaflow_method:ColaFlowMethod",
    "flowpolicy": "colaflow.policies.flowpolicy:FlowPolicyMethod",
    "dp3": "colaflow.policies.diffusion3d:DP3Method",
    "idp3": "colaflow.policies.diffusion3d:DP3Method",
    "dp": "colaflow.policies.diffusion2d:DiffusionPolicyMethod",
    "rdp": "colaflow.policies.rdp:RDPMethod",
    "vqflow": "colaflow.policies.vqflow:VQFlowMethod",
}


def method_class(name: str) -> type[PolicyMethod]:
    if name not in METHODS:
        close = difflib.get_close_matches(name, METHODS, n=3)
        hint = f" Did you mean {close}?" if close else ""
        raise ValueError(f"unknown method {name!r}.{hint} Known methods: {sorted(METHODS)}")
    module, cls = METHODS[name].split(":")
    return getattr(importlib.import_module(module), cls)


def build_method(cfg: Mapping[str, Any], shape_meta: ShapeMeta, normalizer: MinMaxNormalizer) -> PolicyMethod:
    """Build the method named by ``cfg['name']`` (``cfg`` holds its options)."""
    if "name" not in cfg:
        raise ValueError(f"method config needs a 'name' (one of {sorted(METHODS)})")
    opts = {k: v for k, v in cfg.items() if k != "id"}  # ``id`` names the variant (results, folders)
    return method_class(cfg["name"]).from_config(opts, shape_meta, normalizer)
