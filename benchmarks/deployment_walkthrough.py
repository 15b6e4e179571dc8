"""Run docs/deployment.md's "The whole path" block as written, in a fresh folder, at test size.

    python benchmarks/deployment_walkthrough.py [--keep DIR]

Every ``python recipes/X.py`` line of the block gets the settings of ``SMALL`` appended (a few training steps,
tiny widths, one short evaluation episode), so the whole path runs in minutes on a CPU; the ``python -c`` lines
run unchanged. The commands run one after another in a temporary folder (``--keep DIR``: in ``DIR``, kept),
each reading what the previous wrote; the script prints each command's exit status and wall time and exits
non-zero at the first that fails.
"""

from __future__ import annotations

import argparse
import os
import re
import shlex
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "deployment.md"
HEADING = "## The whole path"
TINY_METHOD = {"latent_dim": 4, "enc_embed_dim": 16, "enc_hidden_dim": 16, "dec_hidden_dim": 32, "local_dim": 32,
               "center_dim": 16, "pcd_channels": 16, "pcd_blocks": 1, "n_groups": 16, "group_size": 8,
               "vel_hidden_dim": 32, "vel_blocks": 1, "time_dim": 16}
SMALL = {
    "colaflow_offline.py": ["train.steps.latent=20", "train.steps.flow=20", "train.batch_size=8", "data.episodes=3",
                            "eval.episodes=1", "eval.num_envs=1", "eval.progress=false", "eval.latency_calls=2",
                            "logger=none", *(f"method.{k}={v}" for k, v in TINY_METHOD.items())],
    "deploy.py": ["max_steps=30", "realtime=false", "logger=none"],
    "export_policy.py": [],
}


def doc_commands(doc: Path = DOC, heading: str = HEADING) -> list[str]:
    """The lines of the first ``bash`` block under ``heading`` in ``doc``."""
    text = doc.read_text()
    if heading not in text:
        raise SystemExit(f"{doc.name} has no section {heading!r}")
    block = re.search(r"```bash\n(.*?)```", text[text.index(heading):], re.S)
    if block is None:
        raise SystemExit(f"{doc.name}, {heading!r}: no bash block")
    return [line for line in block.group(1).splitlines() if line.strip()]


def runnable(line: str) -> list[str]:
    """``line`` as an argument list: this interpreter for ``python``, the repository's recipes, ``SMALL`` appended."""
    args = shlex.split(line)
    if args[0] != "python":
        raise SystemExit(f"not a python command: {line}")
    args[0] = sys.executable
    if args[1].startswith("recipes/"):
        args += SMALL[Path(args[1]).name]
        args[1] = str(ROOT / args[1])
    return args


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--keep", type=Path, default=None, help="run in this folder and keep it")
    args = parser.parse_args(argv)
    env = {**os.environ, "PYTHONPATH": str(ROOT), "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    with tempfile.TemporaryDirectory() as tmp:
        folder = args.keep or Path(tmp)
        folder.mkdir(parents=True, exist_ok=True)
        lines = doc_commands()
        for line in lines:
            start = time.perf_counter()
            proc = subprocess.run(runnable(line), cwd=folder, env=env, capture_output=True, text=True)
            print(f"rc={proc.returncode} {time.perf_counter() - start:6.1f} s  {line}", flush=True)
            if proc.returncode != 0:
                print(proc.stdout[-2000:] + proc.stderr[-4000:])
                return 1
    print(f"all {len(lines)} commands of {DOC.name}, {HEADING!r} ran")
    return 0


if __name__ == "__main__":
    sys.exit(main())
