"""Ego-Diversity allocation and picks, Random (DESIGN.md §3)."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from curation.errors import SelectionError
from curation.pool import load_pool
from curation.select import allocate, ego_diversity, random_selection
from curation.select.diversity import diversity_pick, largest_remainder, regular_picks

SUBSETS = ("DS", "DR", "NS", "NR")
CATS = ("L", "R", "O", "S")


def _counts(d):
    return pd.Series(d)


def test_design_first_level_check():
    t = allocate(_counts({("DS", "S"): 491, ("DR", "S"): 125, ("NS", "S"): 71, ("NR", "S"): 13}), 70, 0.5)
    assert t["subset"].tolist() == ["DS", "DR", "NS", "NR"]
    assert t["quota"].tolist() == [34, 17, 13, 6]
    assert t["available"].tolist() == [491, 125, 71, 13]
    assert t["P"].sum() == pytest.approx(1.0)


def test_first_level_holds_when_split_into_categories():
    c = {("DS", "S"): 300, ("DS", "L"): 100, ("DS", "R"): 80, ("DS", "O"): 11, ("DR", "S"): 100,
         ("DR", "L"): 25, ("NS", "S"): 71, ("NR", "S"): 10, ("NR", "R"): 3}
    t = allocate(_counts(c), 70, 0.5)
    assert t.groupby("subset", sort=False)["quota"].sum().to_dict() == {"DS": 34, "DR": 17, "NS": 13, "NR": 6}
    # second level in DS: P ∝ sqrt(n), quota 34 split by largest remainder
    ds = t[t.subset == "DS"].set_index("category")
    w = np.sqrt([100, 80, 11, 300])
    assert ds.loc[["L", "R", "O", "S"], "quota"].tolist() == largest_remainder(34 * w / w.sum(), 34).tolist()


def test_capping_redistributes_in_proportion_to_p():
    # γ = 0: four subsets get 25 each of 100, but NR holds 2 and NS 5: 18 + 20 go to DS and DR (equal P)
    c = {("DS", "S"): 500, ("DR", "S"): 500, ("NS", "S"): 5, ("NR", "S"): 2}
    t = allocate(_counts(c), 100, 0.0).set_index("subset")
    assert t["quota"].to_dict() == {"DS": 47, "DR": 46, "NS": 5, "NR": 2}


def test_largest_remainder_ties_go_to_the_earlier_leaf():
    assert largest_remainder(np.array([0.5, 0.5, 0.5, 0.5]), 2).tolist() == [1, 1, 0, 0]
    assert largest_remainder(np.array([1 / 3] * 3), 1).tolist() == [1, 0, 0]
    assert largest_remainder(np.array([2.7, 0.2, 0.1]), 3).tolist() == [3, 0, 0]


def test_regular_interval_positions():
    # one leaf of 10 clips (speeds 0..9), q = 3: positions floor((j + 1/2)·10/3) = 1, 5, 8
    leaf = np.zeros(10, dtype=int)
    speed = np.arange(10.0)[::-1]          # row r has speed 9 - r
    rows = regular_picks(leaf, speed, None, np.array([3]))
    assert (9 - rows).tolist() == [1, 5, 8]


@settings(max_examples=100, deadline=None)
@given(sizes=st.lists(st.integers(0, 40), min_size=1, max_size=8), data=st.data())
def test_regular_picks_with_offsets(sizes, data):
    # a start u per leaf: q distinct rows of that leaf, one in each interval [k·m/q, (k+1)·m/q) of its
    # speed order; u = ½ is the method's positions exactly
    sizes = np.array(sizes)
    quota = np.array([data.draw(st.integers(0, m)) for m in sizes])
    u = np.array([data.draw(st.floats(0, 1, exclude_max=True)) for _ in sizes])
    leaf = np.repeat(np.arange(sizes.size), sizes)
    perm = np.random.default_rng(0).permutation(leaf.size)
    leaf, speed = leaf[perm], np.random.default_rng(1).random(leaf.size)
    rows = regular_picks(leaf, speed, None, quota, u)
    assert np.bincount(leaf[rows], minlength=sizes.size).tolist() == quota.tolist()
    assert np.unique(rows).size == rows.size
    for lf in np.flatnonzero(quota):
        mine = rows[leaf[rows] == lf]
        rank = np.argsort(np.argsort(speed[leaf == lf]))[np.searchsorted(np.flatnonzero(leaf == lf), mine)]
        k = np.arange(quota[lf])
        assert (rank >= np.floor(k * sizes[lf] / quota[lf])).all() and (rank < (k + 1) * sizes[lf] / quota[lf]).all()
    half = regular_picks(leaf, speed, None, quota, np.full(sizes.size, 0.5))
    assert half.tolist() == regular_picks(leaf, speed, None, quota).tolist()


def test_offsets_are_checked_and_offset_seed_draws_other_subsets():
    with pytest.raises(SelectionError, match="offset"):
        regular_picks(np.zeros(4, int), np.arange(4.0), None, np.array([2]), np.array([1.0]))
    clips = pd.DataFrame({"subset": "DS", "category": "S", "avg_speed": np.arange(40.0)},
                         index=pd.Index([f"c{i:02d}" for i in range(40)], name="clip_id"))
    method, _ = diversity_pick(clips, 4, 0.5)
    drawn = [diversity_pick(clips, 4, 0.5, offset_seed=s)[0] for s in range(6)]
    assert drawn[0] == diversity_pick(clips, 4, 0.5, offset_seed=0)[0]       # seeded
    assert len({tuple(d) for d in drawn}) > 1 and method == ["c05", "c15", "c25", "c35"]


def test_speed_ties_broken_by_clip_id():
    clips = pd.DataFrame({"subset": "DS", "category": "S", "avg_speed": [1.0, 1.0, 1.0, 0.5]},
                         index=pd.Index(["c", "a", "b", "z"], name="clip_id"))
    ids, _ = diversity_pick(clips, 4, 0.5)
    assert ids == ["z", "a", "b", "c"]
    ids, _ = diversity_pick(clips, 2, 0.5)   # positions floor(1), floor(3) of z, a, b, c
    assert ids == ["a", "c"]


leaf_counts = st.dictionaries(st.tuples(st.sampled_from(SUBSETS), st.sampled_from(CATS)),
                              st.integers(0, 60), min_size=1, max_size=16)


@settings(max_examples=100, deadline=None)
@given(counts=leaf_counts, n0=st.integers(0, 400), gamma=st.floats(0, 3))
def test_allocation_properties(counts, n0, gamma):
    t = allocate(_counts(counts), n0, gamma)
    total = sum(counts.values())
    assert int(t["quota"].sum()) == min(n0, total)
    assert (t["quota"] <= t["available"]).all() and (t["quota"] >= 0).all()
    if total:
        assert t["P"].sum() == pytest.approx(1.0)
    assert (t.loc[t.available == 0, "P"] == 0).all()
    t2 = allocate(_counts(counts), n0, gamma)
    pd.testing.assert_frame_equal(t, t2)


@settings(max_examples=100, deadline=None)
@given(counts=st.dictionaries(st.tuples(st.sampled_from(SUBSETS), st.sampled_from(CATS)),
                              st.integers(1, 500), min_size=1, max_size=16),
       frac=st.floats(0, 1))
def test_gamma_one_is_proportional_within_rounding(counts, frac):
    total = sum(counts.values())
    n0 = int(frac * total)
    t = allocate(_counts(counts), n0, 1.0)
    expected = n0 * t["available"] / total
    assert np.all(np.abs(t["quota"] - expected) < 2)
    per_subset = t.groupby("subset")["quota"].sum()
    exp_subset = n0 * t.groupby("subset")["available"].sum() / total
    assert np.all(np.abs(per_subset - exp_subset) < 1)


@settings(max_examples=100, deadline=None)
@given(subsets=st.lists(st.sampled_from(SUBSETS), min_size=1, max_size=4, unique=True),
       n_cats=st.integers(1, 4), n0=st.integers(0, 200))
def test_gamma_zero_is_uniform_when_leaves_are_large(subsets, n_cats, n0):
    counts = {(s, c): 1000 + 37 * i for i, (s, c) in enumerate((s, c) for s in subsets for c in CATS[:n_cats])}
    t = allocate(_counts(counts), n0, 0.0)
    per_subset = t.groupby("subset")["quota"].sum()
    assert per_subset.max() - per_subset.min() <= 1
    for _, g in t.groupby("subset"):
        assert g["quota"].max() - g["quota"].min() <= 1


def test_negative_gamma_and_n0_refused():
    with pytest.raises(SelectionError, match="gamma"):
        allocate(_counts({("DS", "S"): 3}), 1, -0.1)
    with pytest.raises(SelectionError, match="n0"):
        allocate(_counts({("DS", "S"): 3}), -1, 0.5)


# ----------------------------------------------------------------- on a pool
@pytest.fixture(scope="module")
def pool(dataset):
    root, version, _ = dataset
    return load_pool(root, version, progress=False)


def test_ego_diversity_on_pool(pool):
    sel = ego_diversity(pool, 4, gamma=0.5, seed=3)
    assert sel.strategy == "ego_diversity" and len(sel.ids) == 4
    assert sel.params == {"n": 4, "gamma": 0.5, "tau_c": 4.0, "seed": 3, "allow_fewer": False}
    a = sel.allocation
    assert int(a["picked"].sum()) == 4 and (a["picked"] == a["quota"]).all()
    picked = pool.clips.loc[sel.ids]
    for r in a.itertuples():
        assert ((picked.subset == r.subset) & (picked.category == r.category)).sum() == r.picked
    assert ego_diversity(pool, 4, gamma=0.5, seed=3).ids == sel.ids


def test_ego_diversity_excludes_labeled_and_follows_tau_c(pool):
    labeled = pool.clip_ids[:2]
    sel = ego_diversity(pool, 4, labeled=labeled)
    assert not set(sel.ids) & set(labeled)
    assert sorted(sel.ids) == sorted(pool.clip_ids[2:])
    p100 = pool.with_tau_c(100)
    sel = ego_diversity(p100, 2)
    assert set(sel.allocation["category"]) == {"S"} and sel.params["tau_c"] == 100.0


def test_budget_errors(pool):
    with pytest.raises(SelectionError, match="larger than the 4 unlabeled"):
        ego_diversity(pool, 5, labeled=pool.clip_ids[:2])
    sel = ego_diversity(pool, 50, allow_fewer=True)
    assert sorted(sel.ids) == sorted(pool.clip_ids)
    with pytest.raises(SelectionError, match="gamma"):
        ego_diversity(pool, 2, gamma=-1)
    with pytest.raises(SelectionError, match="not in this pool"):
        ego_diversity(pool, 2, labeled=["nope"])


def test_random_selection_is_seeded(pool):
    a = random_selection(pool, 3, seed=7)
    assert a.ids == random_selection(pool, 3, seed=7).ids
    seen = {tuple(random_selection(pool, 3, seed=s).ids) for s in range(10)}
    assert len(seen) > 1
    b = random_selection(pool, 4, labeled=pool.clip_ids[:2], seed=1)
    assert sorted(b.ids) == sorted(pool.clip_ids[2:])
    assert a.params == {"n": 3, "seed": 7, "allow_fewer": False}


def _reference_pick(clips, table):
    """Per leaf in table order: sort by (speed, id), take positions floor((j + 1/2)·m/q)."""
    out = []
    for r in table.itertuples():
        leaf = clips[(clips.subset == r.subset) & (clips.category == r.category)]
        srt = sorted(zip(leaf.avg_speed, leaf.index, strict=True))
        m = len(srt)
        out += [srt[int((j + 0.5) * m / r.quota)][1] for j in range(r.quota)]
    return out


@settings(max_examples=40, deadline=None)
@given(n_clips=st.integers(1, 120), n0=st.integers(0, 130), gamma=st.floats(0, 2),
       seed=st.integers(0, 2**31 - 1), lab_frac=st.floats(0, 0.9))
def test_ego_diversity_properties(n_clips, n0, gamma, seed, lab_frac):
    from types import SimpleNamespace

    rng = np.random.default_rng(seed)
    ids = [f"c{v:04d}" for v in rng.permutation(n_clips)]
    clips = pd.DataFrame({"subset": rng.choice(SUBSETS, n_clips, p=[0.6, 0.2, 0.15, 0.05]),
                          "category": rng.choice(CATS, n_clips),
                          "avg_speed": rng.integers(0, 6, n_clips).astype(float)},   # many speed ties
                         index=pd.Index(ids, name="clip_id"))
    pool = SimpleNamespace(clips=clips, tau_c=4.0)
    labeled = [i for i in ids if rng.random() < lab_frac]
    free = n_clips - len(labeled)
    sel = ego_diversity(pool, n0, gamma, labeled=labeled, allow_fewer=True)
    assert len(sel.ids) == min(n0, free) and len(set(sel.ids)) == len(sel.ids)
    assert not set(sel.ids) & set(labeled)
    assert sel.ids == ego_diversity(pool, n0, gamma, labeled=labeled, allow_fewer=True).ids
    cand = clips.drop(index=labeled)
    assert sel.ids == _reference_pick(cand, sel.allocation)
    if n0 > free:
        with pytest.raises(SelectionError):
            ego_diversity(pool, n0, gamma, labeled=labeled)
