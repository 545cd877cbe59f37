"""bench/headroom.py's feature kernels: the nearest agents first, the columns each row may see."""


import numpy as np
import torch

from curation.oracle import Oracle
from tests.builder import bench_script

H = bench_script("headroom")


def test_agent_features_nearest_first_with_velocity(pool):
    ids = list(pool.clip_ids)
    labels = Oracle(pool).reveal(ids)
    lrows = np.arange(len(labels.sample_token))
    A, M = H.agent_features(labels, lrows, 3)
    assert A.shape == (len(lrows), 3, H.AGENT_DIM) and M.shape == (len(lrows), 3)
    counts = np.diff(labels.offsets)
    np.testing.assert_array_equal(M.sum(1), np.minimum(counts, 3))
    f = int(np.flatnonzero(counts >= 2)[0])
    d = np.hypot(A[f, M[f], 0], A[f, M[f], 1])
    assert (np.diff(d) >= 0).all()                                  # nearest first
    s = labels.offsets[f]
    a = s + np.argsort(np.hypot(*labels.xy[s:labels.offsets[f + 1]].T), kind="stable")[0]
    if labels.fut_mask[a, 0]:
        np.testing.assert_allclose(A[f, 0, H.VELOCITY] * 10 * 0.5, labels.fut[a, 0] - labels.xy[a], atol=1e-5)
    assert not A[~M].any()                                          # padding is zero


def test_each_row_sees_only_its_columns():
    torch.manual_seed(0)
    ego, A, M = torch.randn(4, 6), torch.randn(4, 5, H.AGENT_DIM), torch.ones(4, 5, dtype=torch.bool)
    for model, seen in (("gt-boxes", H.VELOCITY.start), ("gt-boxes+velocity", H.FUTURE.start),
                        (H.PAST_MODEL, H.FUTURE.start),
                        ("det-boxes", H.VELOCITY.start), ("gt-boxes+futures", H.AGENT_DIM)):
        net = H.make_net(model)
        hidden, visible = A.clone(), A.clone()
        hidden[..., seen:] += 1.0                                   # what the row must not see
        visible[..., seen - 1] += 1.0                               # the last column it sees
        assert torch.allclose(net(ego, A, M), net(ego, hidden, M)), model
        assert not torch.allclose(net(ego, A, M), net(ego, visible, M)), model
    net = H.make_net("ego")
    assert torch.allclose(net(ego, A, M), net(ego, A + 1, M))       # the ego row reads no agent


def test_past_velocity_is_the_global_displacement_in_the_current_ego_frame(pool):
    ids = list(pool.clip_ids)
    labels = Oracle(pool).reveal(ids)
    rows = pool.frame_rows(ids)
    lrows = labels.rows_for_tokens(pool.frames["sample_token"].to_numpy(dtype=str)[rows])
    v = H.past_velocity(pool, labels, rows, lrows)
    X, Y, W = (pool.frames[c].to_numpy()[rows] for c in ("x", "y", "yaw"))

    def to_global(i, xy):
        c, s = np.cos(W[i]), np.sin(W[i])
        return np.array([X[i] + c * xy[0] - s * xy[1], Y[i] + s * xy[0] + c * xy[1]])

    checked = 0
    for i in range(1, len(rows)):
        cur = range(labels.offsets[lrows[i]], labels.offsets[lrows[i] + 1])
        prev = {labels.instance[b]: b for b in range(labels.offsets[lrows[i - 1]], labels.offsets[lrows[i - 1] + 1])}
        same_clip = pool.frames["clip_id"].to_numpy()[rows[i]] == pool.frames["clip_id"].to_numpy()[rows[i - 1]]
        for a in cur:
            b = prev.get(labels.instance[a]) if same_clip else None
            if b is None:
                np.testing.assert_array_equal(v[a], 0.0)
                continue
            d = (to_global(i, labels.xy[a]) - to_global(i - 1, labels.xy[b])) / 0.5     # global m/s
            c, s = np.cos(W[i]), np.sin(W[i])
            np.testing.assert_allclose(v[a], [c * d[0] + s * d[1], -s * d[0] + c * d[1]], atol=1e-9)
            checked += 1
    assert checked > 0
