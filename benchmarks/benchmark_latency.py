"""Side-by-side chunk-policy latency of every method config, interleaved in one process.

    python benchmarks/benchmark_latency.py                       # CPU-budget widths (the papers' UNet widths / 4)
    python benchmarks/benchmark_latency.py --widths paper        # the papers' UNet widths (the yaml configs)
    python benchmarks/benchmark_latency.py --write docs/evaluation.md  # between latency markers
    python benchmarks/benchmark_latency.py --methods colaflow flowpolicy --profile   # where the time goes
    python benchmarks/benchmark_latency.py --methods colaflow_nowrist --exported     # eager vs torch.export
    python benchmarks/benchmark_latency.py --methods colaflow_nowrist colaflow_nowrist:vel_hidden_dim=512  # an ablation
    python benchmarks/benchmark_latency.py --methods colaflow colaflow:wrist_channels_last=false flowpolicy --exported
    python benchmarks/benchmark_latency.py --methods colaflow_nowrist mp1 flowpolicy dp3 --add-records "STUDY"

Each method is built from ``recipes/configs/method/<id>.yaml`` with freshly initialised weights
(latency does not depend on the weight values; latent statistics are fitted on random chunks so
the latent methods can sample). All methods get the same real observation (a MetaWorld
door-open reset with point cloud, wrist and global RGB, ``n_obs_steps`` frames) at batch 1.
Timing follows docs/evaluation.md: ``torch.no_grad``, 10 untimed warm-up calls per method, a fixed torch
thread count, ``time.perf_counter`` around one call of ``method.chunk_policy()`` (observation
TensorDict in, unnormalised ``action_chunk`` out). Calls are interleaved round-robin, the starting
method rotating every round, so slow drift of a shared machine hits all methods alike.
The yaml configs hold the papers' UNet widths (``--widths paper``); ``--widths cpu`` divides each
``down_dims`` by 4, the widths of the CPU comparison runs (the sampler settings stay: 10 DDIM steps for the diffusion methods, one flow step for the flow methods).
``--exported`` adds ``<id>:exported``, the method's chunk policy exported by ``colaflow.export``
and loaded back with ``colaflow.deployable`` (its input check included), timed in the same rounds.
``--compile-wrist`` adds ``<id>:compiled-wrist`` for a method with a wrist camera: its ResNet-18 under
``torch.compile`` (compiled before the timing). The wrist options are method options, e.g.
``colaflow:wrist_channels_last=false`` or ``colaflow:wrist_thread=true`` (docs/findings.md, "Channels-last convolutions ...").
``--add-records STUDY`` appends one record per timed policy to ``benchmarks/results`` (``recipes/report.py
--render`` turns them into the study's table in docs/results.md): the method, the ablation's options as its
variant, the median and p95, and the measurement (``--measurement``, or ``exported`` / ``ResNet-18 compiled``).
"""

from __future__ import annotations

import argparse
import datetime as dt
import os
import platform
import shlex
import sys
import time
from pathlib import Path

import torch
from tensordict import TensorDict

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "recipes" / "configs" / "method"
DEFAULT_METHODS = ("colaflow", "colaflow_nowrist", "colaflow_dp3enc", "vqflow", "flowpolicy", "mp1", "dp3", "idp3",
                   "dp", "rdp", "rdp_vq")
BEGIN, END = "<!-- latency:begin -->", "<!-- latency:end -->"


def method_config(spec: str, widths: str) -> dict:
    """The method config of ``spec``: a config id, optionally with method overrides for an ablation,
    ``colaflow_nowrist:vel_hidden_dim=512[,key=value...]`` (values read as YAML)."""
    import dataclasses

    import yaml

    from colaflow.policies.registry import method_class, registry_id
    from colaflow.training.config_schema import compose_method_config

    cfg_id, _, overrides = spec.partition(":")
    cfg = compose_method_config(cfg_id, CONFIGS.parent)
    options = {f.name for f in dataclasses.fields(method_class(registry_id(cfg)).config_class)}
    for item in filter(None, overrides.split(",")):
        key, eq, value = item.partition("=")
        if not eq or key not in options:
            raise SystemExit(f"--methods {spec}: {item!r} is not KEY=VALUE with an option of method {cfg_id!r} "
                             f"(options: {', '.join(sorted(options))})")
        cfg[key] = yaml.safe_load(value)
    if widths == "cpu" and "down_dims" in cfg:  # the yaml holds the papers' widths
        cfg["down_dims"] = [d // 4 for d in cfg["down_dims"]]
    return cfg


def real_observation(task: str, n_obs_steps: int, seed: int) -> TensorDict:
    """One reset observation of ``task`` with every modality, batch size [1]."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    from envs import make_env

    env = make_env(task, n_obs_steps=n_obs_steps, seed=seed)
    try:
        td = env.reset()
    finally:
        env.close()
    return td.unsqueeze(0).to_tensordict()


def normalizer_for(obs: TensorDict, action_dim: int):
    """Statistics spanning the observation (latency does not depend on their values)."""
    from colaflow import keys
    from colaflow.modules.normalizer import MinMaxNormalizer

    pos = obs[keys.AGENT_POS].reshape(-1, obs[keys.AGENT_POS].shape[-1])
    pcd = obs[keys.POINT_CLOUD].reshape(-1, 3)
    return MinMaxNormalizer({
        keys.AGENT_POS: (pos.min(0).values - 1.0, pos.max(0).values + 1.0),
        keys.POINT_CLOUD: (pcd.min(0).values, pcd.max(0).values),
        keys.ACTION: (-torch.ones(action_dim), torch.ones(action_dim)),
    })


def build(cfg_id: str, widths: str, obs: TensorDict, n_obs_steps: int):
    """A fresh method ready to sample: later stages begun on random chunks (fits latent statistics)."""
    from colaflow import keys
    from colaflow.policies.base import ShapeMeta
    from colaflow.policies.registry import build_method

    a = 4  # MetaWorld action dim
    sm = ShapeMeta(action_dim=a, agent_pos_dim=obs[keys.AGENT_POS].shape[-1],
                   n_points=obs[keys.POINT_CLOUD].shape[-2], n_obs_steps=n_obs_steps)
    method = build_method(method_config(cfg_id, widths), sm, normalizer_for(obs, a))
    fake = obs.expand(8).clone()
    fake.set(keys.ACTION_CHUNK, torch.rand(8, sm.horizon, a, generator=torch.Generator().manual_seed(0)) * 2 - 1)
    for stage in method.stages[1:]:
        method.begin_stage(stage, [fake])
    method.eval()
    return method, method.chunk_policy()


def exported_policy(method, tmp: Path):
    """The method's chunk policy exported and loaded back (``colaflow.deployable``), as a TensorDict callable."""
    from colaflow.deployable import load_exported
    from colaflow.export import write_exported

    program = load_exported(write_exported(method, tmp))

    def call(td: TensorDict) -> TensorDict:
        td.set("action_chunk", program({k: td.get(k) for k in program.input_keys}))
        return td

    return call


def compiled_wrist_policy(method, obs: TensorDict):
    """The method's chunk policy with its wrist ResNet-18 under ``torch.compile`` (compiled here, untimed)."""
    import copy

    twin = copy.deepcopy(method)
    twin.wrist_encoder.net = torch.compile(twin.wrist_encoder.net)
    policy = twin.chunk_policy()
    t0 = time.perf_counter()
    with torch.no_grad():
        policy(obs.clone())
    print(f"torch.compile of the wrist ResNet-18: {time.perf_counter() - t0:.0f} s")
    return policy


def measure(policies: dict, obs: dict, rounds: int, warmup: int,
            device: torch.device | None = None) -> dict[str, list[float]]:
    """Interleaved timing: ``warmup`` untimed calls each, then ``rounds`` round-robin timed calls.

    On CUDA the clock is read after ``torch.cuda.synchronize`` on both sides of each call, so a
    figure is the call's whole GPU work, not its kernel launches."""
    def sync() -> None:
        if device is not None and device.type == "cuda":
            torch.cuda.synchronize(device)

    names = list(policies)
    times: dict[str, list[float]] = {n: [] for n in names}
    with torch.no_grad():
        for n in names:
            for _ in range(warmup):
                policies[n](obs[n].clone())
        for r in range(rounds):
            for n in names[r % len(names):] + names[: r % len(names)]:
                td = obs[n].clone()
                sync()
                t0 = time.perf_counter()
                policies[n](td)
                sync()
                times[n].append((time.perf_counter() - t0) * 1e3)
    return times


def profile(method, policy, obs: TensorDict, calls: int) -> list[tuple[str, float, int]]:
    """Mean time per chunk-policy call spent in each stage of the policy (``stage:<class>``), in each
    submodule of the method (two levels deep) and in the whole call.

    Forward hooks time every call of those modules; nested entries are included in their parents.
    Returns ``(name, ms per chunk-policy call, module calls per chunk-policy call)`` sorted by time.
    """
    from collections import defaultdict

    spent: dict[str, float] = defaultdict(float)
    count: dict[str, int] = defaultdict(int)
    starts: dict[str, list[float]] = defaultdict(list)
    handles = []
    named = [(n, m) for n, m in method.named_modules() if n and n.count(".") <= 1]
    named += [(f"stage:{type(m).__name__}", m) for m in getattr(policy, "module", [])]
    for name, mod in named:
        handles.append(mod.register_forward_pre_hook(lambda m, a, n=name: starts[n].append(time.perf_counter())))

        def done(m, a, out, n=name):
            spent[n] += (time.perf_counter() - starts[n].pop()) * 1e3
            count[n] += 1

        handles.append(mod.register_forward_hook(done))
    total = []
    with torch.no_grad():
        for _ in range(3):
            policy(obs.clone())
        spent.clear()
        count.clear()
        for _ in range(calls):
            t0 = time.perf_counter()
            policy(obs.clone())
            total.append((time.perf_counter() - t0) * 1e3)
    for h in handles:
        h.remove()
    rows = [("(whole call)", sum(total) / calls, 1)]
    rows += sorted(((n, t / calls, count[n] // calls) for n, t in spent.items()), key=lambda r: -r[1])
    return rows


def profile_table(rows: list[tuple[str, float, int]]) -> str:
    whole = rows[0][1]
    lines = ["| module | ms per call | share | calls per chunk |", "|---|---:|---:|---:|"]
    for name, ms, calls in rows:
        if ms >= 0.02 * whole:
            lines.append(f"| {name} | {ms:.2f} | {100 * ms / whole:.0f}% | {calls} |")
    return "\n".join(lines)


def machine() -> str:
    cpu = platform.processor() or "cpu"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{cpu}, {os.cpu_count()} logical cores, {platform.system()} {platform.release()}"


def table(results: dict, ref: str) -> str:
    ref_med = results[ref]["median_ms"] if ref in results else None
    lines = ["| method | params (M) | median ms | p95 ms | median / colaflow |", "|---|---:|---:|---:|---:|"]
    for n, r in results.items():
        ratio = f"{r['median_ms'] / ref_med:.2f}" if ref_med else "n/a"
        lines.append(f"| {n} | {r['params'] / 1e6:.2f} | {r['median_ms']:.2f} | {r['p95_ms']:.2f} | {ratio} |")
    return "\n".join(lines)


def write_section(path: Path, widths: str, text: str) -> None:
    """Replace this width preset's block between the latency markers of ``path`` (other blocks kept)."""
    begin, end = f"{BEGIN[:-4]} {widths} -->", f"{END[:-4]} {widths} -->"
    old = path.read_text() if path.exists() else "# Benchmarks\n"
    block = f"{begin}\n{text}\n{end}"
    if begin in old and end in old:
        new = old[: old.index(begin)] + block + old[old.index(end) + len(end):]
    else:
        new = old.rstrip() + "\n\n" + block + "\n"
    path.write_text(new)


def latency_records(results: dict, study: str, *, widths: str, measurement: str | None, command: str, code: str,
                    budget: str, task: str) -> list[dict]:
    """One run record per timed policy of ``results`` (``main``'s), for ``colaflow.eval.result_records``."""
    from colaflow.eval.result_records import config_hash

    suffixes = {":exported": "exported", ":compiled-wrist": "ResNet-18 compiled"}
    plain = measurement or ("CPU widths" if widths == "cpu" else "papers' widths")
    out = []
    for name, r in results.items():
        spec, what = next(((name[: -len(s)], m) for s, m in suffixes.items() if name.endswith(s)), (name, plain))
        method, _, variant = spec.partition(":")
        out.append({"kind": "run", "study": study, "method": method, "variant": variant, "executor": None,
                    "task": task, "seed": None, "success": None, "measurement": what,
                    "latency_ms": round(r["median_ms"], 2), "latency_p95_ms": round(r["p95_ms"], 2),
                    "params_m": round(r["params"] / 1e6, 2), "budget": budget, "code": code, "command": command,
                    "source": "benchmarks/benchmark_latency.py --add-records, one run",
                    "config_hash": config_hash({"method": method_config(spec, widths)})})
    return out


def main(argv: list[str] | None = None) -> dict:
    from colaflow.eval.latency import summarize_ms

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--methods", nargs="+", default=list(DEFAULT_METHODS),
                   help="config ids (recipes/configs/method), each optionally ID:key=value[,key=value] (an ablation)")
    p.add_argument("--widths", choices=("cpu", "paper"), default="cpu")
    p.add_argument("--rounds", type=int, default=30, help="timed calls per method")
    p.add_argument("--warmup", type=int, default=10)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--n-obs-steps", type=int, default=2)
    p.add_argument("--task", default="metaworld/door-open-v3")
    p.add_argument("--write", type=Path, default=None, help="markdown file to write the table into")
    p.add_argument("--profile", action="store_true", help="per-module time of each method instead of the table")
    p.add_argument("--exported", action="store_true", help="also time each method's torch.export program")
    p.add_argument("--compile-wrist", action="store_true",
                   help="also time each wrist method with its ResNet-18 under torch.compile (<id>:compiled-wrist)")
    p.add_argument("--device", default="cpu", help="auto | cpu | cuda (default cpu: the tables above)")
    p.add_argument("--add-records", metavar="STUDY", default=None,
                   help="append the timings to benchmarks/results as the records of STUDY (its heading in docs/results.md)")
    p.add_argument("--measurement", default=None, help="the records' measurement (default: the widths)")
    p.add_argument("--records", type=Path, default=ROOT / "benchmarks" / "results", help="records folder")
    args = p.parse_args(argv)
    if args.add_records is not None and (args.profile or not args.add_records.strip()):
        raise SystemExit("--add-records needs a study name and the timing table (not --profile)")
    from colaflow.device import resolve_device

    device = resolve_device(args.device)
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    load0 = os.getloadavg()
    obs_full = real_observation(args.task, args.n_obs_steps, seed=0)
    methods, policies, obs = {}, {}, {}
    for cfg_id in args.methods:
        methods[cfg_id], policies[cfg_id] = build(cfg_id, args.widths, obs_full, args.n_obs_steps)
        obs[cfg_id] = obs_full.select(*methods[cfg_id].obs_keys).to(device)
        methods[cfg_id].to(device)
    params = {n: sum(p.numel() for p in m.parameters()) for n, m in methods.items()}
    if args.exported:
        import tempfile

        tmp = Path(tempfile.mkdtemp(prefix="colaflow_export_"))
        for cfg_id in args.methods:
            name = f"{cfg_id}:exported"
            policies[name] = exported_policy(methods[cfg_id], tmp / cfg_id)
            obs[name], params[name] = obs[cfg_id], params[cfg_id]
    if args.compile_wrist:
        for cfg_id in args.methods:
            if getattr(methods[cfg_id], "wrist_encoder", None) is not None:
                name = f"{cfg_id}:compiled-wrist"
                policies[name] = compiled_wrist_policy(methods[cfg_id], obs[cfg_id])
                obs[name], params[name] = obs[cfg_id], params[cfg_id]
    cmd = "python benchmarks/benchmark_latency.py " + shlex.join(argv if argv is not None else sys.argv[1:])
    if args.profile:
        blocks = [f"Per-module time (forward hooks, mean of {args.rounds} calls after 3 warm-ups, "
                  f"`--widths {args.widths}`, torch threads = {torch.get_num_threads()}, load average "
                  f"{os.getloadavg()[0]:.1f}). Command: `{cmd.strip()}`"]
        for n in args.methods:
            blocks += ["", f"**{n}**", "", profile_table(profile(methods[n], policies[n], obs[n], args.rounds))]
        text = "\n".join(blocks)
        print(text)
        if args.write is not None:
            write_section(args.write, f"profile-{args.widths}", text)
        return {}
    times = measure(policies, obs, args.rounds, args.warmup, device)
    load1 = os.getloadavg()
    results = {n: {**summarize_ms(t), "params": params[n]} for n, t in times.items()}
    text = "\n".join([
        f"Chunk-policy latency, `--widths {args.widths}` ({dt.date.today().isoformat()}): batch 1, "
        f"`torch.no_grad`, {args.warmup} warm-up calls per method, {args.rounds} timed calls per method "
        f"interleaved round-robin, torch threads = {torch.get_num_threads()}, torch {torch.__version__}"
        + (f", on {torch.cuda.get_device_name(device)} (CUDA-synchronised timing)." if device.type == "cuda" else "."),
        f"Machine: {machine()}; load average {load0[0]:.1f} at the start, {load1[0]:.1f} at the end "
        "(a shared machine: other jobs ran at the same time).",
        "Weights freshly initialised; observation: one real MetaWorld door-open reset "
        f"(point cloud 512 x 3, wrist and global RGB 84 x 84, {args.n_obs_steps} frames).",
        f"Command: `{cmd.strip()}`",
        "",
        table(results, "colaflow"),
    ])
    print(text)
    if args.write is not None:
        write_section(args.write, args.widths, text)
    if args.add_records is not None:
        from colaflow.eval.result_records import append_records, git_head

        budget = (f"freshly initialised weights, one real {args.task.split('/')[-1]} observation, batch 1, "
                  f"{args.threads} torch thread(s), {args.warmup} warm-up and {args.rounds} interleaved calls per "
                  f"method; load average {load0[0]:.1f}-{load1[0]:.1f} on {os.cpu_count()} cores")
        records = latency_records(results, args.add_records, widths=args.widths, measurement=args.measurement,
                                  command=cmd.strip(), code=git_head(ROOT, "run --add-records in a git checkout"), budget=budget, task=args.task)
        path = append_records(args.records, args.add_records, records)
        print(f"{path}: {len(records)} records added; render the docs with python recipes/report.py --render")
    return results


if __name__ == "__main__":
    main()
