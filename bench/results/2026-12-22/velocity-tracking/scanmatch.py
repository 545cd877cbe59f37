"""Scan-matching velocities: per detection, the shift of the previous sweeps that best matches the current one.

    python bench/results/2026-12-22/velocity-tracking/scanmatch.py CKPT

For each detection (score >= 0.2) of the checkpoint on val: the current sweep's occupancy above
0.3 m (BEV bit planes 1-3, 0.5 m cells) in a 5.5 m square around its centre is the template; the
previous key frame's sweep (bit 6, 0.5 s earlier, already in the current ego frame) and the one
before (bit 7, 1 s) are searched over displacements d of up to 8 m (the previous at -d, the one
before at -2d), each by normalised cross-correlation, summed, minus lam * |d - 0.5 s * head's
velocity| (cells); a parabola refines the peak. v = d / 0.5 s. Printed by speed bin against the
velocity head (bench/velocity.py's matching). A development probe; prints only.
"""
import os
import sys
import time

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), "../../../.."))
sys.path[:0] = [ROOT, os.path.join(ROOT, "bench")]

import numpy as np  # noqa: E402
from scipy.signal import correlate2d  # noqa: E402
from velocity import velocity_errors  # noqa: E402

from curation.api import open_pool  # noqa: E402
from curation.engine import ModelRef  # noqa: E402
from curation.oracle import Oracle  # noqa: E402
from model.bev import BEVConfig, load_bev  # noqa: E402

R, HALF = 0.5, 32.0   # m per cell, grid half range (BEVConfig's defaults)
W_T, W_S = 5, 16      # template half-width (cells: 2.5 m), search half-range (cells: 8 m)
BINS = ((0, 1), (1, 5), (5, 10), (10, 99))


def ncc(win: np.ndarray, T: np.ndarray) -> np.ndarray:
    """Normalised correlation of template T with every shift of it inside win; index k of either
    axis is the displacement d = k - (len - 1) / 2 from the earlier sweep to the current one."""
    c = correlate2d(win, T, mode="valid")[::-1, ::-1]
    n = correlate2d(win, np.ones_like(T), mode="valid")[::-1, ::-1]
    return c / np.sqrt(T.sum() * np.maximum(n, 1.0))


def refine(score: np.ndarray, k: tuple) -> np.ndarray:
    """Sub-cell offset of the peak k of score by a parabola along each axis."""
    off = np.zeros(2)
    for ax in (0, 1):
        if 0 < k[ax] < score.shape[ax] - 1:
            lo, hi = list(k), list(k)
            lo[ax] -= 1
            hi[ax] += 1
            m1, c0, p1 = score[tuple(lo)], score[k], score[tuple(hi)]
            den = m1 - 2 * c0 + p1
            if den < 0:
                off[ax] = 0.5 * (m1 - p1) / den
    return off


def scan(bev: np.ndarray, out, lam: float, score_min: float = 0.2) -> np.ndarray:
    """(A, 2) m/s per detection of ``out`` (NaN where not scanned: low score or an empty template)."""
    P = W_T + 2 * W_S
    pad = ((0, 0), (P, P), (P, P))
    cur = np.pad((((bev >> 1) & 7) > 0).astype(np.float32), pad)
    p6 = np.pad(((bev >> 6) & 1).astype(np.float32), pad)
    p7 = np.pad(((bev >> 7) & 1).astype(np.float32), pad)
    dd = np.arange(-W_S, W_S + 1)
    v = np.full((len(out.agent_xy), 2), np.nan)
    off = out.agent_offsets
    for i in range(out.n_frames):
        for a in range(off[i], off[i + 1]):
            if out.agent_score[a] < score_min:
                continue
            x, y = out.agent_xy[a]
            ci, cj = int(np.floor((x + HALF) / R)) + P, int(np.floor((y + HALF) / R)) + P
            T = cur[i, ci - W_T:ci + W_T + 1, cj - W_T:cj + W_T + 1]
            if T.sum() < 2:
                continue
            w6 = p6[i, ci - W_T - W_S:ci + W_T + W_S + 1, cj - W_T - W_S:cj + W_T + W_S + 1]
            w7 = p7[i, ci - W_T - 2 * W_S:ci + W_T + 2 * W_S + 1, cj - W_T - 2 * W_S:cj + W_T + 2 * W_S + 1]
            score = ncc(w6, T) + ncc(w7, T)[::2, ::2]
            if lam:
                hd = out.agent_velocity[a] * 0.5 / R
                score = score - lam * np.hypot(dd[:, None] - hd[0], dd[None, :] - hd[1])
            k = np.unravel_index(np.argmax(score), score.shape)
            v[a] = (dd[list(k)] + refine(score, k)) * R / 0.5
    return v


def by_speed(err: dict, key: str) -> str:
    s, h = err["speed"], err[key]
    return f"mean {h.mean():.3f} moving {h[s > 1].mean():.3f} | " + " ".join(
        f"{lo}-{hi}: {h[(s >= lo) & (s < hi)].mean():.2f}" for lo, hi in BINS)


def val_inputs(ckpt: str):
    """The checkpoint's val outputs, the val BEV (F, H, W) uint8, the val labels and their rows."""
    pool = open_pool()
    sp = pool.split("val")
    ids = list(sp.clip_ids)
    out = ModelRef(ckpt).load().predict(sp, ids)
    bev = load_bev(pool, ids, BEVConfig(), progress=False)
    labels = Oracle(pool).reveal(ids)
    lrows = labels.rows_for_tokens(pool.frames["sample_token"].to_numpy(dtype=str)[pool.frame_rows(ids)])
    return out, bev, labels, lrows


def main(ckpt: str) -> None:
    out, bev, labels, lrows = val_inputs(ckpt)
    print("head            ", by_speed(velocity_errors(out, labels, lrows, out.agent_velocity), "head"), flush=True)
    for lam in (0.0, 0.02, 0.05):
        t = time.perf_counter()
        v = scan(bev, out, lam)
        v = np.where(np.isfinite(v), v, out.agent_velocity)
        print(f"scan lam {lam:<4} ({time.perf_counter() - t:.0f} s)", by_speed(velocity_errors(out, labels, lrows, v), "head"),
              flush=True)


if __name__ == "__main__":
    main(sys.argv[1])
