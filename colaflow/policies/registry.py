"""Method registry: a method config's ``id`` (or, for a variant, its ``variant_of``) selects a class.

Each entry is ``"module.path:ClassName"``, the module named like the id, imported lazily so a
method's optional dependencies are only needed when it is used. A variant (an ablation) is a
config with its own ``id`` and ``variant_of: <registry id>`` plus the options it changes
(``recipes/configs/method/colaflow_nowrist.yaml``); the class builds itself with ``from_config``.
"""

from __future__ import annotations

import difflib
import importlib
from collections.abc import Mapping
from typing import Any

from colaflow.modules.normalizer import MinMaxNormalizer
from colaflow.policies.base import PolicyMethod, ShapeMeta

METHODS: dict[str, str] = {
    "colaflow": "colaflow.policies.colaflow:ColaFlowMethod",
    "vqflow": "colaflow.policies.vqflow:VQFlowMethod",
    "flowpolicy": "colaflow.policies.flowpolicy:FlowPolicyMethod",
    "mp1": "colaflow.policies.mp1:MP1Method",
    "dp3": "colaflow.policies.dp3:DP3Method",
    "idp3": "colaflow.policies.idp3:IDP3Method",
    "dp": "colaflow.policies.dp:DiffusionPolicyMethod",
    "rdp": "colaflow.policies.rdp:RDPMethod",
}


def method_class(method_id: str) -> type[PolicyMethod]:
    if method_id not in METHODS:
        close = difflib.get_close_matches(method_id, METHODS, n=3)
        hint = f" Did you mean {close}?" if close else ""
        raise ValueError(f"unknown method {method_id!r}.{hint} Known methods: {sorted(METHODS)}; a variant "
                         "config names its method with variant_of")
    module, cls = METHODS[method_id].split(":")
    return getattr(importlib.import_module(module), cls)


def registry_id(cfg: Mapping[str, Any]) -> str:
    """The registry id a method config builds: ``variant_of`` if set, else ``id``."""
    if "id" not in cfg:
        raise ValueError(f"method config needs an 'id' (one of {sorted(METHODS)}, or a variant's own id "
                         "with variant_of: <one of them>)")
    return cfg.get("variant_of") or cfg["id"]


def build_method(cfg: Mapping[str, Any], shape_meta: ShapeMeta, normalizer: MinMaxNormalizer) -> PolicyMethod:
    """Build the method a config names (``cfg`` holds its options and ``id``/``variant_of``)."""
    return method_class(registry_id(cfg)).from_config(cfg, shape_meta, normalizer)

