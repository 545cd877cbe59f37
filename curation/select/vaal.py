"""VAAL (Sinha et al. 2019) on the planner's raw sensor rasters, retrained every round.

A VAE learns a latent space of labeled and unlabeled clips; a discriminator learns to tell them
apart while the VAE learns to fool it. The unlabeled clips the discriminator is surest are
unlabeled (lowest probability of "labeled", mean over the clip's frames) are selected.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from curation.select.rasters import clip_rasters
from curation.select.selection import Selection, candidate_ids, resolve_budget


def _nets(channels: int, latent: int, size: int):
    import torch.nn as nn
    s = size // 8
    enc = nn.Sequential(nn.Conv2d(channels, 32, 4, 2, 1), nn.ReLU(), nn.Conv2d(32, 64, 4, 2, 1), nn.ReLU(),
                        nn.Conv2d(64, 128, 4, 2, 1), nn.ReLU(), nn.Flatten(), nn.Linear(128 * s * s, 2 * latent))
    dec = nn.Sequential(nn.Linear(latent, 128 * s * s), nn.Unflatten(1, (128, s, s)), nn.ReLU(),
                        nn.ConvTranspose2d(128, 64, 4, 2, 1), nn.ReLU(), nn.ConvTranspose2d(64, 32, 4, 2, 1),
                        nn.ReLU(), nn.ConvTranspose2d(32, channels, 4, 2, 1))
    disc = nn.Sequential(nn.Linear(latent, 128), nn.ReLU(), nn.Linear(128, 128), nn.ReLU(), nn.Linear(128, 1))
    return enc, dec, disc


def vaal_scores(x: np.ndarray, labeled_mask: np.ndarray, seed: int = 0, latent: int = 32, epochs: int = 15,
                batch_size: int = 64, lr: float = 5e-4, adv_weight: float = 1.0) -> np.ndarray:
    """Discriminator probability of "labeled" per sample; x (M, C, S, S) in [0, 1], S divisible by 8."""
    import torch
    import torch.nn.functional as F
    g = torch.Generator().manual_seed(int(seed))
    torch.manual_seed(int(seed))
    enc, dec, disc = _nets(x.shape[1], latent, x.shape[2])
    opt_v = torch.optim.Adam(list(enc.parameters()) + list(dec.parameters()), lr=lr)
    opt_d = torch.optim.Adam(disc.parameters(), lr=lr)
    X = torch.from_numpy(x)
    lab = torch.from_numpy(np.flatnonzero(labeled_mask))
    unl = torch.from_numpy(np.flatnonzero(~labeled_mask))
    if len(lab) == 0 or len(unl) == 0:
        raise ValueError("VAAL needs labeled and unlabeled samples")
    steps = max(1, int(np.ceil(len(unl) / batch_size)))
    for _ in range(epochs):
        for _ in range(steps):
            bl = X[lab[torch.randint(len(lab), (batch_size,), generator=g)]]
            bu = X[unl[torch.randint(len(unl), (batch_size,), generator=g)]]
            both = torch.cat([bl, bu])
            h = enc(both)
            mu, logvar = h.chunk(2, dim=1)
            z = mu + torch.randn(mu.shape, generator=g) * (0.5 * logvar).exp()
            recon = F.binary_cross_entropy_with_logits(dec(z), both)
            kl = -0.5 * torch.mean(1 + logvar - mu.pow(2) - logvar.exp())
            adv = F.binary_cross_entropy_with_logits(disc(mu).squeeze(1), torch.ones(len(both)))
            opt_v.zero_grad()
            (recon + kl + adv_weight * adv).backward()
            opt_v.step()
            with torch.no_grad():
                mu = enc(both).chunk(2, dim=1)[0]
            target = torch.cat([torch.ones(len(bl)), torch.zeros(len(bu))])
            d_loss = F.binary_cross_entropy_with_logits(disc(mu).squeeze(1), target)
            opt_d.zero_grad()
            d_loss.backward()
            opt_d.step()
    with torch.no_grad():
        mu = torch.cat([enc(X[i:i + 512]).chunk(2, dim=1)[0] for i in range(0, len(X), 512)])
        return torch.sigmoid(disc(mu).squeeze(1)).numpy().astype(np.float64)


def vaal_selection(pool, sensor_inputs, n: int, labeled=(), seed: int = 0, epochs: int = 15,
                   allow_fewer: bool = False) -> Selection:
    """Select the ``n`` unlabeled clips least likely "labeled" to a VAAL discriminator (ties by clip id)."""
    import torch
    cands = candidate_ids(pool, labeled)
    k = resolve_budget(n, len(cands), allow_fewer)
    ids = list(pool.clips.index)
    x, owner = clip_rasters(pool, sensor_inputs, ids)
    is_lab = np.isin(np.asarray(ids, dtype=object), np.asarray(list(labeled), dtype=object))
    with torch.random.fork_rng():
        torch.set_num_threads(min(torch.get_num_threads(), 2))
        p = vaal_scores(x, is_lab[owner], seed=seed, epochs=epochs)
    per_clip = pd.Series(p).groupby(owner).mean()
    score = pd.Series(per_clip.to_numpy(), index=pd.Index(ids, name="clip_id"))
    cand = score.loc[cands].rename("p_labeled").reset_index()
    cand = cand.sort_values(["p_labeled", "clip_id"], kind="stable")
    picked = list(cand["clip_id"].iloc[:k])
    return Selection(ids=picked, strategy="vaal",
                     params={"n": int(n), "seed": int(seed), "epochs": int(epochs), "allow_fewer": bool(allow_fewer)})
