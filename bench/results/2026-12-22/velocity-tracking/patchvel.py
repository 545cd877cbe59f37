"""A second-stage velocity: a small CNN on the raw BEV bit planes around each detection.

    python bench/results/2026-12-22/velocity-tracking/patchvel.py CKPT residual|absolute|weighted [OUT.json]

For each detection (score >= 0.2) of the checkpoint: the 41 × 41 cells (0.5 m: 20.5 m square) of
the BEV bit planes around it (the current sweep's three height bins above 0.3 m, density, and the
two previous key frames' sweeps, 0.5 s and 1 s earlier), its sub-cell offset, centre, class and,
with ``residual``, its velocity head's estimate, which the CNN then corrects (with ``absolute``
the CNN sees no head and predicts the velocity itself; ``weighted`` is ``absolute`` with each
agent's loss weighted by 1 + its speed / 2 m/s, against the bias on fast agents). Trained with L1 on the velocity of the
annotation nearest each train detection (within 2 m, with a next key frame; every train clip),
3,000 steps of 256, one-cycle AdamW 2e-3, seed 0; printed on val by speed bin against the head
(bench/velocity.py's matching). With OUT.json, also detgt.py's plan heads (seeds 0 and 1) on the
detections with these velocities (``det-boxes+patch-velocity``; the train detections' velocities are
the CNN's own training inputs, so in-sample), on val and test, written to OUT.json.
"""
import os
import sys
import time

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), "../../../.."))
sys.path[:0] = [ROOT, os.path.join(ROOT, "bench"), os.path.dirname(os.path.abspath(__file__))]

import numpy as np  # noqa: E402
import torch  # noqa: E402
from torch import nn  # noqa: E402
from velocity import velocity_errors  # noqa: E402

from curation.api import open_pool  # noqa: E402
from curation.engine import ModelRef  # noqa: E402
from curation.oracle import Oracle  # noqa: E402
from model.bev import BEVConfig, load_bev  # noqa: E402
from model.common import seed_everything, set_threads  # noqa: E402

R, HALF, W = 0.5, 32.0, 20      # m per cell, grid half range, patch half-width (cells)
SCORE, STEPS, BATCH = 0.2, 3000, 256
BITS = (1, 2, 3, 4, 6, 7)
BINS = ((0, 1), (1, 5), (5, 10), (10, 99))


def build(pool, oracle, out, split: str, residual: bool) -> dict:
    ids = list(pool.split(split).clip_ids)
    rows = pool.frame_rows(ids)
    bev = np.pad(load_bev(pool, ids, BEVConfig(), progress=False), ((0, 0), (W, W), (W, W)))
    labels = oracle.reveal(ids)
    lrows = labels.rows_for_tokens(pool.frames["sample_token"].to_numpy(dtype=str)[rows])
    det = np.flatnonzero(out.agent_score >= SCORE)
    fr = np.repeat(np.arange(out.n_frames), np.diff(out.agent_offsets))[det]
    xy = out.agent_xy[det]
    ci = np.clip(np.floor((xy[:, 0] + HALF) / R).astype(int) + W, W, bev.shape[1] - W - 1)
    cj = np.clip(np.floor((xy[:, 1] + HALF) / R).astype(int) + W, W, bev.shape[2] - W - 1)
    di = np.arange(-W, W + 1)
    patches = np.concatenate([bev[fr[k:k + 8192, None, None], ci[k:k + 8192, None, None] + di[None, :, None],
                                  cj[k:k + 8192, None, None] + di[None, None, :]] for k in range(0, len(det), 8192)])
    sub = np.stack([(xy[:, 0] + HALF) / R - (ci - W) - 0.5, (xy[:, 1] + HALF) / R - (cj - W) - 0.5], -1)
    tgt = np.zeros((len(det), 2), np.float32)
    ok = np.zeros(len(det), bool)
    for n, (a, f) in enumerate(zip(det, fr)):
        s, e = labels.offsets[lrows[f]], labels.offsets[lrows[f] + 1]
        if e == s:
            continue
        d = np.hypot(*(labels.xy[s:e] - out.agent_xy[a]).T)
        k = int(d.argmin())
        if d[k] < 2 and labels.fut_mask[s + k, 0]:
            tgt[n] = (labels.fut[s + k, 0] - labels.xy[s + k]) / 0.5
            ok[n] = True
    head = out.agent_velocity[det] / 10.0 * residual
    extra = np.concatenate([sub, head, xy / 30.0, np.eye(3)[out.agent_class[det].astype(int)]], -1).astype(np.float32)
    return {"det": det, "patches": patches, "extra": extra, "tgt": tgt, "ok": ok, "labels": labels, "lrows": lrows}


def planes(p: np.ndarray) -> torch.Tensor:
    p = torch.from_numpy(p).to(torch.int32)
    return torch.stack([(p >> b) & 1 for b in BITS], 1).float()


def block(i: int, o: int) -> nn.Module:
    return nn.Sequential(nn.Conv2d(i, o, 3, 2, 1), nn.BatchNorm2d(o), nn.ReLU(inplace=True))


class Net(nn.Module):
    def __init__(self, residual: bool):
        super().__init__()
        self.residual = residual
        self.conv = nn.Sequential(block(len(BITS), 16), block(16, 32), block(32, 64), block(64, 64))  # 41 -> 3
        self.fc = nn.Sequential(nn.Linear(64 * 9 + 9, 128), nn.ReLU(inplace=True), nn.Linear(128, 2))

    def forward(self, x, e):
        base = e[:, 2:4] * 10.0 if self.residual else 0.0
        return base + self.fc(torch.cat([self.conv(x).flatten(1), e], 1)) * 5.0


def predict(net: Net, out, d: dict) -> np.ndarray:
    """(A, 2) m/s: the CNN's velocity for the detections it sees, the head's for the others."""
    with torch.no_grad():
        v = np.concatenate([net(planes(d["patches"][i:i + 2048]), torch.from_numpy(d["extra"][i:i + 2048])).numpy()
                            for i in range(0, len(d["det"]), 2048)])
    vv = out.agent_velocity.copy()
    vv[d["det"]] = v
    return vv


def plan_heads(pool, oracle, outs: dict, vel: dict, out_path: str) -> None:
    """detgt.py's plan heads on the detections, each with its velocity from ``vel`` (split -> (A, 2))."""
    import detgt
    import headroom as H

    from curation.metrics import evaluate
    from curation.pool.writer import atomic_write_json
    from model.common import outputs_for_rows
    sets = {}
    for s, out in outs.items():
        d = detgt.data(pool, oracle, out, s)
        pA = d["dA"].copy()
        for i in range(out.n_frames):
            a = H.nearest_detections(out, i, detgt.N)                # detection_features' choice
            pA[i, :len(a), H.VELOCITY] = vel[s][a] / 10.0
        d["pA"] = pA
        sets[s] = d
    tr = sets.pop("train")
    rows = []
    for seed in (0, 1):
        trd = dict(tr)
        trd["dA"] = tr["pA"]
        net = H.train(pool, trd, "det-boxes+velocity", seed, 3000)
        for split, d in sets.items():
            with torch.no_grad():
                plan = net(*(torch.from_numpy(d[k]) for k in ("ego", "pA", "dM"))).numpy().astype(np.float64)
            r = evaluate(pool, outputs_for_rows(pool, d["rows"], plan), d["labels"], metric="vad")
            rows.append({"model": "det-boxes+patch-velocity", "seed": seed, "eval_split": split,
                         "L2_avg": r["L2"]["avg"], "col_avg": r["collision"]["avg"]})
            print(rows[-1], flush=True)
        atomic_write_json(out_path, {"rows": rows}, indent=1)


def main(ckpt: str, mode: str, plan_out: str | None = None) -> None:
    set_threads()
    residual = {"residual": True, "absolute": False, "weighted": False}[mode]
    pool = open_pool()
    oracle = Oracle(pool)
    fitted = ModelRef(ckpt).load()
    splits = ("train", "val", "test") if plan_out else ("train", "val")
    outs = {s: fitted.predict(pool.split(s), pool.split(s).clip_ids) for s in splits}
    tr, va = (build(pool, oracle, outs[s], s, residual) for s in ("train", "val"))
    seed_everything(0)
    net = Net(residual)
    opt = torch.optim.AdamW(net.parameters(), 2e-3, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, 2e-3, total_steps=STEPS)
    idx = np.flatnonzero(tr["ok"])
    g = np.random.default_rng(0)
    t0 = time.perf_counter()
    for it in range(STEPS):
        b = g.choice(idx, BATCH)
        p = net(planes(tr["patches"][b]), torch.from_numpy(tr["extra"][b]))
        y = torch.from_numpy(tr["tgt"][b])
        w = 1.0 + y.norm(dim=-1) / 2.0 if mode == "weighted" else torch.ones(len(b))
        loss = ((p - y).abs().sum(-1) * w).sum() / w.sum()
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        if it % 500 == 0 or it == STEPS - 1:
            print(f"step {it} train L1 {float(loss.detach()):.3f} ({time.perf_counter() - t0:.0f} s)", flush=True)
    net.eval()
    vv = predict(net, outs["val"], va)
    out = outs["val"]
    for name, vel in (("head", out.agent_velocity), (f"patch-{mode}", vv)):
        e = velocity_errors(out, va["labels"], va["lrows"], vel)
        s, h = e["speed"], e["head"]
        print(f"{name:15s} mean {h.mean():.3f} moving {h[s > 1].mean():.3f} | "
              + " ".join(f"{lo}-{hi}: {h[(s >= lo) & (s < hi)].mean():.2f}" for lo, hi in BINS), flush=True)
    if plan_out:
        vel = {"val": vv, "train": predict(net, outs["train"], tr)}
        vel["test"] = predict(net, outs["test"], build(pool, oracle, outs["test"], "test", residual))
        plan_heads(pool, oracle, outs, vel, plan_out)


if __name__ == "__main__":
    main(*sys.argv[1:4])
