"""The BEV cache says what it does on stderr: a bar over the clips it builds, and over a long read
that is all cached; a short cached read (predict's chunks) and progress=False stay quiet."""

import numpy as np
import pytest

import model.bev as bev
from curation.pool import load_nuscenes
from tests.builder import VERSION, build_dataset


@pytest.fixture
def own_pool(tmp_path):
    root = str(tmp_path / "ds")
    build_dataset(root)
    return load_nuscenes(root, VERSION)


def test_build_then_long_read_show_bars_and_short_reads_are_quiet(own_pool, capsys, monkeypatch):
    cfg = bev.BEVConfig(half_range=8.0)
    ids = own_pool.clip_ids
    first = bev.load_bev(own_pool, ids, cfg, progress=True)
    err = capsys.readouterr().err
    assert "BEV cache: 100%" in err and f"{len(ids)}/{len(ids)}" in err and "frames_per_s" in err

    assert np.array_equal(bev.load_bev(own_pool, ids, cfg, progress=True), first)
    assert capsys.readouterr().err == ""  # fewer than READ_BAR_MIN_CLIPS, all cached

    monkeypatch.setattr(bev, "READ_BAR_MIN_CLIPS", len(ids))
    assert np.array_equal(bev.load_bev(own_pool, ids, cfg, progress=True), first)
    assert "BEV cache (read): 100%" in capsys.readouterr().err
    bev.load_bev(own_pool, ids, cfg, progress=False)
    assert capsys.readouterr().err == ""
