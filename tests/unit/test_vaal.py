"""VAAL's discriminator scores: the same inputs and seed give the same bytes, whatever the torch
thread count (a benchmark's worker and its serial run may differ in threads)."""

import numpy as np
import pytest

from curation.select.vaal import vaal_scores


@pytest.fixture(scope="module")
def case():
    rng = np.random.default_rng(0)
    x = rng.random((48, 3, 16, 16)).astype(np.float32)
    labeled = np.zeros(48, bool)
    labeled[:16] = True
    return x, labeled


def test_same_seed_same_bytes_on_one_thread_or_two(case):
    torch = pytest.importorskip("torch")
    x, labeled = case
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        a = vaal_scores(x, labeled, seed=1, epochs=3)
        b = vaal_scores(x, labeled, seed=1, epochs=3)
        torch.set_num_threads(2)
        c = vaal_scores(x, labeled, seed=1, epochs=3)
    finally:
        torch.set_num_threads(before)
    assert a.shape == (48,) and a.dtype == np.float64 and ((a > 0) & (a < 1)).all()
    assert a.tobytes() == b.tobytes() == c.tobytes()
    assert vaal_scores(x, labeled, seed=2, epochs=3).tobytes() != a.tobytes()


def test_needs_labeled_and_unlabeled(case):
    x, labeled = case
    for mask in (np.zeros(48, bool), np.ones(48, bool)):
        with pytest.raises(ValueError, match="needs labeled and unlabeled"):
            vaal_scores(x, mask, seed=0, epochs=1)
