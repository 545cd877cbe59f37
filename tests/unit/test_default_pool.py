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


def test_a_linked_default_pool_without_a_complete_pool_is_one_line_and_kept(tmp_path):
    """A symlink at the default pool's place (a pool on another disk, not yet built there) used to
    crash in rmtree; it is named, never removed and never built through."""
    from curation.sim import build_default_pool
    target = tmp_path / "elsewhere"
    target.mkdir()
    (target / "mine.txt").write_text("x")
    link = tmp_path / "pools" / "default"
    link.parent.mkdir()
    link.symlink_to(target)
    with pytest.raises(PoolError, match=r"is a symbolic link to .*elsewhere, which holds no complete pool") as e:
        build_default_pool(str(link), progress=False)
    assert "\n" not in str(e.value)
    assert link.is_symlink() and os.listdir(target) == ["mine.txt"]
