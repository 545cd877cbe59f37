"""ActiveAD-plus: the deficit quotas and speed-bin kernels, and the strategy on a fixture pool."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from curation.errors import OutputsError, SelectionError
from curation.pool import load_pool
from curation.select.diversity import _powers
from curation.select.plus import activead_plus_selection, bin_picks, deficit_quotas, typicality
from tests.builder import VERSION, build_dataset, random_outputs


# ----------------------------------------------------------------- deficit quotas
@st.composite
def _leaves(draw):
    L = draw(st.integers(1, 8))
    total = np.array(draw(st.lists(st.integers(0, 60), min_size=L, max_size=L)), dtype=np.int64)
    labeled = np.array([draw(st.integers(0, int(t))) for t in total], dtype=np.int64)
    avail = total - labeled
    n = draw(st.integers(0, int(avail.sum())))
    gamma = draw(st.sampled_from([0.0, 0.5, 1.0, 2.0]))
    return total, labeled, avail, n, gamma


@settings(max_examples=300, deadline=None)
@given(_leaves())
def test_deficit_quotas_sum_to_n_and_fit(case):
    total, labeled, avail, n, gamma = case
    q = deficit_quotas(total, labeled, avail, n, gamma)
    assert q.dtype == np.int64 and q.sum() == n
    assert (q >= 0).all() and (q <= avail).all()


@settings(max_examples=300, deadline=None)
@given(_leaves())
def test_deficit_quotas_land_within_one_clip_of_the_target(case):
    """Where the target mix is reachable (no leaf over its target, every deficit available), each
    leaf ends within one clip of B·w."""
    total, labeled, avail, n, gamma = case
    B = labeled.sum() + n
    target = B * _powers(total, gamma)
    reachable = (labeled <= target + 1e-9).all() and (np.ceil(target - labeled - 1e-9) <= avail).all()
    q = deficit_quotas(total, labeled, avail, n, gamma)
    if reachable:
        assert np.abs(labeled + q - target).max() < 1 + 1e-9


def test_deficit_quotas_by_hand():
    # pool mix 60/30/10; the start over-sampled the rare leaf: 3 of 10 labeled are rare
    total, labeled = np.array([60, 30, 10]), np.array([4, 3, 3])
    q = deficit_quotas(total, labeled, total - labeled, 20, 1.0)
    # B = 30 -> target 18 / 9 / 3 -> needs 14 / 6 / 0
    assert q.tolist() == [14, 6, 0]
    # a leaf that cannot take its need passes the rest on
    q = deficit_quotas(np.array([60, 30, 10]), np.array([0, 0, 0]), np.array([2, 30, 10]), 10, 1.0)
    assert q.sum() == 10 and q[0] == 2
    with pytest.raises(SelectionError, match="outside"):
        deficit_quotas(np.array([1]), np.array([0]), np.array([1]), 2)


# ----------------------------------------------------------------- speed bins
def test_bin_picks_one_per_speed_bin_highest_score():
    speed = np.array([0.0, 1.0, 2.0, 3.0, 4.0, 5.0])
    score = np.array([0.1, 0.9, 0.5, 0.4, 0.0, 0.2])
    ids = np.array([f"c{i}" for i in range(6)])
    assert bin_picks(speed, score, ids, 2).tolist() == [1, 3]      # bins {0,1,2} and {3,4,5}
    assert bin_picks(speed, score, ids, 3).tolist() == [1, 2, 5]   # {0,1} {2,3} {4,5}
    assert bin_picks(speed, score, ids, 2, pick="centre").tolist() == [1, 4]
    assert bin_picks(speed, score, ids, 0).tolist() == []
    with pytest.raises(SelectionError):
        bin_picks(speed, score, ids, 7)


@settings(max_examples=200, deadline=None)
@given(st.integers(1, 40), st.data())
def test_bin_picks_cover_every_bin(m, data):
    q = data.draw(st.integers(0, m))
    rng = np.random.default_rng(m * 100 + q)
    speed, score = rng.random(m), rng.random(m)
    rows = bin_picks(speed, score, np.array([f"k{i:03d}" for i in range(m)]), q)
    assert len(set(rows.tolist())) == q
    rank = np.empty(m, dtype=np.int64)
    rank[np.lexsort((np.arange(m), speed))] = np.arange(m)
    starts = (np.arange(q) * m) // q                       # bin j is [⌊j·m/q⌋, ⌊(j+1)·m/q⌋)
    bins = np.searchsorted(starts, rank[rows], side="right") - 1
    assert sorted(bins.tolist()) == list(range(q))  # exactly one pick in each speed bin


# ----------------------------------------------------------------- the strategy on a pool
@pytest.fixture(scope="module")
def pool(tmp_path_factory):
    root = str(tmp_path_factory.mktemp("plus"))
    build_dataset(root, lidar=False, extra_scenes=40, seed=3)
    return load_pool(root, VERSION, progress=False)


def _outputs(pool, seed=0):
    return random_outputs(pool, seed, embedding=False)


def test_plus_picks_match_the_leaf_quotas(pool):
    out = _outputs(pool)
    labeled = list(pool.clips.index[:8])
    sel = activead_plus_selection(pool, out, 12, labeled=labeled, seed=1)
    c = pool.clips
    leaf = list(zip(c.subset, c.category, strict=True))
    keys = sorted(set(leaf))
    total = np.array([sum(x == k for x in leaf) for k in keys])
    lab = np.array([sum(x == k for x, i in zip(leaf, c.index, strict=True) if i in set(labeled)) for k in keys])
    q = deficit_quotas(total, lab, total - lab, 12, 1.0)
    got = {k: 0 for k in keys}
    for i in sel.ids:
        got[(c.at[i, "subset"], c.at[i, "category"])] += 1
    # leaf order inside the kernel is canonical, not sorted: compare as multisets of (leaf, count)
    expected_share = {k: v for k, v in zip(keys, q, strict=True)}
    assert sum(got.values()) == 12 and not set(sel.ids) & set(labeled)
    for k in keys:  # each leaf's picks within one clip of its ideal quota (exact for the same kernel)
        assert abs(got[k] - expected_share[k]) <= 1
    assert sel.scores.loc[sel.ids, "rank"].tolist() == list(range(1, 13))


@pytest.mark.parametrize("batch", [{}, {"bins": False, "pick": "kcenter"}, {"bins": False, "pick": "sample"}])
def test_plus_same_seed_same_bytes(pool, tmp_path, batch):
    from curation.manifest import manifest_from_selection, write_manifest
    out = random_outputs(pool, 4, embedding=bool(batch))
    paths = []
    for k in range(2):
        sel = activead_plus_selection(pool, out, 10, labeled=list(pool.clips.index[:5]), seed=7, **batch)
        p = str(tmp_path / f"m{k}.json")
        write_manifest(p, manifest_from_selection(pool, sel, labeled=list(pool.clips.index[:5]), round=1))
        paths.append(p)
    a, b = (open(p, "rb").read() for p in paths)
    assert a == b
    assert json.loads(a)["strategy"] == "activead-plus"


def test_plus_ablations_differ_and_bad_params_fail(pool):
    out = _outputs(pool, seed=2)
    base = activead_plus_selection(pool, out, 10)
    centre = activead_plus_selection(pool, out, 10, pick="centre")
    assert sorted(base.ids) != sorted(centre.ids)
    with pytest.raises(SelectionError, match="quotas must be one of"):
        activead_plus_selection(pool, out, 10, quotas="nope")
    with pytest.raises(SelectionError, match="gamma"):
        activead_plus_selection(pool, out, 10, gamma=float("nan"))


# ----------------------------------------------------------------- typicality
def test_typicality_by_hand_and_dense_beats_outlier():
    emb = np.array([[0.0], [1.0], [3.0]])
    # k = 1: nearest other at 1, 1, 2
    assert typicality(emb, k=1) == pytest.approx([1.0, 1.0, 0.5], rel=1e-9)
    rng = np.random.default_rng(0)
    cloud = np.vstack([rng.normal(0, 0.1, (50, 4)), [[5, 5, 5, 5]]])
    t = typicality(cloud, k=10)
    assert t.argmin() == 50 and t[:50].min() > t[50]
    assert typicality(np.zeros((1, 3))).tolist() == [1.0]


def test_typical_picks_and_their_need_for_embeddings(pool):
    speed = np.arange(6, dtype=float)
    score = np.array([0.9, 0.1, 0.2, 0.8, 0.3, 0.7])
    typ = np.array([0.1, 0.5, 0.4, 0.2, 0.9, 0.8])
    ids = np.array([f"c{i}" for i in range(6)])
    assert bin_picks(speed, score, ids, 2, "typical", typ).tolist() == [1, 4]
    # typical-score: the best score among rows at or above the bin's typicality median
    assert bin_picks(speed, score, ids, 2, "typical-score", typ).tolist() == [2, 5]
    with pytest.raises(SelectionError, match="typicality"):
        bin_picks(speed, score, ids, 2, "typical")
    out = _outputs(pool, seed=5)
    with pytest.raises(Exception, match="embedding"):
        activead_plus_selection(pool, out, 5, pick="typical")


# ----------------------------------------------------------------- reducible DE (RHO-LOSS)
def test_fold_of_is_balanced_and_order_free():
    from curation.select.plus import fold_of
    ids = [f"clip-{i:03d}" for i in range(23)]
    f = fold_of(ids, 5)
    sizes = np.bincount(f, minlength=5)
    assert sizes.sum() == 23 and sizes.max() - sizes.min() <= 1
    rev = fold_of(ids[::-1], 5)
    assert rev[::-1].tolist() == f.tolist()  # a clip's fold does not depend on the order it is asked in


def test_reference_is_out_of_fold(pool):
    """The reference DE of a clip is that of an ego-MLP fitted without the clip's fold (seed = fold)."""
    from curation.planner import get_planner
    from curation.select.criteria import aggregate_clips, frame_criteria
    from curation.select.plus import _REFERENCE_CACHE, fold_of, reference_de
    ids = [str(c) for c in pool.clips.index]
    ref = reference_de(pool, ids, folds=3)
    fold = fold_of(ids, 3)
    arr = np.asarray(ids, dtype=object)
    f = int(fold[0])
    fitted = get_planner("ego-mlp", device="cpu").fit(pool, list(arr[fold != f]), None, seed=f)
    mine = aggregate_clips(frame_criteria(pool, fitted.predict(pool, list(arr[fold == f]))), list(arr[fold == f]))
    assert np.allclose(ref.loc[list(arr[fold == f])].to_numpy(), mine["DE"].to_numpy(), atol=1e-9)
    _REFERENCE_CACHE.clear()  # fitted again from nothing: the same bytes, and the caller's torch RNG untouched
    import torch
    torch.manual_seed(11)
    want = torch.rand(3)
    torch.manual_seed(11)
    assert reference_de(pool, ids, folds=3).to_numpy().tobytes() == ref.to_numpy().tobytes()
    assert torch.equal(torch.rand(3), want)
    with pytest.raises(SelectionError, match="folds"):
        reference_de(pool, ids, folds=1)


def test_reducible_de_ignores_what_the_reference_also_gets_wrong(pool):
    """With the reference's own plans as the round's outputs every clip's reducible DE is 0; a clip
    whose plans are then pushed 3 m off is the one its leaf ranks first, however fast the others."""
    from curation.select.plus import REFERENCE_FOLDS, reference_outputs
    out = reference_outputs(pool, REFERENCE_FOLDS)
    c = pool.clips
    leaf = c.groupby(["subset", "category"]).size().idxmax()  # the largest leaf
    members = c.index[(c.subset == leaf[0]) & (c.category == leaf[1])]
    slow = str(c.loc[members, "avg_speed"].idxmin())
    rows = np.flatnonzero(np.isin(pool.frames["clip_id"].to_numpy()[pool.rows_for_tokens(out.sample_token)], [slow]))
    out.ego_plan[rows] += 3.0
    sel = activead_plus_selection(pool, out, 10, de="reducible", use=("DE",), bins=False)
    sc = sel.scores
    assert np.allclose(sc["DE"], sc["DE_total"] - sc["DE_ref"])
    assert sc.loc[slow, "DE"] > 2.0 and np.allclose(sc.drop(index=slow)["DE"], 0.0, atol=1e-9)
    assert slow in sel.ids and sel.params["de"] == "reducible"
    with pytest.raises(SelectionError, match="de must be one of"):
        activead_plus_selection(pool, out, 10, de="nope")


# ----------------------------------------------------------------- ensemble disagreement (query by committee)
@settings(max_examples=200, deadline=None)
@given(st.integers(1, 5), st.integers(1, 6), st.integers(0, 10_000), st.floats(-50, 50), st.floats(0.1, 10))
def test_ensemble_disagreement_kernel(members, frames, seed, shift, scale):
    from curation.select.plus import ensemble_disagreement
    rng = np.random.default_rng(seed)
    plans = rng.normal(size=(members, frames, 3, 6, 2))
    cmd = rng.integers(0, 3, size=frames)
    d = ensemble_disagreement(plans, cmd)
    assert d.shape == (frames,) and np.all(d >= 0)
    assert np.allclose(ensemble_disagreement(plans + shift, cmd), d)            # a common offset is no disagreement
    assert np.allclose(ensemble_disagreement(plans * scale, cmd), d * scale)     # metres scale
    same = np.repeat(plans[:1], members, axis=0)
    assert np.allclose(ensemble_disagreement(same, cmd), 0.0)
    other = plans.copy()
    other[:, np.arange(frames), (cmd + 1) % 3] += 100.0  # the other commands' plans are not read
    assert np.allclose(ensemble_disagreement(other, cmd), d)


def test_ensemble_disagreement_by_hand_and_shapes():
    from curation.select.plus import ensemble_disagreement
    plans = np.zeros((2, 1, 3, 6, 2))
    plans[0, 0, 1, :, 0] = 1.0   # member 0 one metre to the side of member 1 at every waypoint
    assert ensemble_disagreement(plans, np.array([1])) == pytest.approx([0.5])
    assert ensemble_disagreement(plans, np.array([0])) == pytest.approx([0.0])
    with pytest.raises(SelectionError, match="must be"):
        ensemble_disagreement(plans[:, :, :2], np.array([0]))


def test_epistemic_picks_are_deterministic_and_need_labels(pool):
    out = _outputs(pool, seed=4)
    lab = list(pool.clips.index[:8])
    a = activead_plus_selection(pool, out, 6, labeled=lab, de="epistemic", use=("DE",))
    b = activead_plus_selection(pool, out, 6, labeled=lab, de="epistemic", use=("DE",))
    assert a.ids == b.ids and a.scores.equals(b.scores) and a.params["de"] == "epistemic"
    sc = a.scores
    assert (sc["disagreement"] >= 0).all() and sc["disagreement"].notna().all() and not set(a.ids) & set(lab)
    with pytest.raises(SelectionError, match="at least 2 labeled clips"):
        activead_plus_selection(pool, out, 6, labeled=lab[:1], de="epistemic", use=("DE",))


# ----------------------------------------------------------------- diverse batches (kcenter, sample)
def test_diverse_top_by_hand():
    from curation.select.plus import diverse_top
    # 1-D embeddings; scores keep rows 0-3 in the top 2 × 2; row 4 scores lowest and is never a candidate
    emb = np.array([[0.0], [1.0], [5.0], [5.1], [9.0]])
    score = np.array([0.9, 0.8, 0.7, 0.6, 0.1])
    ids = np.array([f"c{i}" for i in range(5)])
    # no labeled centre: the best score first, then the farthest of the candidates from it
    assert diverse_top(emb, np.zeros((0, 1)), score, ids, 2, top=2).tolist() == [0, 3]
    # a labeled centre at 5: row 0 is the farthest candidate, then row 1 is farther from {0, 5} than row 3 is
    assert diverse_top(emb, np.array([[5.0]]), score, ids, 2, top=2).tolist() == [0, 1]
    # top 1 × q: the plain top q by score
    assert sorted(diverse_top(emb, np.zeros((0, 1)), score, ids, 3, top=1).tolist()) == [0, 1, 2]
    assert diverse_top(emb, np.zeros((0, 1)), score, ids, 0).tolist() == []
    # equal distances go to the better score: all three rows lie 4 from the centre at 5
    tie = np.array([[1.0], [9.0], [1.0]])
    assert diverse_top(tie, np.array([[5.0]]), np.array([0.1, 0.5, 0.9]), ids[:3], 1).tolist() == [2]
    assert diverse_top(tie, np.array([[5.0]]), np.array([0.1, 0.9, 0.5]), ids[:3], 1).tolist() == [1]


@settings(max_examples=200, deadline=None)
@given(st.integers(1, 30), st.integers(0, 5), st.integers(1, 4), st.data())
def test_diverse_top_picks_distinct_rows_among_the_best(m, n_centres, top, data):
    from curation.select.plus import diverse_top
    q = data.draw(st.integers(0, m))
    seed = data.draw(st.integers(0, 10_000))
    rng = np.random.default_rng(seed)
    emb, centres = rng.normal(size=(m, 3)), rng.normal(size=(n_centres, 3))
    score = rng.random(m)
    got = diverse_top(emb, centres, score, np.array([f"c{i:02d}" for i in range(m)]), q, top=top)
    assert len(got) == q == len(set(got.tolist()))
    allowed = set(np.argsort(-score, kind="stable")[: min(m, top * q)].tolist())
    assert set(got.tolist()) <= allowed


@settings(max_examples=200, deadline=None)
@given(st.integers(1, 30), st.data())
def test_power_sample_is_seeded_and_skips_zero_scores(m, data):
    from curation.select.plus import power_sample
    q = data.draw(st.integers(0, m))
    seed = data.draw(st.integers(0, 10_000))
    score = np.random.default_rng(seed).random(m)
    score[: m // 3] = 0.0
    ids = np.array([f"c{i:02d}" for i in range(m)])
    a = power_sample(score, ids, q, np.random.default_rng(seed))
    b = power_sample(score, ids, q, np.random.default_rng(seed))
    assert a.tolist() == b.tolist() and len(set(a.tolist())) == q
    positive = int((score > 0).sum())
    assert (score[a[: min(q, positive)]] > 0).all()  # every positive score before any zero


def test_power_sample_follows_the_scores():
    from curation.select.plus import power_sample
    score = np.array([3.0, 1.0, 0.0])
    ids = np.array(["a", "b", "c"])
    first = [int(power_sample(score, ids, 1, np.random.default_rng(s))[0]) for s in range(4000)]
    share = np.bincount(first, minlength=3) / 4000
    assert share[2] == 0 and abs(share[0] - 0.75) < 0.03  # P ∝ score: 3 / (3 + 1)
    with pytest.raises(SelectionError, match="power"):
        power_sample(score, ids, 1, np.random.default_rng(0), power=-1.0)


def test_kcenter_and_sample_picks_on_a_pool(pool):
    out = random_outputs(pool, 6, embedding=True)
    lab = list(pool.clips.index[:8])
    base = activead_plus_selection(pool, out, 12, labeled=lab, bins=False)
    kc = activead_plus_selection(pool, out, 12, labeled=lab, bins=False, pick="kcenter")
    s1 = activead_plus_selection(pool, out, 12, labeled=lab, bins=False, pick="sample", seed=1)
    s1b = activead_plus_selection(pool, out, 12, labeled=lab, bins=False, pick="sample", seed=1)
    s2 = activead_plus_selection(pool, out, 12, labeled=lab, bins=False, pick="sample", seed=2)
    leaf = pool.clips[["subset", "category"]].apply(tuple, axis=1)
    for sel in (kc, s1, s2):  # the same leaf quotas as the top-q batch, other clips
        assert sorted(leaf[sel.ids]) == sorted(leaf[base.ids]) and not set(sel.ids) & set(lab)
        assert len(set(sel.ids)) == 12
    assert s1.ids == s1b.ids and s1.scores.equals(s1b.scores)
    assert sorted(s1.ids) != sorted(s2.ids) and sorted(kc.ids) != sorted(base.ids)
    with pytest.raises(SelectionError, match="needs bins=False"):
        activead_plus_selection(pool, out, 12, labeled=lab, pick="kcenter")
    with pytest.raises(OutputsError, match="embedding"):
        activead_plus_selection(pool, _outputs(pool), 12, labeled=lab, bins=False, pick="kcenter")
    part = out.take(np.flatnonzero(np.isin(out.sample_token, pool.frames["sample_token"].to_numpy()[
        pool.frame_rows([c for c in pool.clip_ids if c not in set(lab)])])))
    with pytest.raises(OutputsError, match="pick 'kcenter' reads the embeddings of the labeled clips too"):
        activead_plus_selection(pool, part, 12, labeled=lab, bins=False, pick="kcenter")


def test_kcenter_picks_are_the_kernel_on_each_leaf_with_its_labeled_clips(pool):
    from curation.select.coreset import clip_embeddings
    from curation.select.plus import _leaf_codes, diverse_top
    out = random_outputs(pool, 8, embedding=True)
    lab = list(pool.clips.index[::5])
    sel = activead_plus_selection(pool, out, 15, labeled=lab, bins=False, pick="kcenter")
    codes, _ = _leaf_codes(pool.clips)
    ids = np.asarray(pool.clips.index, dtype=object)
    is_lab = np.isin(ids, lab)
    emb = clip_embeddings(pool, out, list(ids))
    score = sel.scores["score"].reindex(ids).to_numpy()
    want = []
    for c in np.unique(codes):
        rows = np.flatnonzero((codes == c) & ~is_lab)
        q = sum(codes[ids == i][0] == c for i in sel.ids)
        if q:
            got = diverse_top(emb[rows], emb[(codes == c) & is_lab], score[rows], ids[rows].astype(str), q)
            want.append(sorted(ids[rows][got]))
    picked = [sorted(i for i in sel.ids if codes[ids == i][0] == c) for c in np.unique(codes)]
    assert sorted(map(tuple, want)) == sorted(tuple(p) for p in picked if p)


# ----------------------------------------------------------------- kernel herding
def _mmd2(x: np.ndarray, sub: np.ndarray, h: float) -> float:
    """Squared MMD (biased) between the rows of x and x[sub] under exp(-d² / h)."""
    def k(a, b):
        return np.exp(-((a[:, None, :] - b[None, :, :]) ** 2).sum(-1) / h)
    s = x[sub]
    return float(k(x, x).mean() + k(s, s).mean() - 2 * k(x, s).mean())


def test_herding_by_hand_takes_the_leaf_mix():
    from curation.select.plus import herding_picks
    rng = np.random.default_rng(0)
    # 30 clips near 0 and 10 near 10 (spread 0.05): four picks take 3 : 1, the leaf's 3 : 1 mix
    emb = np.concatenate([rng.normal(0.0, 0.05, (30, 2)), rng.normal(10.0, 0.05, (10, 2))])
    ids = np.array([f"c{i:02d}" for i in range(40)])
    score = np.zeros(40)
    got = herding_picks(emb, np.zeros((0, 2)), score, ids, 4)
    assert sorted((got >= 30).tolist()) == [False, False, False, True]
    # three labeled clips near 0 already: the next pick is near 10
    assert herding_picks(emb, np.zeros((3, 2)), score, ids, 1)[0] >= 30
    # with top, only the best scores are candidates: near 10 alone here, whatever the mix asks
    score[30:] = 1.0
    assert (herding_picks(emb, np.zeros((0, 2)), score, ids, 2, top=2) >= 30).all()
    # equal gains go to the better score, then the smaller id
    same = np.zeros((3, 2))
    assert herding_picks(same, np.zeros((0, 2)), np.array([0.1, 0.9, 0.5]), ids[:3], 1).tolist() == [1]
    assert herding_picks(same, np.zeros((0, 2)), np.zeros(3), np.array(["b", "c", "a"]), 3).tolist() == [2, 0, 1]
    assert herding_picks(emb, np.zeros((0, 2)), score, ids, 0).tolist() == []


@pytest.mark.parametrize("name, top_message", [("diverse_top", "top must be >= 1, got 0"),
                                               ("herding_picks", "top must be >= 1 or None, got 0")])
def test_leaf_batch_rules_refuse_bad_inputs(name, top_message):
    import curation.select.plus as plus
    rule = getattr(plus, name)
    emb, score, ids = np.zeros((5, 2)), np.zeros(5), np.array([f"c{i}" for i in range(5)])
    for args, kwargs, message in (((emb, np.zeros((0, 2)), score, ids, 6), {}, "quota 6 outside"),
                                  ((emb, np.zeros((2, 3)), score, ids, 1), {}, r"centres \(2, 3\) must be \(c, 2\)"),
                                  ((emb, np.zeros((0, 2)), score, ids, 1), {"top": 0}, top_message),
                                  ((emb[:4], np.zeros((0, 2)), score, ids, 1), {}, "must have the same rows")):
        with pytest.raises(SelectionError, match=f"^{name}: .*{message}"):
            rule(*args, **kwargs)


def test_herding_matches_the_leaf_better_than_random_draws():
    from curation.select.plus import _herding_bandwidth, herding_picks
    rng = np.random.default_rng(1)
    x = np.concatenate([rng.normal(0, 1, (150, 3)), rng.normal(4, 0.5, (50, 3))])
    h = _herding_bandwidth(x)
    got = herding_picks(x, np.zeros((0, 3)), np.zeros(200), np.array([f"c{i:03d}" for i in range(200)]), 10)
    draws = [_mmd2(x, rng.choice(200, 10, replace=False), h) for _ in range(200)]
    assert _mmd2(x, got, h) < np.quantile(draws, 0.05)


def test_herding_bandwidth_ignores_equal_rows_and_shifts():
    from curation.select.plus import _herding_bandwidth, herding_picks
    rng = np.random.default_rng(2)
    emb = rng.normal(size=(40, 4))
    emb[:32] = emb[0] + 0.0  # most of the leaf one embedding: its pairs are 0, not rounding noise
    h = _herding_bandwidth(emb)
    d2 = ((emb[:, None] - emb[None]) ** 2).sum(-1)[np.triu_indices(40, 1)]
    assert h == pytest.approx(np.median(d2[d2 > 1e-9]), rel=1e-9)
    assert _herding_bandwidth(emb + 1000.0) == pytest.approx(h, rel=1e-6)
    assert _herding_bandwidth(np.ones((5, 3))) == 1.0 and _herding_bandwidth(np.ones((1, 3))) == 1.0
    ids, score = np.array([f"c{i:02d}" for i in range(40)]), np.zeros(40)
    assert herding_picks(emb + 1000.0, np.zeros((0, 4)), score, ids, 6).tolist() == \
        herding_picks(emb, np.zeros((0, 4)), score, ids, 6).tolist()


@settings(max_examples=200, deadline=None)
@given(st.integers(1, 30), st.integers(0, 5), st.sampled_from([None, 1, 2, 4]), st.data())
def test_herding_picks_distinct_rows_among_the_best_whatever_the_row_order(m, n_centres, top, data):
    from curation.select.plus import herding_picks
    q = data.draw(st.integers(0, m))
    rng = np.random.default_rng(data.draw(st.integers(0, 10_000)))
    emb, centres = rng.normal(size=(m, 3)), rng.normal(size=(n_centres, 3))
    emb[: m // 2] = emb[0]  # duplicates: equal gains, broken by score, then id
    score = rng.random(m).round(1)
    ids = np.array([f"c{i:02d}" for i in range(m)])
    got = herding_picks(emb, centres, score, ids, q, top=top)
    assert len(got) == q == len(set(got.tolist()))
    perm = rng.permutation(m)  # the same clips in another order: the same clips picked, in the same order
    again = herding_picks(emb[perm], centres, score[perm], ids[perm], q, top=top)
    assert ids[perm][again].tolist() == ids[got].tolist()
    if top is not None:
        allowed = np.lexsort((ids, -score))[: min(m, top * q)]
        assert set(got.tolist()) <= set(allowed.tolist())


def test_herding_picks_on_a_pool(pool, monkeypatch):
    from curation.select.coreset import clip_embeddings
    from curation.select.plus import KCENTER_TOP, _leaf_codes, herding_picks
    out = random_outputs(pool, 8, embedding=True)
    lab = list(pool.clips.index[::5])
    base = activead_plus_selection(pool, out, 15, labeled=lab, bins=False)
    sel = activead_plus_selection(pool, out, 15, labeled=lab, bins=False, pick="herding")
    again = activead_plus_selection(pool, out, 15, labeled=lab, bins=False, pick="herding")
    top = activead_plus_selection(pool, out, 15, labeled=lab, bins=False, pick="herding-top")
    leaf = pool.clips[["subset", "category"]].apply(tuple, axis=1)
    for s in (sel, top):  # the same leaf quotas as the top-q batch
        assert sorted(leaf[s.ids]) == sorted(leaf[base.ids]) and not set(s.ids) & set(lab)
        assert len(set(s.ids)) == 15
    assert sel.ids == again.ids and sel.scores.equals(again.scores)
    codes, _ = _leaf_codes(pool.clips)
    ids = np.asarray(pool.clips.index, dtype=object)
    is_lab = np.isin(ids, lab)
    emb = clip_embeddings(pool, out, list(ids))
    for s, top_k in ((sel, None), (top, KCENTER_TOP)):  # each leaf's picks are the kernel's, its labeled clips the centres
        score = s.scores["score"].reindex(ids).to_numpy()
        for c in np.unique(codes):
            rows = np.flatnonzero((codes == c) & ~is_lab)
            mine = [i for i in s.ids if codes[ids == i][0] == c]
            if mine:
                got = herding_picks(emb[rows], emb[(codes == c) & is_lab], score[rows], ids[rows].astype(str),
                                    len(mine), top=top_k)
                assert list(ids[rows][got]) == mine
    import curation.select.plus as plus
    monkeypatch.setattr(plus, "KCENTER_TOP", 1)  # herding among each leaf's top 1·q: its top q by score
    one = activead_plus_selection(pool, out, 15, labeled=lab, bins=False, pick="herding-top")
    assert sorted(one.ids) == sorted(base.ids) and sorted(sel.ids) != sorted(base.ids)
    monkeypatch.undo()
    with pytest.raises(SelectionError, match="needs bins=False"):
        activead_plus_selection(pool, out, 12, labeled=lab, pick="herding")
    part = out.take(np.flatnonzero(np.isin(out.sample_token, pool.frames["sample_token"].to_numpy()[
        pool.frame_rows([c for c in pool.clip_ids if c not in set(lab)])])))
    with pytest.raises(OutputsError, match="pick 'herding-top' reads the embeddings of the labeled clips too"):
        activead_plus_selection(pool, part, 12, labeled=lab, bins=False, pick="herding-top")
