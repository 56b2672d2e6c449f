"""Atomic writes: the target is either the old file or the whole new one."""

from __future__ import annotations

import os

import pytest

from torchcranio._files import TEMPORARY_NAME, atomic_write, temporary_path


def test_a_finished_write_replaces_the_target(tmp_path):
    target = tmp_path / "model.safetensors"
    target.write_text("old")
    with atomic_write(target) as tmp:
        assert tmp.parent == target.parent and tmp.suffix == ".safetensors"
        tmp.write_text("new")
        assert target.read_text() == "old"  # not yet visible
    assert target.read_text() == "new"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model.safetensors"]


def test_a_failed_write_keeps_the_old_file_and_leaves_no_temporary(tmp_path):
    target = tmp_path / "report.json"
    target.write_text("old")
    with pytest.raises(RuntimeError), atomic_write(target) as tmp:
        tmp.write_text("half")
        raise RuntimeError("disk full")
    assert target.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["report.json"]


def test_the_temporary_name_carries_stem_and_process():
    tmp = temporary_path("/out/head_3.ply")
    m = TEMPORARY_NAME.match(tmp.name)
    assert m is not None and m.group("stem") == "head_3" and int(m.group("pid")) == os.getpid()
    assert tmp.name.endswith(".ply")
