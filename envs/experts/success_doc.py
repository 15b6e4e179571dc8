"""The writer of docs/experts.md: each suite's `## <Suite>` section, replaced on its own.

Used by `recipes/expert_success.py` (MetaWorld, long horizon) and `recipes/adroit_expert_success.py`
(Adroit), which measure the experts' success and format their section.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

TITLES = {"metaworld": "MetaWorld", "adroit": "Adroit", "longhorizon": "Long horizon"}
"""The section title of each suite."""


DOC_HEAD = """# Expert demonstrations

Experts write `action` for an env made by `envs.make_env(task)`; `envs.make_expert(task, env)` returns
them as TensorDict modules. MetaWorld uses the package's scripted `Sawyer<Task>V3Policy` (from
`metaworld.policies.ENV_POLICY_MAP`) on the raw `observation`; Adroit uses the heuristic controllers
of `envs/experts/adroit.py`, which read privileged simulator state. Demonstrations keep only
successful episodes (`recipes/collect_demos.py`).

"""

METAWORLD_PLACEHOLDER = """## MetaWorld

Not measured yet: run `python recipes/expert_success.py --suite metaworld`.
"""

ADROIT_PLACEHOLDER = """## Adroit

Rows for door, hammer, pen and relocate come from `python recipes/adroit_expert_success.py`.
"""


def update_doc(path: Path, title: str, text: str) -> None:
    """Replace (or add) the `## <title>` section of the doc (a suite's title: `TITLES`), keeping the rest."""
    doc = path.read_text() if path.exists() else DOC_HEAD + METAWORLD_PLACEHOLDER + "\n" + ADROIT_PLACEHOLDER
    pattern = re.compile(rf"^## {re.escape(TITLES.get(title, title))}\n.*?(?=^## |\Z)", re.S | re.M)
    if pattern.search(doc):
        doc = pattern.sub(lambda _: text + "\n", doc, count=1)
    else:
        doc = doc.rstrip("\n") + "\n\n" + text
    path.write_text(doc.rstrip("\n") + "\n")


def write_section(path: Path, title: str, text: str, rows: list[dict], json_path: Path | None = None) -> None:
    """Write the section ``text`` titled ``title`` (or a suite's `TITLES` key) into the doc at ``path`` (`update_doc`) and, when
    ``json_path`` is given, the per-task ``rows`` as JSON there."""
    update_doc(path, title, text)
    if json_path:
        json_path.parent.mkdir(parents=True, exist_ok=True)
        json_path.write_text(json.dumps(rows, indent=1))
    print(f"wrote {path}")
