"""ActiveFT baseline (Xie et al., CVPR 2023): parametric centroids matched to the pool's distribution.

Embeddings are L2-normalised; K = n centroids start at n random samples and minimise, with Adam,
L = −mean_i [ s_i/τ − log(e^{s_i/τ} + λ Σ_j e^{cos(θ_j, θ_{c_i})/τ}) ] (s_i the cosine of sample i to
its nearest centroid c_i; the reference code's form, in log-domain). Then each centroid in turn takes
its most similar sample not yet taken.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from curation.errors import SelectionError
from curation.outputs import PlannerOutputs
from curation.select.coreset import clip_embeddings
from curation.select.selection import Selection, candidate_ids, resolve_budget

TEMPERATURE = 0.07
TOPK = 64
CENTROID_CHUNK = 256
SMALL_PROBLEM = 1 << 24  # N·n·D below which one torch thread is used


def activeft(emb: np.ndarray, n: int, seed: int = 0, temperature: float = TEMPERATURE, lr: float = 1e-3,
             max_iter: int = 300, batch_size: int = 100_000, balance: float = 1.0) -> np.ndarray:
    """n distinct row indices of emb (N, D), in centroid order.

    Each iteration uses the whole pool when N ≤ batch_size, else ``batch_size`` rows drawn with a
    ``torch.Generator`` seeded by ``seed`` (which also draws the initial centroids).
    """
    emb = np.asarray(emb, dtype=np.float32)
    if emb.ndim != 2:
        raise ValueError(f"emb must be (N, D), got {emb.shape}")
    N = emb.shape[0]
    if n > N:
        raise SelectionError(f"activeft: n = {n} is larger than the {N} candidates")
    if temperature <= 0 or max_iter < 0 or batch_size < 1:
        raise SelectionError(f"activeft: need temperature > 0, max_iter >= 0, batch_size >= 1; got "
                             f"{temperature}, {max_iter}, {batch_size}")
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    import torch  # lazily: the rest of curation.select stays light to import

    # small problems are dominated by per-op overhead, which extra intra-op threads only add to
    prev_threads = torch.get_num_threads()
    if N * n * emb.shape[1] <= SMALL_PROBLEM:
        torch.set_num_threads(1)
    try:
        return _optimise(torch, emb, n, seed, temperature, lr, max_iter, batch_size, balance)
    finally:
        torch.set_num_threads(prev_threads)


def _optimise(torch, emb, n, seed, temperature, lr, max_iter, batch_size, balance) -> np.ndarray:
    N = emb.shape[0]
    g = torch.Generator().manual_seed(int(seed))
    feats = torch.nn.functional.normalize(torch.from_numpy(emb.copy()), dim=1)
    init = torch.randperm(N, generator=g)[:n]
    theta = torch.nn.Parameter(feats[init].clone())
    opt = torch.optim.Adam([theta], lr=lr)
    log_bal = float(np.log(balance))
    for _ in range(int(max_iter)):
        f = feats if N <= batch_size else feats[torch.randperm(N, generator=g)[:batch_size]]
        c = torch.nn.functional.normalize(theta, dim=1)
        s, owner = (f @ c.T / temperature).max(dim=1)
        lcs = torch.logsumexp(c.detach() @ c.T / temperature, dim=0)    # (K,), grad into column centroid
        loss = -(s - torch.logaddexp(s, log_bal + lcs[owner])).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    with torch.no_grad():
        c = torch.nn.functional.normalize(theta.detach(), dim=1)
        return _assign(feats, c)


def _assign(feats, centres) -> np.ndarray:
    """Greedy de-duplication: centroid j (in order) takes its most similar row not yet taken.

    feats (N, D), centres (K, D): L2-normalised torch tensors."""
    import torch

    N, K = feats.shape[0], centres.shape[0]
    k = min(TOPK, N)
    taken = np.zeros(N, dtype=bool)
    out = np.empty(K, dtype=np.int64)
    for j0 in range(0, K, CENTROID_CHUNK):
        sims = centres[j0:j0 + CENTROID_CHUNK] @ feats.T                 # (chunk, N)
        top = torch.topk(sims, k, dim=1).indices.numpy()
        for r in range(top.shape[0]):  # one step per centroid (the budget), not per sample
            free = top[r][~taken[top[r]]]
            if free.size:
                u = int(free[0])
            else:
                order = torch.argsort(sims[r], descending=True, stable=True).numpy()
                u = int(order[~taken[order]][0])
            taken[u] = True
            out[j0 + r] = u
    return out


def _candidate_embeddings(pool, source, cands) -> np.ndarray:
    if isinstance(source, pd.DataFrame):
        missing = pd.Index(cands).difference(source.index)
        if len(missing):
            raise SelectionError(f"embeddings miss {len(missing)} candidate clip(s), first {missing[0]}")
        return source.loc[cands].to_numpy(np.float32)
    if isinstance(source, np.ndarray):
        if source.ndim != 2 or source.shape[0] != len(pool):
            raise SelectionError(f"embeddings must be (n_clips={len(pool)}, D) in pool order, got {source.shape}")
        return source[pool.clips.index.get_indexer(cands)].astype(np.float32)
    if isinstance(source, PlannerOutputs) or isinstance(source, str):
        return clip_embeddings(pool, source, cands)
    raise TypeError(f"expected PlannerOutputs, a path, a DataFrame or an array, got {type(source).__name__}")


def activeft_selection(pool, outputs_or_embeddings, n: int, labeled=(), seed: int = 0,
                       temperature: float = TEMPERATURE, lr: float = 1e-3, max_iter: int = 300,
                       batch_size: int = 100_000, allow_fewer: bool = False) -> Selection:
    """ActiveFT over the unlabeled clips' embeddings: PlannerOutputs (or their path; clip = mean of its
    frame embeddings), a DataFrame indexed by clip id, or an (n_clips, D) array in pool order."""
    cands = candidate_ids(pool, labeled)
    k = resolve_budget(n, len(cands), allow_fewer)
    emb = _candidate_embeddings(pool, outputs_or_embeddings, cands)
    picked = activeft(emb, k, seed, temperature, lr, max_iter, batch_size)
    params = {"n": int(n), "seed": int(seed), "temperature": float(temperature), "lr": float(lr),
              "max_iter": int(max_iter), "batch_size": int(batch_size), "allow_fewer": bool(allow_fewer)}
    return Selection(ids=[cands[i] for i in picked], strategy="activeft", params=params)
