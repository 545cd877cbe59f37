"""The Ray engine against the local one on a real local Ray instance (2 CPUs, no dashboard)."""

from __future__ import annotations

import os
import subprocess
import sys
import time

import cloudpickle
import numpy as np
import pandas as pd
import pytest

from curation.engine import LocalEngine, ModelRef, make_engine
from curation.errors import ActiveADError, PoolError
from curation.oracle import Oracle
from curation.outputs import save_outputs
from curation.planner import get_planner
from curation.pool import load_pool
from curation.select import activead_selection, clip_scores
from tests.builder import VERSION, build_dataset

pytestmark = pytest.mark.integration
ray = pytest.importorskip("ray")

# the lidar-bev planner barely trained: agent scores sit near 0.1, so εa = 0.1 keeps about half
# of them and SC and AU are not zero
EPS_A = 0.1
cloudpickle.register_pickle_by_value(sys.modules[__name__])


class DieOnce:
    """A fitted planner that kills its Ray worker process (os._exit) the first time it is asked for
    ``clip``, if the marker file exists; the marker is removed first, so the retry succeeds."""

    def __init__(self, fitted, clip: str, marker: str):
        self.fitted, self.clip, self.marker = fitted, clip, marker

    def predict(self, pool, clip_ids):
        if self.clip in clip_ids:
            try:
                os.remove(self.marker)
            except FileNotFoundError:
                pass
            else:
                os._exit(1)
        return self.fitted.predict(pool, clip_ids)


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    """(pool, checkpoint path, fitted lidar-bev) on the test dataset plus 20 random scenes."""
    root = str(tmp_path_factory.mktemp("engine-pool"))
    build_dataset(root, extra_scenes=20)
    pool = load_pool(root, VERSION, progress=False)
    fitted = get_planner("lidar-bev", epochs=1).fit(pool, pool.clip_ids[:4], Oracle(pool), seed=0)
    ckpt = os.path.join(root, "planner.ckpt")
    fitted.save(ckpt)
    return pool, ckpt, get_planner("lidar-bev").load(ckpt)


@pytest.fixture(scope="module")
def engine():
    with make_engine("ray", num_cpus=2, clips_per_batch=4) as eng:
        yield eng
    assert not ray.is_initialized()


@pytest.fixture(scope="module")
def local_run(small):
    pool, ckpt, fitted = small
    o = fitted.predict(pool, pool.clip_ids)
    return o, clip_scores(pool, o, pool.clip_ids, eps_a=EPS_A)


def _same_scores(a: pd.DataFrame, b: pd.DataFrame) -> None:
    """Same ids, ranks and n_frames; normalised criteria and score to 1e-6; the raw sums (AU is in the
    hundreds) to 1e-6 relative: float32 convolutions differ in the last bit with the batch size."""
    assert list(a.index) == list(b.index)
    assert list(a.columns) == list(b.columns)
    for c in a.columns:
        rtol = 1e-6 if c in ("DE", "SC", "AU") else 0.0
        np.testing.assert_allclose(a[c].to_numpy(np.float64), b[c].to_numpy(np.float64), rtol=rtol, atol=1e-6,
                                   err_msg=c)
    assert list(a.sort_values("rank").index) == list(b.sort_values("rank").index)


def test_ray_equals_local(small, engine, local_run, tmp_path):
    pool, ckpt, fitted = small
    o_local, s_local = local_run
    assert (s_local["SC"] > 0).any() and (s_local["AU"] > 0).any()
    cands = pool.clip_ids[4:]

    # inference + criteria in one map_batches, the model loaded from the checkpoint on each actor
    res = engine.predict_and_score(ModelRef(ckpt), pool, cands, eps_a=EPS_A, keep_outputs=True)
    _same_scores(res.scores, clip_scores(pool, o_local, cands, eps_a=EPS_A))
    want = o_local.take(pool.frame_rows(cands))
    np.testing.assert_array_equal(res.outputs.sample_token, want.sample_token)
    np.testing.assert_array_equal(res.outputs.agent_offsets, want.agent_offsets)
    np.testing.assert_allclose(res.outputs.ego_plan, want.ego_plan, atol=1e-5)

    # scoring saved outputs: frame criteria on the workers, reduction on the driver
    path = str(tmp_path / "outputs.npz")
    save_outputs(path, o_local)
    _same_scores(engine.score(pool, path, pool.clip_ids, eps_a=EPS_A), s_local)
    _same_scores(engine.score(pool, o_local, cands, alpha=0.5, beta=2.0, eps_a=EPS_A),
                 LocalEngine().score(pool, o_local, cands, alpha=0.5, beta=2.0, eps_a=EPS_A))

    # predict of an in-memory fitted planner (shipped through the object store) = local predict
    some = pool.clip_ids[::3]
    o_ray = engine.predict(fitted, pool, some)
    want = o_local.take(pool.frame_rows(some))
    np.testing.assert_array_equal(o_ray.sample_token, want.sample_token)
    np.testing.assert_allclose(o_ray.agent_score, want.agent_score, atol=1e-6)
    np.testing.assert_allclose(o_ray.embedding, want.embedding, atol=1e-5)

    sel = engine.activead_selection(pool, o_local, 5, labeled=pool.clip_ids[:4], eps_a=EPS_A)
    ref = activead_selection(pool, o_local, 5, labeled=pool.clip_ids[:4], eps_a=EPS_A)
    assert sel.ids == ref.ids and sel.params == ref.params


def test_killed_actor_is_retried(small, engine, local_run, tmp_path):
    pool, ckpt, fitted = small
    marker = tmp_path / "kill-once"
    marker.write_text("")
    cands = pool.clip_ids[:16]
    victim = cands[9]                              # the third of four shards
    res = engine.predict_and_score(DieOnce(fitted, victim, str(marker)), pool, cands, eps_a=EPS_A)
    assert not marker.exists(), "the worker was never killed"
    _same_scores(res.scores, clip_scores(pool, local_run[0], cands, eps_a=EPS_A))


def test_worker_errors_are_domain_errors(small, engine):
    pool, ckpt, _ = small
    with pytest.raises(PoolError, match="not in this pool"):
        engine.predict(ModelRef(ckpt), pool, ["no-such-clip"])
    with pytest.raises(ActiveADError, match="eps_a"):
        engine.predict_and_score(ModelRef(ckpt), pool, pool.clip_ids, eps_a=2.0)
    with pytest.raises(ActiveADError, match="checkpoint not found"):
        engine.predict(str(pool.source.dataroot) + "/missing.ckpt", pool, pool.clip_ids)


UNREACHABLE = """
import sys
from curation.engine import EngineError, make_engine
try:
    make_engine("ray", address=sys.argv[1])
except EngineError as e:
    print(e)
    sys.exit(3)
"""


@pytest.mark.parametrize("addr", ["127.0.0.1:1", "10.255.255.1:6379"])
def test_unreachable_address_fails_fast(addr):
    """A fresh process (this one already runs Ray): refused and black-holed addresses."""
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, "-c", UNREACHABLE, addr], capture_output=True, text=True, timeout=60)
    dt = time.perf_counter() - t0
    assert p.returncode == 3, p.stderr[-2000:]
    assert addr in p.stdout and "ray start --head" in p.stdout
    assert dt < 30
