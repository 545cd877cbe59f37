"""A label-free encoder for ActiveFT: a convolutional autoencoder on the sensor rasters of the whole
pool, trained once per pool and seed and cached. A clip's embedding is the mean bottleneck of its
frames, (n_clips, D) float32 in pool order."""

from __future__ import annotations

import hashlib
import os

import numpy as np

from curation.errors import ActiveADError
from curation.io import read_npy
from curation.pool.writer import atomic_write_bytes
from curation.select.rasters import clip_rasters

EMBED_DIM = 64  # the bottleneck's width: the label-free embeddings are (n_clips, EMBED_DIM)


def train_autoencoder(x: np.ndarray, seed: int = 0, dim: int = EMBED_DIM, epochs: int = 20, batch_size: int = 64,
                      lr: float = 1e-3) -> np.ndarray:
    """Bottleneck features (M, dim) of an autoencoder trained on x (M, C, S, S) in [0, 1]."""
    import torch
    import torch.nn as nn
    import torch.nn.functional as F
    torch.manual_seed(int(seed))
    g = torch.Generator().manual_seed(int(seed))
    C, S = x.shape[1], x.shape[2]
    s = S // 8
    enc = nn.Sequential(nn.Conv2d(C, 32, 4, 2, 1), nn.ReLU(), nn.Conv2d(32, 64, 4, 2, 1), nn.ReLU(),
                        nn.Conv2d(64, 64, 4, 2, 1), nn.ReLU(), nn.Flatten(), nn.Linear(64 * s * s, dim))
    dec = nn.Sequential(nn.Linear(dim, 64 * s * s), nn.Unflatten(1, (64, s, s)), nn.ReLU(),
                        nn.ConvTranspose2d(64, 64, 4, 2, 1), nn.ReLU(), nn.ConvTranspose2d(64, 32, 4, 2, 1),
                        nn.ReLU(), nn.ConvTranspose2d(32, C, 4, 2, 1))
    opt = torch.optim.Adam(list(enc.parameters()) + list(dec.parameters()), lr=lr)
    X = torch.from_numpy(x)
    for _ in range(epochs):
        perm = torch.randperm(len(X), generator=g)
        for i in range(0, len(X), batch_size):
            b = X[perm[i:i + batch_size]]
            loss = F.binary_cross_entropy_with_logits(dec(enc(b)), b)
            opt.zero_grad()
            loss.backward()
            opt.step()
    with torch.no_grad():
        return torch.cat([enc(X[i:i + 512]) for i in range(0, len(X), 512)]).numpy().astype(np.float32)


def label_free_embeddings(pool, sensor_inputs, seed: int = 0, cache_dir: str | None = None,
                          epochs: int = 20) -> np.ndarray:
    """(n_clips, D) float32 clip embeddings in pool order, cached by pool fingerprint and seed."""
    key = hashlib.sha256(f"{pool.fingerprint}:{seed}:{epochs}".encode()).hexdigest()[:16]
    path = os.path.join(cache_dir, f"ae-{key}.npy") if cache_dir else None
    if path:
        try:  # header first, exact size, no pickle; a missing or damaged entry is trained (again) and written
            emb = read_npy(path, ActiveADError, "embedding cache entry", dtype=np.float32,
                           shape=(len(pool.clips), EMBED_DIM))
            if np.isfinite(emb).all():
                return emb
        except ActiveADError:
            pass
    import torch
    ids = list(pool.clips.index)
    x, owner = clip_rasters(pool, sensor_inputs, ids)
    with torch.random.fork_rng():
        feats = train_autoencoder(x, seed=seed, epochs=epochs)
    emb = np.zeros((len(ids), feats.shape[1]), dtype=np.float32)
    np.add.at(emb, owner, feats)
    emb /= np.bincount(owner, minlength=len(ids))[:, None].clip(min=1)
    if path:
        import io
        buf = io.BytesIO()
        np.save(buf, emb)
        atomic_write_bytes(path, buf.getvalue())
    return emb
