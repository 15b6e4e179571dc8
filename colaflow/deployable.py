"""Run an exported chunk policy (``colaflow.export``) with torch alone: no training code, no TorchRL.

    from colaflow.deployable import load_exported
    policy = load_exported("exported/")            # policy.pt2 + policy.json
    chunk = policy({"agent_pos": pos, "point_cloud": pcd})   # [B, To, ...] each -> [B, 16, A]

    executor = load_executor("exported/")          # + executor.pt2: the executor the checkpoint was trained for
    action = executor(obs, is_init)                 # [B, A] one action per control step, state kept inside
    executor.held                                   # chunks replaced by the hold chunk so far (non-finite)

This module imports only the standard library and ``torch``; copy it beside the files to run a policy on
a robot computer that has torch and nothing else. See docs/deployment.md.

``torch.export.load`` is not a safe loader by itself: it unpickles some payloads (pickled weights
and constants, opaque objects, sample inputs that fail a restricted load), loads AOTInductor shared
libraries, evaluates symbolic shape expressions with ``sympy.sympify`` (``eval``) and compiles the
program's ``guards_code``. ``check_archive`` reads each archive (``policy.pt2``, ``executor.pt2``) with
torch's own zip reader first and refuses all of these, so only the program torch builds from JSON, raw
tensor records and tensors read with ``torch.load(weights_only=True)`` remain (what ``colaflow.export``
writes); see docs/reliability.md.
"""

from __future__ import annotations

import io
import json
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

EXPORT_FORMAT = "colaflow-exported-policy"
EXPORT_VERSION = 3
READS_VERSIONS = (1, 2, 3)
"""Version 1 recorded the executor as ``n_action_steps`` / ``temporal_ensemble``; a version 2 ``executor.pt2``
returns no ``held`` flag and passes a non-finite chunk through (the caller must check the action)."""
_DTYPES = {"uint8": torch.uint8, "float32": torch.float32}


_TEXT_RECORDS = {"archive_format": "pt2", "archive_version": "0", "byteorder": None, ".data/version": None,
                 ".data/serialization_id": None}
"""Short text records (the value each must hold, None: any short line of letters and digits): the archive layout
this module vouches for is ``archive_format`` pt2, ``archive_version`` 0; another is refused, not guessed."""
_CONFIGS = {"data/weights/model_weights_config.json": ("data/weights/", "weight_"),
            "data/constants/model_constants_config.json": ("data/constants/", "tensor_")}
"""Payload configs: each entry names a raw tensor record (``use_pickle`` false) under the folder, by the prefix."""
_PAYLOAD_KEYS = frozenset({"path_name", "is_param", "use_pickle", "tensor_meta"})
_RAW = re.compile(r"^data/(weights/weight_\d+|constants/tensor_\d+)$")
_OTHER_RECORDS = ("models/model.json", "data/sample_inputs/model.pt")
"""With the text records, the configs and the raw tensors they declare: every record ``torch.export.save`` writes
for a plain exported program (no pickles, no AOTInductor)."""
_TARGETS = ("torch.ops.aten.", "torch.ops.higher_order.cond", "_operator.")
"""Operators an exported colaflow policy calls (ATen ops, the executor's ``torch.cond``, ``operator.mul``...)."""
_GUARD_INPUT = re.compile(r"L(\['[A-Za-z_]\w*'\]|\[\d+\])+(\.(size|stride)\(\)\[\d+\]|\.storage_offset\(\))?")
_GUARD_REST = re.compile(r"(\s+|\d+|==|!=|<=|>=|<|>|\+|-|\*|//|%|\(|\)|and\b|or\b|not\b|True\b|False\b)*")
"""A guard torch compiles as Python: comparisons of input sizes (``L['inputs'][1].size()[0] == ...``) and integers."""
_SYMPY = frozenset("Symbol Integer Rational Float Mul Add Pow Mod FloorDiv CeilDiv CleanDiv CeilToInt FloorToInt TruncToInt "
                   "RoundToInt PythonMod IntTrueDiv FloatTrueDiv ToFloat Max Min Abs Eq Ne Lt Le Gt Ge And Or Not true false "
                   "True False oo zoo nan positive negative integer real nonnegative nonpositive finite".split())
_EXPR_TOKEN = re.compile(r"\s+|'[A-Za-z_]\w*'|\d+(\.\d+)?(e[+-]?\d+)?|[A-Za-z_]\w*|[(),=+\-*/]")
"""A symbolic size torch rebuilds with ``sympy.sympify`` (``eval``): sympy's constructors of symbols and numbers."""


def _safe_guard(code: str) -> bool:
    return _GUARD_REST.fullmatch(_GUARD_INPUT.sub(" 0 ", code)) is not None


def _safe_expr(expr: str) -> bool:
    pos = 0
    while pos < len(expr):
        m = _EXPR_TOKEN.match(expr, pos)
        if m is None:
            return False
        word = m.group()
        if (word[0].isalpha() or word[0] == "_") and word not in _SYMPY and not re.fullmatch(r"[a-z]{1,3}\d+", word):
            return False
        pos = m.end()
    return True


class UnsafeProgramError(ValueError):
    """An exported program whose archive holds something that would be unpickled or run as code on load."""


def _walk(node: Any, path: str = ""):
    """``(path, key, value)`` of every mapping entry of a JSON document."""
    if isinstance(node, dict):
        for k, v in node.items():
            yield path, k, v
            yield from _walk(v, f"{path}/{k}")
    elif isinstance(node, list):
        for i, v in enumerate(node):
            yield from _walk(v, f"{path}/{i}")


def _json_record(reader: Any, name: str, path: Path, fix: str) -> Any:
    try:
        return json.loads(bytes(reader.get_record(name)).decode("utf-8"))
    except (UnicodeDecodeError, ValueError):
        raise UnsafeProgramError(f"{path}: {name} is no JSON document; {fix}") from None


def check_archive(path: str | Path) -> None:
    """Refuse a ``.pt2`` archive that ``torch.export.load`` would unpickle from or run code from (module
    docstring), whatever a torch version makes of its records: every record must be one this function vouches
    for, so the check does not rest on one version's loader. Allowed: the short text records of the layout it
    knows (``_TEXT_RECORDS``), ``models/model.json``, the two payload configs, whose every entry has exactly the
    known keys, ``use_pickle`` false and names a raw tensor record, those raw tensor records (each named by
    an entry, aliased weights by several: read as bytes, never unpickled), and sample inputs that ``torch.load(weights_only=True)``
    reads. Refused: any other record (AOTInductor libraries, custom or opaque objects, legacy ``.pt`` weights, a
    tensor record no config names, which a loader reading weights from disk would ``torch.load``), a text record
    holding anything but a short line (a pickle opcode stream), ``guards_code`` other than input-size comparisons,
    symbolic expressions other than sympy's numbers and symbols, operators other than ATen's and ``operator``'s,
    and names that are not identifiers. Raises ``UnsafeProgramError`` naming the record; reads only."""
    path = Path(path)
    try:
        reader = torch._C.PyTorchFileReader(str(path))  # the reader torch.export.load uses
        records = list(reader.get_all_records())
    except RuntimeError as err:
        raise UnsafeProgramError(f"{path} is not a torch.export archive ({err}); export it again") from None
    except AttributeError:
        raise UnsafeProgramError(f"this torch {torch.__version__} has no torch._C.PyTorchFileReader, so {path} cannot be "
                                 "checked before loading; run it with the torch it was exported with") from None
    fix = "it is not a program colaflow.export writes; export the checkpoint again (recipes/export_policy.py)"
    if len(set(records)) != len(records):
        raise UnsafeProgramError(f"{path} holds a record twice; {fix}")
    declared: set[str] = set()
    for config, (folder, prefix) in _CONFIGS.items():
        if config not in records:
            continue
        doc = _json_record(reader, config, path, fix)
        entries = doc.get("config") if isinstance(doc, dict) and set(doc) == {"config"} else None
        if not isinstance(entries, dict):
            raise UnsafeProgramError(f"{path}: {config} is not the payload config this module knows; {fix}")
        for fqn, payload in entries.items():
            if not isinstance(payload, dict) or set(payload) != _PAYLOAD_KEYS or payload["use_pickle"] is not False:
                what = sorted(payload) if isinstance(payload, dict) else type(payload).__name__
                raise UnsafeProgramError(f"{path}: {fqn} in {config} is not declared a raw tensor (use_pickle false, "
                                         f"keys {sorted(_PAYLOAD_KEYS)}; got {what}), so a loader may unpickle it; {fix}")
            name = f"{folder}{payload['path_name']}"
            if not (isinstance(payload["path_name"], str) and payload["path_name"].startswith(prefix)
                    and _RAW.match(name) and name in records):
                raise UnsafeProgramError(f"{path}: {fqn} in {config} names the record {payload['path_name']!r}, which is "
                                         f"no raw tensor record of the archive; {fix}")
            declared.add(name)
    for name in records:
        if name in _TEXT_RECORDS:
            text = bytes(reader.get_record(name))
            want = _TEXT_RECORDS[name]
            if not re.fullmatch(rb"[A-Za-z0-9_.]{1,64}\n?", text) or (want is not None and text.strip() != want.encode()):
                raise UnsafeProgramError(f"{path}: {name} holds {text[:40]!r}, not the "
                                         f"{'layout ' + repr(want) if want else 'short line'} this module vouches for; {fix}")
        elif not (name in declared or name in _CONFIGS or name in _OTHER_RECORDS):
            raise UnsafeProgramError(f"{path} holds {name!r}, which torch.export.load would unpickle or load as code, or "
                                     f"which no payload config declares a raw tensor; {fix}")
    if "data/sample_inputs/model.pt" in records:
        try:  # torch.export.load retries a failed restricted load without restriction: never let it get there
            torch.load(io.BytesIO(reader.get_record("data/sample_inputs/model.pt")), weights_only=True)
        except Exception:
            raise UnsafeProgramError(f"{path}: data/sample_inputs/model.pt needs unrestricted unpickling (torch.load with "
                                     f"weights_only=True refuses it); {fix}") from None
    if "models/model.json" not in records:
        raise UnsafeProgramError(f"{path} holds no models/model.json; {fix}")
    doc = _json_record(reader, "models/model.json", path, fix)
    for guard in doc.get("guards_code") or []:
        if not isinstance(guard, str) or not _safe_guard(guard):
            raise UnsafeProgramError(f"{path}: models/model.json carries guards_code {str(guard)[:80]!r}, which loading "
                                     f"compiles as Python and which is no input-size check; {fix}")
    for where, key, value in _walk(doc):
        if key == "expr_str" and not (isinstance(value, str) and _safe_expr(value)):
            raise UnsafeProgramError(f"{path}: models/model.json has the shape expression {str(value)[:80]!r} at {where}, "
                                     f"which loading evaluates with sympy and which is no expression of sizes; {fix}")
        if key == "custom_obj_values" and value:
            raise UnsafeProgramError(f"{path}: models/model.json has custom objects at {where}, which loading unpickles; {fix}")
        if key == "target" and isinstance(value, str) and not value.startswith(_TARGETS):
            raise UnsafeProgramError(f"{path}: models/model.json calls {value!r} at {where}; {fix}")
        if key == "name" and isinstance(value, str) and value and not value.isidentifier():
            raise UnsafeProgramError(f"{path}: models/model.json names {value!r} at {where}, not an identifier; {fix}")


class ExportedPolicy:
    """A loaded exported chunk policy: checks each input against the saved specs, then runs the program."""

    def __init__(self, folder: str | Path):
        folder = Path(folder)
        spec_path, program_path = folder / "policy.json", folder / "policy.pt2"
        if not spec_path.exists() or not program_path.exists():
            raise FileNotFoundError(
                f"{folder} is not an exported policy (needs policy.json and policy.pt2); "
                "write one with `python recipes/export_policy.py checkpoint=DIR out=FOLDER`"
            )
        self.spec = json.loads(spec_path.read_text())
        if self.spec.get("format") != EXPORT_FORMAT or self.spec.get("version") not in READS_VERSIONS:
            raise ValueError(f"{spec_path} is format {self.spec.get('format')!r} v{self.spec.get('version')}, "
                             f"expected {EXPORT_FORMAT!r} v{' or v'.join(map(str, READS_VERSIONS))}")
        check_archive(program_path)  # before torch reads it: nothing unpickled, nothing run
        self.program = torch.export.load(str(program_path)).module()
        self.inputs = self.spec["inputs"]
        self.horizon, self.action_dim = int(self.spec["horizon"]), int(self.spec["action_dim"])
        ex = self.spec.get("executor") or {}  # version 1 named the settings n_action_steps / temporal_ensemble
        self.replan_interval = int(ex.get("replan_interval", ex.get("replan_every", self.spec.get("n_action_steps"))))
        self.temporal_ensemble = ex.get("temporal_ensemble", ex.get("ensemble", self.spec.get("temporal_ensemble")))
        # replan_interval: actions of each chunk executed before re-planning; temporal_ensemble: ACT's weight (None:
        # one chunk open loop); gripper_levels: {dims, low, high} of executor.snap_gripper (None: off)
        self.gripper_levels = ex.get("gripper_levels")
        self.n_obs_steps = int(self.spec["n_obs_steps"])
        self.max_batch = self.spec.get("max_batch", 1)  # None: any (a program written before batches: 1)

    @property
    def input_keys(self) -> list[str]:
        return [i["key"] for i in self.inputs]

    def check(self, obs: Mapping[str, torch.Tensor]) -> list[torch.Tensor]:
        """The inputs in program order, after checking keys, shapes, dtypes and finiteness (one clear error)."""
        out = []
        for inp in self.inputs:
            key, shape, dtype = inp["key"], inp["shape"], _DTYPES[inp["dtype"]]
            if key not in obs:
                raise KeyError(f"exported policy needs observation {key!r} [B, {', '.join(map(str, shape))}]")
            x = torch.as_tensor(obs[key])
            if x.dim() != len(shape) + 1 or list(x.shape[1:]) != [int(s) for s in shape]:
                raise ValueError(f"observation {key!r}: expected [B, {', '.join(map(str, shape))}], got {list(x.shape)}")
            if self.max_batch is not None and x.shape[0] > self.max_batch:
                raise ValueError(f"observation {key!r}: the program was exported for batch {self.max_batch}, "
                                 f"got {x.shape[0]}; re-export it (any batch size)")
            if dtype == torch.uint8:
                if x.dtype != torch.uint8:
                    raise ValueError(f"observation {key!r}: expected uint8, got {x.dtype}")
            else:
                x = x.to(torch.float32)
                if not torch.isfinite(x).all():
                    raise ValueError(f"observation {key!r} contains NaN/inf values")
            out.append(x)
        return out

    @torch.no_grad()
    def __call__(self, obs: Mapping[str, torch.Tensor]) -> torch.Tensor:
        """Unnormalised action chunk [B, horizon, A] for an observation dict of batch B."""
        return self.program(*self.check(obs))


class ExportedExecutor(ExportedPolicy):
    """The whole exported executor (``executor.pt2``): one action per call, its state kept here.

    ``executor(obs, is_init)`` -> action [B, A]: ``is_init`` [B] bool marks the rows that start an episode
    (default: every row on the first call, none after). ``reset()`` forgets every row's chunks. ``held`` counts
    the chunks the program replaced by the hold chunk (a non-finite prediction), ``last_held`` [B] flags the rows
    of the latest call (all False for a version 2 program, which has no such output).
    """

    def __init__(self, folder: str | Path):
        super().__init__(folder)
        path = Path(folder) / "executor.pt2"
        if "executor" not in self.spec or not path.exists():
            raise FileNotFoundError(f"{folder} has no exported executor (executor.pt2); re-export the checkpoint with "
                                    "`python recipes/export_policy.py checkpoint=DIR out=FOLDER`")
        self.executor = self.spec["executor"]
        check_archive(path)  # before torch reads it: nothing unpickled, nothing run
        self.step_program = torch.export.load(str(path)).module()
        self.state: tuple[torch.Tensor, torch.Tensor] | None = None
        self.held = 0
        self.last_held: torch.Tensor | None = None

    def reset(self) -> None:
        self.state = None

    @torch.no_grad()
    def __call__(self, obs: Mapping[str, torch.Tensor], is_init: torch.Tensor | None = None) -> torch.Tensor:
        inputs = self.check(obs)
        batch = inputs[0].shape[0]
        if self.state is None or self.state[0].shape[0] != batch:
            shape = self.executor["state"]
            self.state = (torch.zeros(batch, *shape["chunks"]), torch.full((batch, *shape["ages"]), -1))
        init = torch.zeros(batch, dtype=torch.bool) if is_init is None else torch.as_tensor(is_init).reshape(batch)
        action, chunks, ages, *held = self.step_program(*inputs, init.to(torch.bool), *self.state)
        self.state = (chunks, ages)
        self.last_held = held[0] if held else torch.zeros(batch, dtype=torch.bool)
        self.held += int(self.last_held.sum())
        return action


def load_exported(folder: str | Path) -> ExportedPolicy:
    """Load ``policy.pt2`` + ``policy.json`` written by ``colaflow.export.write_exported``."""
    return ExportedPolicy(folder)


def load_executor(folder: str | Path) -> ExportedExecutor:
    """Load the whole executor (``executor.pt2`` + ``policy.pt2`` + ``policy.json``) of an export."""
    return ExportedExecutor(folder)
