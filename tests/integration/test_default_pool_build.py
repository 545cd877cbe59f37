"""`build_default_pool` publishes a complete pool or nothing: a stale incomplete folder is replaced, a
pool that another process finished first is kept, and no private folder is left beside it. The real
builder runs, with 2 clips instead of 1,000."""

import os

import pytest

import curation.sim as sim
from curation.io import TMP_TAG
from curation.pool import load_nuscenes
from curation.pool.default import COMPLETE_MARKER, DEFAULT_VERSION

pytestmark = pytest.mark.integration
real_build = sim.build_pool


def _small(monkeypatch, before=None):
    def build(out, **kw):
        if before is not None:
            before()
        return real_build(out, **{**kw, "clips": 2, "workers": 1})
    monkeypatch.setattr(sim, "build_pool", build)


def _siblings(root):
    return [n for n in os.listdir(os.path.dirname(root)) if TMP_TAG in n]


def test_a_stale_folder_is_replaced_by_a_complete_pool(tmp_path, monkeypatch):
    root = str(tmp_path / "default")
    os.makedirs(root)
    open(os.path.join(root, "left-from-a-killed-build"), "w").close()
    _small(monkeypatch)
    sim.build_default_pool(root, progress=False)
    assert os.path.exists(os.path.join(root, COMPLETE_MARKER))
    assert not os.path.exists(os.path.join(root, "left-from-a-killed-build")) and _siblings(root) == []
    assert len(load_nuscenes(root, DEFAULT_VERSION).clip_ids) == 2
    assert os.stat(root).st_mode & 0o777 == 0o755


def test_a_pool_another_process_finished_first_is_kept(tmp_path, monkeypatch):
    root = str(tmp_path / "default")

    def other_process_finishes_first():  # it publishes while this build runs
        os.makedirs(root)
        for name in (COMPLETE_MARKER, "first"):
            open(os.path.join(root, name), "w").close()

    _small(monkeypatch, before=other_process_finishes_first)
    sim.build_default_pool(root, progress=False)
    assert sorted(os.listdir(root)) == sorted([COMPLETE_MARKER, "first"]) and _siblings(root) == []
