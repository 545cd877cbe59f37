"""The default pool is never built implicitly by the library: a missing one is one error that says
how to build it, and nothing is written."""

from __future__ import annotations

import os

import pytest

from curation import api
from curation.errors import PoolError
from curation.pool import load_pool
from curation.pool.default import BUILD_HINT, default_pool_root


def test_library_refuses_a_missing_default_pool_and_writes_nothing():
    home = os.environ["ACTIVEAD_HOME"]  # per-test (tests/conftest.py)
    for call in (lambda: load_pool(), lambda: api.open_pool()):
        with pytest.raises(PoolError, match=f"default pool is not built yet.*`{BUILD_HINT}`"):
            call()
    assert not os.path.exists(home) and not default_pool_root().exists()


def test_notebooks_do_not_build_it_either():
    from curation.viz import notebook as nb

    with pytest.raises(PoolError, match=BUILD_HINT):
        nb.open_pool(None, None)


def test_the_build_marker_is_read_as_plain_words_only(tmp_path):
    from curation.pool.default import COMPLETE_MARKER, sim_build_params

    marker = tmp_path / COMPLETE_MARKER
    assert sim_build_params(str(tmp_path)) == {}                                  # not a simulated pool
    marker.write_text("v1.0-sim clips=1000 seed=0\n")
    assert sim_build_params(str(tmp_path)) == {"clips": "1000", "seed": "0"}
    marker.write_text("v1.0-sim clips=1000 seed=0 traffic=1.5 azimuths=720\n")
    assert sim_build_params(str(tmp_path)) == {"clips": "1000", "seed": "0", "traffic": "1.5", "azimuths": "720"}
    for junk in ("", "x", "v clips=<b>9</b> seed=0 traffic=1e99 evil=1", "v traffic=1.2.3 seed=-1"):
        marker.write_text(junk)
        assert set(sim_build_params(str(tmp_path))) <= {"clips", "seed"}
        assert all(v.isdigit() for v in sim_build_params(str(tmp_path)).values())
    marker.write_bytes(b"\xff\xfe not utf-8")
    assert sim_build_params(str(tmp_path)) == {}
