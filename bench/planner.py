"""Benchmark of the built-in planners: where the time goes, throughput, and the quality table.

    .venv/bin/python bench/planner.py                              # the default pool (built on first use)
    .venv/bin/python bench/planner.py --dataroot D --version V     # any nuScenes-format dataset
    .venv/bin/python bench/planner.py --builder                    # tests/builder.py's 6-scene dataset

Prints: BEV cache build (frames/s), a per-step profile of training (data / forward / loss / backward
+ step, medians over batches), training and inference samples/s, the projected time of a 20-epoch
run on 700 clips × 40 frames, and val-split L2 / collision for constant velocity, the ego-status
MLP and the LiDAR BEV planner, all trained on 100% of the train split.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def detection_quality(o, labels, score: float, radius: float):
    """(precision, recall, n labeled) of detected centres against labeled ones, per frame, greedy."""
    lrow = labels.rows_for_tokens(o.sample_token)
    tp = n_det = n_gt = 0
    for f in range(o.n_frames):
        a, b = o.agent_offsets[f], o.agent_offsets[f + 1]
        d = o.agent_xy[a:b][o.agent_score[a:b] >= score]
        la, lb = labels.offsets[lrow[f]], labels.offsets[lrow[f] + 1]
        g = labels.xy[la:lb]
        g = g[(np.abs(g) < 32).all(1)]
        n_det += len(d)
        n_gt += len(g)
        if len(d) and len(g):
            dist = np.linalg.norm(d[:, None] - g[None], axis=-1)
            used = set()
            for i in np.argsort(dist.min(1)):
                j = int(np.argmin(np.where(np.isin(np.arange(len(g)), list(used)), np.inf, dist[i])))
                if dist[i, j] <= radius and j not in used:
                    used.add(j)
                    tp += 1
    return tp / max(n_det, 1), tp / max(n_gt, 1), n_gt


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--dataroot")
    ap.add_argument("--version")
    ap.add_argument("--builder", action="store_true", help="use tests/builder.py's dataset")
    ap.add_argument("--epochs", type=int, default=20)
    ap.add_argument("--mlp-epochs", type=int, default=300)
    ap.add_argument("--profile-batches", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--lr", type=float, help="lidar-bev learning rate (default: the planner's, 2e-4)")
    ap.add_argument("--frame-stride", type=int, help="lidar-bev frame stride (default: the planner's)")
    ap.add_argument("--threads", type=int, help="torch threads (sets $ACTIVEAD_TORCH_THREADS; 1 or 2)")
    ap.add_argument("--fresh-cache", action="store_true", help="time the BEV cache build in a fresh cache dir")
    args = ap.parse_args()

    if args.threads:
        os.environ["ACTIVEAD_TORCH_THREADS"] = str(args.threads)
    import torch

    from curation.metrics import evaluate
    from curation.oracle import Oracle
    from curation.pool import load_pool
    from model.bev import load_bev
    from model.common import ego_state, set_threads
    from model.lidar_bev import LidarBEVPlanner, build_targets, losses
    from model.net import BEVNet, bev_input
    from model.reference import ConstantVelocity, EgoMLP

    if args.fresh_cache:
        os.environ["ACTIVEAD_HOME"] = tempfile.mkdtemp(prefix="activead-bench-")
    if args.builder:
        from tests.builder import VERSION, build_dataset
        root = tempfile.mkdtemp(prefix="activead-builder-")
        build_dataset(root)
        args.dataroot, args.version = root, VERSION
    pool = load_pool(args.dataroot, args.version)
    train, val = pool.split("train"), pool.split("val")
    threads = set_threads()
    print(f"pool {pool.source.dataroot} ({pool.source.version}): train {len(train)} clips / {len(train.frames)} "
          f"frames, val {len(val)} clips / {len(val.frames)} frames; torch {torch.__version__}, {threads} thread(s)")

    # --- BEV cache ----------------------------------------------------------------------------
    extra = {k: v for k, v in (("lr", args.lr), ("frame_stride", args.frame_stride)) if v is not None}
    planner = LidarBEVPlanner(epochs=args.epochs, **extra)
    cfg = planner.config
    t0 = time.perf_counter()
    bev = load_bev(pool, train.clip_ids, cfg.bev, progress=True)
    load_bev(pool, val.clip_ids, cfg.bev, progress=True)
    t_cache = time.perf_counter() - t0
    t0 = time.perf_counter()
    load_bev(pool, train.clip_ids, cfg.bev, progress=False)
    t_reload = time.perf_counter() - t0
    n_all = len(train.frames) + len(val.frames)
    print(f"BEV cache: {t_cache:.1f} s for {n_all} frames ({n_all / t_cache:.0f} frames/s, includes reuse of an "
          f"existing cache); reload of train {t_reload:.2f} s; {bev.nbytes / 1e6:.1f} MB uint8 for train")

    # --- profile one training step ------------------------------------------------------------
    oracle = Oracle(pool)
    labels = oracle.reveal(train.clip_ids)
    rows = pool.frame_rows(train.clip_ids)
    tg = {k: torch.from_numpy(v) for k, v in build_targets(labels, cfg).items()}
    tg["ego"] = torch.from_numpy(ego_state(pool, rows))
    tg["cmd"] = torch.from_numpy(pool.command_index[rows].astype(np.int64))
    tg["ego_fut"] = torch.from_numpy(pool.ego_fut[rows].astype(np.float32))
    tg["ego_mask"] = torch.from_numpy(pool.ego_fut_mask[rows].astype(np.float32))
    bev_t = torch.from_numpy(bev)
    torch.manual_seed(0)
    net = BEVNet(cfg.width, cfg.modes).to(memory_format=torch.channels_last)
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    rng = np.random.default_rng(0)
    parts = {"data": [], "forward": [], "loss": [], "backward+step": []}
    for i in range(args.profile_batches + 2):
        t = [time.perf_counter()]
        b = torch.from_numpy(np.sort(rng.choice(len(rows), size=min(cfg.batch_size, len(rows)), replace=False)))
        batch = {k: v[b] for k, v in tg.items()}
        x = bev_input(bev_t[b])
        t.append(time.perf_counter())
        out = net(x, batch["ego"])
        t.append(time.perf_counter())
        ls = losses(out, batch, cfg.modes, net.agent_heads)
        t.append(time.perf_counter())
        opt.zero_grad()
        ls["total"].backward()
        opt.step()
        t.append(time.perf_counter())
        if i >= 2:
            for k, a, z in zip(parts, t[:-1], t[1:], strict=True):
                parts[k].append(z - a)
    med = {k: float(np.median(v)) for k, v in parts.items()}
    step = sum(med.values())
    print(f"training step, batch {cfg.batch_size} (median of {args.profile_batches}): " +
          ", ".join(f"{k} {1e3 * v:.1f} ms ({100 * v / step:.0f}%)" for k, v in med.items()) +
          f" -> {cfg.batch_size / step:.0f} samples/s")

    # --- quality table + throughput -----------------------------------------------------------
    rows_table = []
    cv = ConstantVelocity().fit(pool, train.clip_ids, Oracle(pool), args.seed)
    t0 = time.perf_counter()
    mlp = EgoMLP(epochs=args.mlp_epochs).fit(pool, train.clip_ids, Oracle(pool), args.seed)
    t_mlp = time.perf_counter() - t0
    t0 = time.perf_counter()
    bevp = planner.fit(pool, train.clip_ids, Oracle(pool), args.seed, progress=True)
    t_bev = time.perf_counter() - t0
    seen = sum(h["samples"] for h in bevp.history)
    sps = seen / t_bev
    val_labels = Oracle(pool).labels(val.clip_ids)
    for name, fitted in (("constant-velocity", cv), ("ego-mlp", mlp), ("lidar-bev", bevp)):
        t0 = time.perf_counter()
        o = fitted.predict(val, val.clip_ids)
        t_pred = time.perf_counter() - t0
        res = evaluate(val, o, val_labels)
        rows_table.append((name, res, o.n_frames / t_pred))
    o = bevp.predict(val, val.clip_ids)
    det = detection_quality(o, val_labels, score=0.3, radius=2.0)
    print(f"lidar-bev detection on val (score >= 0.3, centre within 2 m, |x|,|y| < 32 m): precision "
          f"{det[0]:.2f}, recall {det[1]:.2f} over {det[2]} labeled agents")
    n_frames_default = 700 * 40
    per_epoch = n_frames_default / cfg.frame_stride
    print(f"lidar-bev training: {args.epochs} epochs, {seen} samples in {t_bev:.1f} s = {sps:.0f} samples/s "
          f"(frame_stride {cfg.frame_stride}); ego-mlp {t_mlp:.1f} s")
    print(f"projected 20-epoch run on 700 clips x 40 frames: {20 * per_epoch / sps / 60:.1f} min "
          f"({per_epoch:.0f} samples/epoch), BEV cache excluded")
    print(f"\nval split, {rows_table[0][1]['frames']} key frames with 6 future steps")
    print(f"{'planner':<20}{'L2@1s':>8}{'L2@2s':>8}{'L2@3s':>8}{'L2avg':>8}{'col@1s':>8}{'col@2s':>8}{'col@3s':>8}"
          f"{'colavg':>8}{'rot.avg':>8}{'infer/s':>9}")
    for name, r, ips in rows_table:
        L, C = r["L2"], r["collision"]
        print(f"{name:<20}" + "".join(f"{L[k]:>8.3f}" for k in ("1s", "2s", "3s", "avg")) +
              "".join(f"{C[k]:>8.3f}" for k in ("1s", "2s", "3s", "avg")) + f"{r['collision_rotated']['avg']:>8.3f}"
              f"{ips:>9.0f}")
    cvr, mlpr, bevr = (r for _, r, _ in rows_table)
    print(f"\nlidar-bev vs constant velocity, L2 avg: {bevr['L2']['avg']:.3f} vs {cvr['L2']['avg']:.3f} m "
          f"({100 * (1 - bevr['L2']['avg'] / max(cvr['L2']['avg'], 1e-12)):+.1f}% better)")
    print(f"lidar-bev vs ego-mlp, collision avg: {bevr['collision']['avg']:.3f} vs {mlpr['collision']['avg']:.3f} % "
          f"({mlpr['collision']['avg'] - bevr['collision']['avg']:+.3f} points better)")


if __name__ == "__main__":
    main()
