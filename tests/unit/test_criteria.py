"""DE, SC, AU kernels by hand, against a per-frame reference, and joined to a pool."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from curation.errors import OutputsError, SelectionError
from curation.outputs import PlannerOutputs
from curation.pool import load_pool
from curation.select import aggregate_clips, clip_scores, frame_criteria, normalise_and_rank
from curation.select.criteria import (
    agent_uncertainty,
    displacement_error,
    min_agent_distance,
    mode_entropy,
    plan_for_command,
    soft_collision,
)

STEPS = np.arange(1, 7, dtype=np.float64)


def straight_plan(v=2.0):
    """(6, 2): +v m per step along x."""
    return np.stack([v * STEPS, np.zeros(6)], -1)


# ----------------------------------------------------------------- DE
def test_de_by_hand_and_masked_waypoints():
    plan = straight_plan()[None]
    rec = plan.copy()
    rec[0, :, 1] = [0, 0, 0, 3, 4, 100]           # lateral errors 0, 0, 0, 3, 4, 100 m
    mask = np.ones((1, 6), bool)
    assert displacement_error(plan, rec, mask)[0] == pytest.approx(107 / 6)
    mask[0, 5] = False                             # the 100 m waypoint does not exist
    assert displacement_error(plan, rec, mask)[0] == pytest.approx(7 / 5)
    assert np.isnan(displacement_error(plan, rec, np.zeros((1, 6), bool))[0])


def test_plan_for_command_picks_the_recorded_command():
    ego_plan = np.zeros((2, 3, 6, 2), np.float32)
    ego_plan[:, 0] = -1.0
    ego_plan[:, 1] = 1.0
    ego_plan[:, 2] = 5.0
    out = plan_for_command(ego_plan, np.array([1, 2]))
    assert (out[0] == 1.0).all() and (out[1] == 5.0).all()


# ----------------------------------------------------------------- SC
def _agents(frames):
    """frames: list of lists of (score, xy, traj (K, 6, 2), probs (K,)) -> CSR arrays."""
    off = np.r_[0, np.cumsum([len(f) for f in frames])].astype(np.int64)
    flat = [a for f in frames for a in f]
    K = len(flat[0][3]) if flat else 1
    score = np.array([a[0] for a in flat], np.float32).reshape(-1)
    xy = np.array([a[1] for a in flat], np.float32).reshape(-1, 2)
    traj = np.array([a[2] for a in flat], np.float32).reshape(-1, K, 6, 2)
    prob = np.array([a[3] for a in flat], np.float32).reshape(-1, K)
    return off, xy, score, traj, prob


def test_sc_agent_exactly_on_the_plan_is_one():
    plan = straight_plan()[None]
    on = np.stack([plan[0], plan[0] + 50.0])             # mode 0 on the plan, mode 1 far away
    off, xy, score, traj, prob = _agents([[(0.9, (10, 0), on, (0.8, 0.2))]])
    assert soft_collision(plan, off, score, traj, prob)[0] == pytest.approx(1.0)
    prob2 = np.array([[0.2, 0.8]], np.float32)           # the most probable mode is the far one
    d = min_agent_distance(plan, off, score, traj, prob2)[0]
    assert d == pytest.approx(50 * math.sqrt(2))


def test_sc_min_over_agents_and_steps():
    plan = straight_plan()[None]
    a = plan[0] + np.array([0.0, 3.0])                   # 3 m left of every waypoint
    b = plan[0].copy()
    b[:, 1] = [9, 9, 9, 9, 9, 2]                          # 2 m at the last step only
    off, xy, score, traj, prob = _agents([[(0.7, (0, 3), a[None], (1.0,)), (0.6, (0, 9), b[None], (1.0,))]])
    assert soft_collision(plan, off, score, traj, prob)[0] == pytest.approx(math.exp(-2.0))


def test_no_confident_agent_adds_zero():
    plan = np.stack([straight_plan(), straight_plan()])
    t = straight_plan()[None]
    off, xy, score, traj, prob = _agents([[(0.49, (1, 0), t, (1.0,))], []])
    assert soft_collision(plan, off, score, traj, prob).tolist() == [0.0, 0.0]
    assert agent_uncertainty(off, xy, score, prob).tolist() == [0.0, 0.0]
    assert soft_collision(plan, off, score, traj, prob, eps_a=0.4)[0] == pytest.approx(1.0)


# ----------------------------------------------------------------- AU
def test_au_uniform_vs_peaked_modes():
    t = np.zeros((6, 6, 2))
    uniform = np.full(6, 1 / 6)
    peaked = np.array([1.0, 0, 0, 0, 0, 0])
    off, xy, score, traj, prob = _agents([[(0.8, (3, 4), t, uniform)], [(0.8, (3, 4), t, peaked)]])
    au = agent_uncertainty(off, xy, score, prob, delta_d=3.0)
    assert au[0] == pytest.approx(math.exp(3.0 - 5.0) * math.log(6), rel=1e-6)
    assert au[1] == 0.0
    assert mode_entropy(np.array([[0.5, 0.5, 0.0]]))[0] == pytest.approx(math.log(2))


def test_au_sums_over_agents_and_weighs_by_distance():
    t = np.zeros((2, 6, 2))
    half = (0.5, 0.5)
    off, xy, score, traj, prob = _agents([[(0.9, (0, 0), t, half), (0.9, (0, 10), t, half)]])
    au = agent_uncertainty(off, xy, score, prob, delta_d=1.0)[0]
    assert au == pytest.approx((math.exp(1.0) + math.exp(-9.0)) * math.log(2))


# ----------------------------------------------------------------- vectorised = per-frame reference
def _reference(plan, offsets, xy, score, traj, prob, eps_a, delta_d):
    sc, au = [], []
    for f in range(plan.shape[0]):
        d, u = math.inf, 0.0
        for a in range(offsets[f], offsets[f + 1]):
            if score[a] < eps_a:
                continue
            m = int(np.argmax(prob[a]))
            d = min(d, float(np.min(np.linalg.norm(plan[f] - traj[a, m], axis=1))))
            h = -sum(p * math.log(p) for p in prob[a] if p > 0)
            u += math.exp(delta_d - float(np.linalg.norm(xy[a]))) * h
        sc.append(0.0 if d == math.inf else math.exp(-d))
        au.append(u)
    return np.array(sc), np.array(au)


@settings(max_examples=60, deadline=None)
@given(counts=st.lists(st.integers(0, 5), min_size=1, max_size=8), K=st.integers(1, 4),
       seed=st.integers(0, 2**31 - 1), eps_a=st.floats(0, 1), delta_d=st.floats(-5, 5))
def test_kernels_match_reference(counts, K, seed, eps_a, delta_d):
    rng = np.random.default_rng(seed)
    F, A = len(counts), sum(counts)
    off = np.r_[0, np.cumsum(counts)].astype(np.int64)
    plan = rng.normal(0, 5, (F, 6, 2)).astype(np.float32)
    xy = rng.normal(0, 8, (A, 2)).astype(np.float32)
    score = rng.random(A).astype(np.float32)
    traj = rng.normal(0, 5, (A, K, 6, 2)).astype(np.float32)
    logits = rng.normal(0, 2, (A, K))
    prob = (np.exp(logits) / np.exp(logits).sum(1, keepdims=True)).astype(np.float32)
    sc_ref, au_ref = _reference(plan, off, xy, score, traj, prob, eps_a, delta_d)
    sc = soft_collision(plan, off, score, traj, prob, eps_a)
    au = agent_uncertainty(off, xy, score, prob, eps_a, delta_d)
    np.testing.assert_allclose(sc, sc_ref, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(au, au_ref, rtol=1e-5, atol=1e-7)
    assert ((sc >= 0) & (sc <= 1)).all() and (au >= 0).all()


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), F=st.integers(1, 6))
def test_de_properties(seed, F):
    rng = np.random.default_rng(seed)
    plan = rng.normal(0, 5, (F, 6, 2))
    rec = rng.normal(0, 5, (F, 6, 2))
    mask = rng.random((F, 6)) < 0.7
    de = displacement_error(plan, rec, mask)
    for f in range(F):
        if mask[f].any():
            ref = np.linalg.norm(plan[f] - rec[f], axis=1)[mask[f]].mean()
            assert de[f] == pytest.approx(ref)
        else:
            assert np.isnan(de[f])
    # masked waypoints cannot change DE
    rec2 = rec.copy()
    rec2[~mask] += 1000.0
    np.testing.assert_array_equal(displacement_error(plan, rec2, mask), de)
    assert (displacement_error(plan, plan, np.ones((F, 6), bool)) == 0).all()


# ----------------------------------------------------------------- normalisation and ranking
def test_normalise_constant_is_zero_and_ties_by_clip_id():
    df = pd.DataFrame({"DE": [1.0, 3.0, 2.0, 3.0], "SC": [5.0] * 4, "AU": [0.0, 0.0, 1.0, 0.0]},
                      index=pd.Index(["d", "c", "b", "a"], name="clip_id"))
    out = normalise_and_rank(df)
    assert out["SC_norm"].tolist() == [0.0] * 4
    assert out["DE_norm"].tolist() == [0.0, 1.0, 0.5, 1.0]
    assert out["score"].tolist() == [0.0, 1.0, 1.5, 1.0]
    assert out["rank"].to_dict() == {"b": 1, "a": 2, "c": 3, "d": 4}
    only_de = normalise_and_rank(df, use=("DE",))
    assert only_de["rank"].to_dict() == {"a": 1, "c": 2, "b": 3, "d": 4}
    w = normalise_and_rank(df, beta=0.0)
    assert w["rank"].to_dict() == {"a": 1, "c": 2, "b": 3, "d": 4}
    with pytest.raises(SelectionError, match="use"):
        normalise_and_rank(df, use=("XX",))


# ----------------------------------------------------------------- on a pool
@pytest.fixture(scope="module")
def pool(dataset):
    root, version, _ = dataset
    return load_pool(root, version, progress=False)


def pool_outputs(pool, plan_offset=None, agents_per_frame=2, seed=0):
    """Outputs for every key frame: the plan is the recorded future (+ plan_offset[clip] m lateral)."""
    rng = np.random.default_rng(seed)
    F = len(pool.frames)
    plan = np.repeat(pool.ego_fut[:, None], 3, 1).astype(np.float32)
    if plan_offset:
        for i, cid in enumerate(pool.frames["clip_id"]):
            plan[i, :, :, 1] += plan_offset.get(cid, 0.0)
    A = F * agents_per_frame
    p = rng.random((A, 3)) + 0.1
    return PlannerOutputs(sample_token=pool.frames["sample_token"].to_numpy(), ego_plan=plan,
                          agent_offsets=np.arange(F + 1) * agents_per_frame,
                          agent_xy=rng.normal(0, 10, (A, 2)), agent_score=rng.random(A),
                          agent_class=rng.integers(0, 3, A), agent_traj=rng.normal(0, 10, (A, 3, 6, 2)),
                          agent_mode_prob=p / p.sum(1, keepdims=True), embedding=rng.normal(size=(F, 4)))


def test_frame_criteria_joins_by_token(pool):
    cid = pool.clip_ids[1]
    o = pool_outputs(pool, {cid: 2.0})
    rev = o.take(np.arange(o.n_frames)[::-1])                      # order of outputs is irrelevant
    fdf = frame_criteria(pool, rev)
    assert len(fdf) == len(pool.frames)
    assert list(fdf.columns[:5]) == ["sample_token", "clip_id", "frame_idx", "DE", "SC"]
    mine = fdf[fdf.clip_id == cid]
    valid = mine["DE"].notna()
    assert np.allclose(mine.loc[valid, "DE"], 2.0, atol=1e-5)
    assert np.allclose(fdf.loc[(fdf.clip_id != cid) & fdf.DE.notna(), "DE"], 0.0, atol=1e-5)
    # last frame of every clip has no future waypoint
    assert fdf.groupby("clip_id")["DE"].apply(lambda s: s.isna().sum()).eq(1).all()
    agg = aggregate_clips(fdf, pool.clip_ids)
    agg2 = aggregate_clips(frame_criteria(pool, o), pool.clip_ids)
    pd.testing.assert_frame_equal(agg, agg2)
    assert agg.loc[cid, "DE"] == pytest.approx(2.0, abs=1e-5)


def test_clip_scores_rank_and_coverage(pool):
    ids = pool.clip_ids
    o = pool_outputs(pool, {ids[2]: 5.0, ids[4]: 1.0})
    s = clip_scores(pool, o, ids, alpha=0.0, beta=0.0)
    assert s.sort_values("rank").index[:2].tolist() == [ids[2], ids[4]]
    assert s.loc[ids[2], "DE_norm"] == 1.0 and s["DE_norm"].min() == 0.0
    # drop the frames of one clip: named in the error
    rows = np.flatnonzero(pool.frames["clip_id"].to_numpy() != ids[3])
    with pytest.raises(OutputsError, match=rf"miss frames of 1 candidate clip\(s\); first {ids[3]}"):
        clip_scores(pool, o.take(rows), ids)
    # but fine when that clip is not a candidate
    s2 = clip_scores(pool, o.take(rows), [c for c in ids if c != ids[3]])
    assert ids[3] not in s2.index
    dup = PlannerOutputs.concat([o, o.take(np.array([0]))])
    with pytest.raises(OutputsError, match="appears 2 times"):
        frame_criteria(pool, dup)


def test_sharded_map_then_reduce_equals_whole(pool):
    """An engine maps frame_criteria over shards and reduces on the driver: same scores, bit for bit."""
    o = pool_outputs(pool, {pool.clip_ids[0]: 1.5}, seed=4)
    whole = clip_scores(pool, o, pool.clip_ids)
    rows = np.random.default_rng(0).permutation(o.n_frames)
    shards = [frame_criteria(pool, o.take(np.sort(part))) for part in np.array_split(rows, 3)]
    fdf = pd.concat(shards[::-1], ignore_index=True)
    reduced = normalise_and_rank(aggregate_clips(fdf, pool.clip_ids))
    pd.testing.assert_frame_equal(whole, reduced, check_exact=True)
