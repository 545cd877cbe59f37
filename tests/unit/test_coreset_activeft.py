"""k-center greedy (Coreset) against brute force, ActiveFT, clip embeddings."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from curation.errors import OutputsError, SelectionError
from curation.outputs import PlannerOutputs
from curation.pool import load_pool
from curation.select import activeft, activeft_selection, clip_embeddings, coreset_selection, k_center_greedy
from curation.select.coreset import _sq_dist_to_set


def brute_force_greedy(X, labeled, n, first=None):
    """Farthest-first with the full float64 distance matrix."""
    D = np.linalg.norm(X[:, None] - X[None], axis=-1)
    centres = list(np.flatnonzero(labeled))
    out = []
    if not centres:
        centres, out = [first], [first]
    while len(out) < n:
        d = D[:, centres].min(1)
        d[centres] = -1
        u = int(np.argmax(d))
        centres.append(u)
        out.append(u)
    return out, D



@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), N=st.integers(2, 40), dim=st.integers(1, 6),
       n_lab=st.integers(0, 5), frac=st.floats(0, 1))
def test_k_center_matches_brute_force(seed, N, dim, n_lab, frac):
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(N, dim)).astype(np.float32)
    labeled = np.zeros(N, bool)
    labeled[rng.choice(N, min(n_lab, N - 1), replace=False)] = True
    n = int(frac * (N - labeled.sum()))
    got = k_center_greedy(X, labeled, n, seed=seed)
    first = int(np.random.default_rng(seed).integers(N)) if not labeled.any() else None
    if n == 0:
        assert got.size == 0
        return
    ref, D = brute_force_greedy(X.astype(np.float64), labeled, n, first)
    # compare step by step; stop if the reference had a near-tie at that step
    centres = list(np.flatnonzero(labeled)) or [first]
    for t, (g, r) in enumerate(zip(got.tolist(), ref, strict=True)):
        if t == 0 and not labeled.any():
            assert g == r
            continue
        d = D[:, centres].min(1)
        d[centres] = -1
        top2 = np.sort(d)[-2:]
        if top2[1] - top2[0] < 1e-4:
            break
        assert g == r
        centres.append(r)
    assert not labeled[got].any() and len(set(got.tolist())) == n


def test_k_center_is_within_twice_the_optimal_radius():
    rng = np.random.default_rng(1)
    for _ in range(5):
        X = rng.normal(size=(9, 2)).astype(np.float32)
        D = np.linalg.norm(X[:, None].astype(np.float64) - X[None], axis=-1)
        got = k_center_greedy(X, np.zeros(9, bool), 3, seed=0)
        radius = D[:, got].min(1).max()
        opt = min(D[:, list(c)].min(1).max() for c in itertools.combinations(range(9), 3))
        assert radius <= 2 * opt + 1e-6


def test_chunked_distance_to_labeled_set_equals_direct():
    rng = np.random.default_rng(0)
    X = rng.normal(size=(257, 5)).astype(np.float32)
    C = X[rng.choice(257, 40, replace=False)]
    sq = (X * X).sum(1)
    got = _sq_dist_to_set(X, sq, C, chunk=16)
    ref = ((X[:, None].astype(np.float64) - C[None]) ** 2).sum(-1).min(1)
    np.testing.assert_allclose(got, ref, atol=1e-4)


def test_k_center_labeled_are_centres_and_budget_checked():
    X = np.array([[0.0], [1.0], [10.0], [11.0], [5.0]], np.float32)
    lab = np.array([True, False, False, False, False])
    assert k_center_greedy(X, lab, 2).tolist() == [3, 4]   # 11 is farthest from 0, then 5
    with pytest.raises(SelectionError, match="larger than the 4 unlabeled"):
        k_center_greedy(X, lab, 5)


def test_activeft_distinct_seeded_and_covering():
    rng = np.random.default_rng(0)
    centres = rng.normal(size=(5, 16)) * 4
    X = (centres[rng.integers(0, 5, 300)] + rng.normal(size=(300, 16)) * 0.3).astype(np.float32)
    a = activeft(X, 5, seed=1, max_iter=100)
    assert len(set(a.tolist())) == 5 and a.min() >= 0 and a.max() < 300
    np.testing.assert_array_equal(a, activeft(X, 5, seed=1, max_iter=100))
    owner = np.argmax(X @ centres.T / np.linalg.norm(centres, axis=1), 1)
    cover = [len(set(owner[activeft(X, 5, seed=s, max_iter=i, lr=1e-2)].tolist())) for s in range(6)
             for i in (0, 150)]
    untrained, trained = np.array(cover[::2]), np.array(cover[1::2])
    assert (trained >= untrained).all() and trained.sum() > untrained.sum()   # optimising spreads the picks
    b = activeft(X, 300, seed=0, max_iter=2, batch_size=50)   # every row exactly once, mini-batches
    assert sorted(b.tolist()) == list(range(300))
    with pytest.raises(SelectionError):
        activeft(X, 301)


@pytest.fixture(scope="module")
def pool(dataset):
    root, version, _ = dataset
    return load_pool(root, version, progress=False)


def _outputs(pool, emb):
    F = len(pool.frames)
    return PlannerOutputs(sample_token=pool.frames["sample_token"].to_numpy(),
                          ego_plan=np.zeros((F, 3, 6, 2)), agent_offsets=np.zeros(F + 1, np.int64),
                          agent_xy=np.zeros((0, 2)), agent_score=np.zeros(0), agent_class=np.zeros(0),
                          agent_traj=np.zeros((0, 6, 6, 2)), agent_mode_prob=np.zeros((0, 6)), embedding=emb)


def test_clip_embeddings_are_frame_means(pool):
    F = len(pool.frames)
    emb = np.random.default_rng(0).normal(size=(F, 3)).astype(np.float32)
    o = _outputs(pool, emb)
    ids = pool.clip_ids[::-1]
    got = clip_embeddings(pool, o.take(np.arange(F)[::-1]), ids)
    for i, cid in enumerate(ids):
        sl = pool.clip_slices[cid]
        np.testing.assert_allclose(got[i], emb[sl].mean(0), rtol=1e-5)
    with pytest.raises(OutputsError, match="embedding"):
        clip_embeddings(pool, _outputs(pool, None), ids)
    rows = np.flatnonzero(pool.frames["clip_id"].to_numpy() != ids[0])
    with pytest.raises(OutputsError, match=rf"1 clip\(s\) whose embeddings are read; first {ids[0]}"):
        clip_embeddings(pool, o.take(rows), ids)


def test_coreset_and_activeft_on_pool(pool):
    F = len(pool.frames)
    emb = np.random.default_rng(3).normal(size=(F, 8)).astype(np.float32)
    o = _outputs(pool, emb)
    lab = pool.clip_ids[:2]
    c = coreset_selection(pool, o, 3, labeled=lab, seed=0)
    assert c.strategy == "coreset" and len(c.ids) == 3 and not set(c.ids) & set(lab)
    assert c.ids == coreset_selection(pool, o, 3, labeled=lab, seed=0).ids
    a = activeft_selection(pool, o, 3, labeled=lab, seed=2, max_iter=20)
    assert a.strategy == "activeft" and len(set(a.ids)) == 3 and not set(a.ids) & set(lab)
    assert a.ids == activeft_selection(pool, o, 3, labeled=lab, seed=2, max_iter=20).ids
    assert a.params["seed"] == 2 and a.params["temperature"] == 0.07
    with pytest.raises(SelectionError, match="larger than"):
        coreset_selection(pool, o, 5, labeled=lab)


def test_a_planted_embedding_cache_entry_is_trained_again(pool, tmp_path):
    """The label-free encoder's cache entry is read through curation.io.read_npy: a header whose size
    overflows, garbage, NaNs or another shape are trained again (the same bytes) and rewritten."""
    from curation.select.encoder import label_free_embeddings
    from tests.builder import npy_header

    def sensors(pool, ids):
        n = int(pool.clips.loc[ids, "n_frames"].sum())
        return (np.random.default_rng(0).random((n, 1, 32, 32)) > 0.7).astype(np.float32)

    ref = label_free_embeddings(pool, sensors, seed=0, cache_dir=str(tmp_path), epochs=1)
    (entry,) = [p for p in tmp_path.iterdir() if p.name.startswith("ae-")]
    n = len(pool.clips)
    for planted in (npy_header((n, 2**62), "<f4") + b"\0" * 64, b"garbage",
                    np.full_like(ref, np.nan), ref[:, :-1].copy()):
        if isinstance(planted, bytes):
            entry.write_bytes(planted)
        else:
            np.save(entry, planted)
        assert label_free_embeddings(pool, sensors, seed=0, cache_dir=str(tmp_path), epochs=1).tobytes() == ref.tobytes()
        assert np.load(entry).tobytes() == ref.tobytes()  # rewritten
