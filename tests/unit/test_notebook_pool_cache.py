"""The notebooks' process-wide pool cache (curation.viz.notebook.open_pool): one read per dataset,
the same Pool as a fresh read, and a fresh read when a file it comes from changes."""

from __future__ import annotations

import json
import os
import threading

import pandas as pd
import pytest

from curation import api
from curation.errors import ActiveADError
from curation.viz import notebook as nb
from tests.builder import VERSION, build_dataset


@pytest.fixture
def root(tmp_path):
    r = str(tmp_path / "ds")
    build_dataset(r, lidar=False)
    nb._POOLS.clear()
    yield r
    nb._POOLS.clear()


def _same(a, b) -> None:
    assert a.fingerprint == b.fingerprint and a.tau_c == b.tau_c and a.source == b.source
    pd.testing.assert_frame_equal(a.clips, b.clips)
    pd.testing.assert_frame_equal(a.frames, b.frames)


@pytest.mark.parametrize("split,tau_c", [(None, 4.0), ("train", 4.0), ("train", 1.5), (None, 0.0)])
def test_cached_pool_equals_a_fresh_read_and_is_reused(root, split, tau_c):
    got = nb.open_pool(root, VERSION, None, split, tau_c)
    _same(got, api.open_pool(root, VERSION, None, split, tau_c))
    assert nb.open_pool(root, VERSION, None, split, tau_c) is got
    assert len(nb._POOLS) == 1  # every split and τc derived from one read


def test_a_changed_table_is_read_again(root):
    first = nb.open_pool(root, VERSION)
    path = os.path.join(root, VERSION, "scene.json")
    scenes = json.load(open(path))
    scenes[0]["description"] = scenes[0]["description"] + ", rain, night"
    with open(path, "w") as f:
        json.dump(scenes, f)
    os.utime(path, ns=(os.stat(path).st_atime_ns, os.stat(path).st_mtime_ns + 10**9))
    second = nb.open_pool(root, VERSION)
    assert second is not first and second.fingerprint != first.fingerprint
    _same(second, api.open_pool(root, VERSION))


def test_a_changed_splits_file_is_read_again(root, tmp_path):
    names = list(api.open_pool(root, VERSION).clips["scene_name"])
    splits = tmp_path / "splits.json"
    splits.write_text(json.dumps({"train": names[:3], "val": names[3:]}))
    a = nb.open_pool(root, VERSION, str(splits), "train")
    assert len(a) == 3
    splits.write_text(json.dumps({"train": names[:2], "val": names[2:]}))
    os.utime(splits, ns=(os.stat(splits).st_atime_ns, os.stat(splits).st_mtime_ns + 10**9))
    assert len(nb.open_pool(root, VERSION, str(splits), "train")) == 2


def test_concurrent_sessions_share_one_read(root, monkeypatch):
    reads = []
    real = api.open_pool

    def counting(*a, **k):
        reads.append(a)
        return real(*a, **k)

    monkeypatch.setattr(api, "open_pool", counting)
    got = []
    threads = [threading.Thread(target=lambda: got.append(nb.open_pool(root, VERSION, None, "train")))
               for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(reads) == 1 and len({id(p) for p in got}) == 1


@pytest.mark.parametrize("args", [(VERSION, None, None, -1.0), (VERSION, None, None, float("nan")),
                                  (None, None, None, 4.0), (VERSION, None, "nosuchsplit", 4.0)])
def test_bad_arguments_are_one_line_errors(root, args):
    version, splits, split, tau_c = args
    with pytest.raises(ActiveADError) as e:
        nb.open_pool(root, version, splits, split, tau_c)
    assert "\n" not in str(e.value)
