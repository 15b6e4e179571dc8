"""Demonstration datasets in TorchRL's offline-dataset convention (memmap TED layout).

On disk::

    ROOT/meta.json        format, version, task, env config, episode count, fingerprint, complete
    ROOT/data/            one memmap TensorDict of all frames (TED: obs keys, action, episode, next/...)
    ROOT/progress.json    only while collecting: attempts so far (resume state)
    ROOT/episodes/ep_*/   only while collecting: one memmap folder per accepted episode

Every piece is written to a temporary name and renamed when complete, so a run killed at any
point leaves whole episodes only, and ``DemoWriter`` resumes from them. ``meta.json`` is the
last file written: without it the folder is an incomplete dataset, never a usable one. It lists
every file of ``data/`` with its size and SHA-256 and a fingerprint of every field
(``fields_fingerprint``); ``DemoDataset`` opens the memmaps read-only and refuses a dataset whose
files, sizes, checksums or fingerprints differ (docs/reliability.md). Nothing is unpickled: every
memmap folder is read with ``allow_pickle=False``, so a pickled field is refused, never run.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import TensorStorage
from torchrl.data.datasets.common import BaseDatasetExperienceReplay
from torchrl.data.replay_buffers.samplers import RandomSampler, Sampler

from colaflow import keys
from colaflow.data.files import (
    check_free_space,
    existing_dir,
    remove_orphans,
    write_dir_atomic,
    write_json_atomic,
)
from colaflow.errors import ColaflowError

FORMAT = "colaflow-demos"
VERSION = 1
READ_FROM_ENV = ("control_hz", "gripper_dims", "task_spec")
"""``info`` entries read from the env, not chosen: an unfinished dataset begun before they were recorded resumes."""


class DatasetError(ColaflowError, ValueError):
    """A dataset folder that cannot be used as asked; the message says why and what to do."""


class DatasetExistsError(DatasetError, FileExistsError):
    """A complete dataset is already where a new one would be written."""


class DatasetMissingError(DatasetError, FileNotFoundError):
    """No dataset where one was expected."""


def _read_json(path: Path) -> dict[str, Any]:
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise DatasetError(f"{path} is not valid JSON ({err}); the folder is damaged: collect it again") from err


def dataset_state(root: str | Path) -> str:
    """'missing', 'empty', 'complete', 'incomplete' or 'foreign' (a file where the folder should be is foreign)."""
    root = Path(root)
    if not root.exists():
        return "missing"
    if not root.is_dir():
        return "foreign"
    if (root / "meta.json").exists():
        meta = _read_json(root / "meta.json")
        return "complete" if meta.get("format") == FORMAT and meta.get("complete") else "foreign"
    if (root / "progress.json").exists():
        return "incomplete" if _read_json(root / "progress.json").get("format") == FORMAT else "foreign"
    return "empty" if not any(root.iterdir()) else "foreign"


def fingerprint(data: TensorDictBase) -> str:
    """Content hash of a dataset: episode ids, actions and agent positions (order-sensitive)."""
    h = hashlib.sha256()
    for key in (keys.EPISODE, keys.ACTION, keys.AGENT_POS):
        if key in data.keys():
            h.update(key.encode())
            h.update(data.get(key).contiguous().numpy().tobytes())
    return h.hexdigest()[:16]


def fields_fingerprint(data: TensorDictBase) -> str:
    """Content hash of every field (point clouds and images included): key, dtype, shape and bytes of each
    leaf in sorted key order. ``meta.json`` records it beside ``fingerprint`` (which names the dataset in
    checkpoints and stays as it was), so a dataset read without its file list is still checked whole."""
    h = hashlib.sha256()
    for key in sorted(data.keys(include_nested=True, leaves_only=True), key=str):
        value = data.get(key)
        h.update(str(key).encode())
        if torch.is_tensor(value):
            h.update(f"{value.dtype}{tuple(value.shape)}".encode())
            h.update(value.contiguous().view(torch.uint8).numpy().tobytes() if value.numel() else b"")
        else:
            h.update(repr(value).encode())
    return h.hexdigest()[:16]


def load_frames(folder: Path, what: str) -> TensorDictBase:
    """``TensorDict.load_memmap(folder, mode="r", allow_pickle=False)``: read-only (copy-on-write) and
    never unpickling; a pickled field (which could run code when loaded) or a damaged folder is a
    ``DatasetError`` naming ``what``."""
    try:
        return TensorDict.load_memmap(folder, mode="r", allow_pickle=False)
    except RuntimeError as err:
        if "pickle" in str(err).lower():
            raise DatasetError(f"{what} holds a pickled field, which could run code when loaded; refused, nothing was "
                               "loaded: use a dataset written by colaflow (recipes/collect_demos.py)") from None
        raise DatasetError(f"{what} cannot be read ({err}); the dataset is damaged: collect it again") from err
    except Exception as err:  # damaged or truncated memmap folder
        raise DatasetError(f"{what} cannot be read ({err}); the dataset is damaged: collect it again") from err


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def file_manifest(folder: Path) -> dict[str, dict[str, Any]]:
    """``{relative path: {bytes, sha256}}`` of every file under ``folder``."""
    return {
        str(p.relative_to(folder)): {"bytes": p.stat().st_size, "sha256": _sha256(p)}
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


def _memmap_sizes(td_dir: Path) -> dict[Path, int]:
    """Expected byte size of every ``*.memmap`` file, from the shapes and dtypes in tensordict's meta.json."""
    sizes: dict[Path, int] = {}
    for meta_file in td_dir.rglob("meta.json"):
        for name, info in _read_json(meta_file).items():
            if isinstance(info, dict) and "shape" in info and "dtype" in info:
                dtype = getattr(torch, str(info["dtype"]).removeprefix("torch."), None)
                if isinstance(dtype, torch.dtype):
                    numel = 1
                    for d in info["shape"]:
                        numel *= int(d)
                    sizes[meta_file.parent / f"{name}.memmap"] = numel * dtype.itemsize
    return sizes


def verify_files(data_dir: Path, manifest: Mapping[str, Mapping[str, Any]] | None) -> None:
    """Refuse missing, resized or changed files of ``data_dir`` (before anything maps them).

    Sizes are checked against the shapes tensordict recorded (every dataset) and against
    ``manifest`` (datasets written with one), then the manifest's SHA-256 of each file.
    """
    again = "the dataset is damaged: collect it again (recipes/collect_demos.py) or restore the file"
    for path, expected in _memmap_sizes(data_dir / "td").items():
        if not path.exists():
            raise DatasetError(f"{path} is missing; {again}")
        if path.stat().st_size != expected:
            raise DatasetError(f"{path} holds {path.stat().st_size} bytes, its shape needs {expected}; {again}")
    for rel, info in (manifest or {}).items():
        path = data_dir / rel
        if not path.exists():
            raise DatasetError(f"{path} is missing; {again}")
        if path.stat().st_size != info["bytes"]:
            raise DatasetError(f"{path} holds {path.stat().st_size} bytes, meta.json lists {info['bytes']}; {again}")
        if _sha256(path) != info["sha256"]:
            raise DatasetError(f"{path} does not match its checksum in meta.json; {again}")


class DemoWriter:
    """Resumable, crash-safe writer of successful expert episodes.

    One writer per dataset (``envs.collect.collect`` holds the dataset's lock): on start it removes
    what a killed writer left (temporary episode folders, ``.data.*.tmp``, ``.*.json.*.tmp``).

    Args:
        root: dataset folder.
        task: task name, stored and checked on resume.
        target_episodes: how many accepted episodes make the dataset complete.
        info: extra metadata (env config, expert, seeds) saved in ``meta.json``.
        overwrite: replace an existing complete dataset (otherwise that is an error).
    """

    def __init__(
        self,
        root: str | Path,
        *,
        task: str,
        target_episodes: int,
        info: Mapping[str, Any] | None = None,
        overwrite: bool = False,
    ):
        if target_episodes < 1:
            raise DatasetError(f"episodes must be >= 1, got {target_episodes}")
        self.root = Path(root)
        self.task = task
        self.target = target_episodes
        self.info = dict(info or {})
        state = dataset_state(self.root)
        if state == "complete":
            if not overwrite:
                raise DatasetExistsError(
                    f"{self.root} already holds a complete dataset; pass overwrite=true to replace it "
                    "or choose another out= folder"
                )
            shutil.rmtree(self.root)
            state = "missing"
        if state == "foreign":
            raise DatasetError(
                f"{self.root} exists and is not a colaflow dataset (no meta.json/progress.json of format "
                f"{FORMAT!r}); refusing to write into it. Choose an empty or new out= folder"
            )
        self.episodes_dir = self.root / "episodes"
        self.episodes_dir.mkdir(parents=True, exist_ok=True)
        self.attempts = 0
        if state == "incomplete":
            progress = _read_json(self.root / "progress.json")
            if progress.get("task") != task:
                raise DatasetError(
                    f"{self.root} is an unfinished dataset of task {progress.get('task')!r}, not {task!r}; "
                    "use another out= folder"
                )
            started, now = progress.get("info"), json.loads(json.dumps(self.info))  # as progress.json holds it
            if started is not None:  # what collection began to record later is read from the env, not set
                now = {k: v for k, v in now.items() if k in started or k not in READ_FROM_ENV}
            if started is not None and started != now:
                differ = sorted(k for k in set(started) | set(now) if started.get(k) != now.get(k))
                raise DatasetError(
                    f"{self.root} is an unfinished dataset collected with other settings ({', '.join(differ)}); "
                    "resume it with the same settings, or use another out= folder"
                )
            self.attempts = int(progress.get("attempts", 0))
        for tmp in self.episodes_dir.glob(".*"):  # half-written episodes of a killed run
            shutil.rmtree(tmp, ignore_errors=True)
        remove_orphans(self.root)  # a killed finalize's .data.*.tmp, a killed JSON write's .*.json.*.tmp
        done = self._episode_dirs()
        if done:
            last = _read_json(done[-1] / "episode.json")
            self.attempts = max(self.attempts, int(last["attempt"]) + 1)
        self._write_progress()

    def _episode_dirs(self) -> list[Path]:
        return sorted(p for p in self.episodes_dir.glob("ep_*") if (p / "episode.json").exists())

    def _next_name(self) -> str:
        """A name after every existing episode folder: a deleted episode leaves a gap that is never
        reused, so no accepted episode is overwritten; ``finalize`` numbers the episodes 0..n-1."""
        taken = [int(p.name[3:]) for p in self.episodes_dir.glob("ep_*") if p.name[3:].isdigit()]
        return f"ep_{max(taken, default=-1) + 1:06d}"

    @property
    def n_episodes(self) -> int:
        return len(self._episode_dirs())

    def stored_attempts(self) -> set[int]:
        """The attempt numbers of the accepted episodes on disk (a resumed import skips them)."""
        return {int(_read_json(d / "episode.json")["attempt"]) for d in self._episode_dirs()}

    @property
    def complete(self) -> bool:
        return self.n_episodes >= self.target

    def _write_progress(self) -> None:
        write_json_atomic(
            self.root / "progress.json",
            {"format": FORMAT, "version": VERSION, "task": self.task, "attempts": self.attempts,
             "accepted": self.n_episodes, "target": self.target, "info": self.info},
        )

    def add_episode(self, episode: TensorDictBase, *, attempt: int, seed: int) -> None:
        """Store one accepted episode (batch size [T]) atomically, under a new folder name."""
        if episode.batch_dims != 1 or episode.shape[0] == 0:
            raise DatasetError(f"an episode must have batch size [T] with T > 0, got {tuple(episode.shape)}")
        name = self._next_name()
        check_free_space(self.episodes_dir, episode.bytes(), f"episode {name}")
        episode = episode.clone()
        episode.set(keys.EPISODE, torch.full((episode.shape[0],), int(name[3:]), dtype=torch.int64))

        def fill(tmp: Path) -> None:
            episode.memmap(tmp / "td")
            (tmp / "episode.json").write_text(json.dumps({"attempt": attempt, "seed": seed, "steps": episode.shape[0]}))

        write_dir_atomic(self.episodes_dir / name, fill)
        self.attempts = max(self.attempts, attempt + 1)
        self._write_progress()

    def record_attempt(self, attempt: int) -> None:
        """Count a rejected attempt so a resumed run does not retry the same seed."""
        self.attempts = max(self.attempts, attempt + 1)
        self._write_progress()

    def finalize(self) -> Path:
        """Concatenate the episodes into ``data/``, then write ``meta.json`` (the commit point)."""
        dirs = self._episode_dirs()
        if len(dirs) < self.target:
            raise DatasetError(f"only {len(dirs)} of {self.target} episodes collected; cannot finalize yet")
        eps = [load_frames(d / "td", f"episode folder {d}").to_tensordict() for d in dirs[: self.target]]
        infos = [_read_json(d / "episode.json") for d in dirs[: self.target]]
        for i, e in enumerate(eps):  # episode ids 0..n-1 in folder order, whatever gaps the folders have
            e.set(keys.EPISODE, torch.full((e.shape[0],), i, dtype=torch.int64))
        data = torch.cat(eps, 0)
        check_free_space(self.root, data.bytes(), f"the dataset {self.root / 'data'}")

        def fill(tmp: Path) -> None:
            data.memmap(tmp / "td")

        write_dir_atomic(self.root / "data", fill)
        meta = {
            "format": FORMAT,
            "version": VERSION,
            "task": self.task,
            "complete": True,
            "n_episodes": len(eps),
            "n_frames": int(data.shape[0]),
            "episode_seeds": [i["seed"] for i in infos],
            "episode_lengths": [i["steps"] for i in infos],
            "attempts": self.attempts,
            "fingerprint": fingerprint(data),
            "fields_fingerprint": fields_fingerprint(data),
            "keys": sorted(str(k) for k in data.keys(include_nested=True, leaves_only=True)),
            "files": file_manifest(self.root / "data"),
            **self.info,
        }
        write_json_atomic(self.root / "meta.json", meta)
        shutil.rmtree(self.episodes_dir, ignore_errors=True)
        (self.root / "progress.json").unlink(missing_ok=True)
        return self.root


def load_demo_meta(root: str | Path) -> dict[str, Any]:
    """Read and validate ``meta.json`` of a complete dataset, with errors that say what to do."""
    root = Path(root)
    state = dataset_state(root)
    if state == "missing":
        raise DatasetMissingError(f"no dataset at {root}; collect one with `python recipes/collect_demos.py out={root}`")
    if state == "empty":
        raise DatasetError(f"{root} is an empty folder, not a dataset; collect one with recipes/collect_demos.py")
    if state == "incomplete":
        p = _read_json(root / "progress.json")
        raise DatasetError(
            f"{root} is an unfinished dataset ({p.get('accepted')} of {p.get('target')} episodes); rerun "
            f"`python recipes/collect_demos.py task={p.get('task')} out={root}` to finish it"
        )
    if state == "foreign":
        raise DatasetError(f"{root} is not a colaflow dataset (format {FORMAT!r} v{VERSION} with meta.json)")
    meta = _read_json(root / "meta.json")
    if meta.get("version") != VERSION:
        raise DatasetError(f"{root} has dataset version {meta.get('version')}, this colaflow reads {VERSION}")
    if meta.get("n_episodes", 0) < 1:
        raise DatasetError(f"{root} holds no episodes; collect at least one")
    return meta


class DemoDataset(BaseDatasetExperienceReplay):
    """A complete demonstration dataset as a TorchRL replay buffer over its memmap storage.

    ``sampler`` may be any TorchRL sampler, e.g.
    ``SliceSampler(slice_len=n_obs_steps + 16, traj_key="episode", strict_length=False)``. ``fields_fingerprint``
    is the hash of every field (``fields_fingerprint``): recorded in ``meta.json``, or computed for a dataset older
    than it (whose clouds and images nothing recorded, so only a later change is caught: the run records it).
    """

    def __init__(
        self,
        root: str | Path,
        *,
        batch_size: int | None = None,
        sampler: Sampler | None = None,
        transform=None,
    ):
        self._root = Path(root)
        self.meta = load_demo_meta(self._root)
        data_dir = existing_dir(self._root / "data")
        verify_files(data_dir, self.meta.get("files"))
        data = load_frames(data_dir / "td", str(data_dir))  # copy-on-write: the files never change
        if data.shape[0] != self.meta["n_frames"]:
            raise DatasetError(
                f"{self._root} is truncated: meta.json lists {self.meta['n_frames']} frames, data/ holds "
                f"{data.shape[0]}; collect it again"
            )
        if fingerprint(data) != self.meta.get("fingerprint"):
            raise DatasetError(
                f"{data_dir} does not match the fingerprint in {self._root / 'meta.json'} (episodes, actions or "
                "agent positions changed); the dataset is damaged: collect it again"
            )
        # the hash of every field: recorded (its files' checksums vouch for it), else computed (the oldest layout
        # records none, so a run trained on it records this and a resume on changed clouds or images is refused)
        self.fields_fingerprint = self.meta.get("fields_fingerprint")
        if "files" not in self.meta or self.fields_fingerprint is None:
            computed = fields_fingerprint(data)
            if self.fields_fingerprint is not None and computed != self.fields_fingerprint:
                raise DatasetError(
                    f"{data_dir} does not match fields_fingerprint in {self._root / 'meta.json'} (a field changed: point "
                    "clouds, images or another key); the dataset is damaged: collect it again"
                )
            self.fields_fingerprint = computed
        super().__init__(
            storage=TensorStorage(data),
            sampler=sampler if sampler is not None else RandomSampler(),
            batch_size=batch_size,
            transform=transform,
        )

    @property
    def data_path_root(self) -> Path:
        return self._root

    @property
    def data_path(self) -> Path:
        return self._root / "data"

    def _is_downloaded(self) -> bool:
        return (self._root / "meta.json").exists()

    @property
    def frames(self) -> TensorDictBase:
        """All frames as one TensorDict (memmap-backed)."""
        return self._storage._storage

    def episode_ids(self) -> torch.Tensor:
        return self.frames.get(keys.EPISODE)



def check_dataset_for_run(root: str | Path, meta: Mapping[str, Any], *, task: str, episodes: int,
                          obs_keys: Sequence[str] = ()) -> None:
    """Refuse a dataset that is not the one a run asks for: another task, another episode count,
    or without an observation key the method reads. The message names the mismatch and the fix."""
    if meta.get("task") != task:
        raise DatasetError(f"data.dir={root} holds demonstrations of {meta.get('task')!r}, but task={task!r}; {_FIX}")
    if meta.get("n_episodes") != episodes:
        raise DatasetError(
            f"data.dir={root} holds {meta.get('n_episodes')} episodes, but data.episodes={episodes}; set "
            f"data.episodes={meta.get('n_episodes')} to use them all, or {_FIX}"
        )
    check_dataset_keys(root, meta, obs_keys)


def check_dataset_keys(root: str | Path, meta: Mapping[str, Any], obs_keys: Sequence[str]) -> None:
    """Refuse a dataset without an observation key a method reads (a modality it was not collected with)."""
    stored = {str(k) for k in meta.get("keys", [])}
    missing = [k for k in obs_keys if k not in stored]
    if missing:
        raise DatasetError(
            f"data.dir={root} has no {missing} (it holds {sorted(k for k in stored if not k.startswith('('))}), "
            f"which the method reads; collect with those modalities, or {_FIX}"
        )


_FIX = "point data.dir= at a dataset of this run, or collect one (recipes/collect_demos.py)"
