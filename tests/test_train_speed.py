"""benchmarks/train_speed.py: each stage timed in full precision and under bf16 autocast on a real dataset."""

from __future__ import annotations

import re

import pytest
from conftest import load_script

TOOL = load_script("benchmarks/train_speed.py")


def test_both_precisions_are_timed_per_stage_and_written(tiny_dataset, tmp_path):
    out = tmp_path / "speed.md"
    text = TOOL.main([str(tiny_dataset), "--steps", "2", "--rounds", "1", "--out", str(out)])
    assert out.read_text() == text
    rows = {m.group(1): m.groups()[1:] for m in re.finditer(r"\| (\w+) \| ([\d.]+) \| ([\d.]+) \| ([\d.]+)x \|", text)}
    assert set(rows) == {"latent", "flow"}
    for full, bf16, ratio in rows.values():
        assert float(full) > 0 and float(bf16) > 0
        assert float(ratio) == pytest.approx(float(bf16) / float(full), abs=0.01)


def test_a_folder_without_a_dataset_is_refused_in_one_line(tmp_path):
    with pytest.raises(SystemExit, match="is not a dataset folder"):
        TOOL.main([str(tmp_path)])
