"""Plan heads on a planner's detections, with its velocities and with the true ones.

    python bench/results/2026-12-22/velocity-tracking/detgt.py CKPT OUT.json [MODEL,...]

bench/headroom.py's ``det-boxes`` and ``det-boxes+velocity`` heads on the checkpoint's detections
(score >= 0.3, the 16 nearest; velocity from the most likely motion mode), and
``det-boxes+true-velocity``: the same detections, each with the true velocity (next annotation's
displacement / 0.5 s) of the annotation nearest to it within 2 m, 0 if none. What perfect
velocities on these detections would give. That velocity is the displacement to the *next* key
frame, so it knows 0.5 s of the agent's future (a braking lead car); ``det-boxes+past-velocity``
gives each detection instead its annotation's displacement *from the previous* key frame (the same
instance, moved into the current ego frame; 0 if none), which a perfect tracker could know at the
time. MODEL,... picks the rows (default: all four). Every train clip, 3,000 steps, seeds 0 and 1, VAD's
metric on val and test.
"""
import os
import sys

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), "../../../.."))
sys.path[:0] = [ROOT, os.path.join(ROOT, "bench")]

import headroom as H  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from curation.api import open_pool  # noqa: E402
from curation.engine import ModelRef  # noqa: E402
from curation.metrics import evaluate  # noqa: E402
from curation.oracle import Oracle  # noqa: E402
from curation.pool.writer import atomic_write_json  # noqa: E402
from model.common import outputs_for_rows, set_threads  # noqa: E402

N = 16


MODELS = {"det-boxes": "dA", "det-boxes+velocity": "dA", "det-boxes+true-velocity": "gA",
          "det-boxes+past-velocity": "qA"}


def data(pool, oracle, out, split: str) -> dict:
    d = H.split_data(pool, oracle, split, N)
    labels = d["labels"]
    lrows = labels.rows_for_tokens(pool.frames["sample_token"].to_numpy(dtype=str)[d["rows"]])
    past = H.past_velocity(pool, labels, d["rows"], lrows)
    d["dA"], d["dM"] = H.detection_features(out, N)
    gA, qA = d["dA"].copy(), d["dA"].copy()
    for i in range(out.n_frames):
        a = H.nearest_detections(out, i, N)                          # detection_features' choice
        ls, le = labels.offsets[lrows[i]], labels.offsets[lrows[i] + 1]
        gv = np.zeros((len(a), 2), np.float32)
        pv = np.zeros((len(a), 2), np.float32)
        if le > ls and len(a):
            D = np.hypot(out.agent_xy[a][:, None, 0] - labels.xy[ls:le][None, :, 0],
                         out.agent_xy[a][:, None, 1] - labels.xy[ls:le][None, :, 1])
            k = D.argmin(1)
            ok = D[np.arange(len(a)), k] < 2.0
            v = (labels.fut[ls + k, 0] - labels.xy[ls + k]) / 0.5 * labels.fut_mask[ls + k, 0][:, None]
            gv[ok] = v[ok]
            pv[ok] = past[ls + k][ok]
        gA[i, :len(a), H.VELOCITY] = gv / 10.0
        qA[i, :len(a), H.VELOCITY] = pv / 10.0
    d["gA"], d["qA"] = gA, qA
    return d


def main(ckpt: str, out_path: str, models: str = ",".join(MODELS)) -> None:
    set_threads()
    pool = open_pool()
    oracle = Oracle(pool)
    fitted = ModelRef(ckpt).load()
    sets = {s: data(pool, oracle, fitted.predict(pool.split(s), pool.split(s).clip_ids), s)
            for s in ("train", "val", "test")}
    tr = sets.pop("train")
    rows = []
    for seed in (0, 1):
        for name in models.split(","):
            key = MODELS[name]
            trd = dict(tr)
            trd["dA"] = tr[key]
            net = H.train(pool, trd, "det-boxes" if name == "det-boxes" else "det-boxes+velocity", seed, 3000)
            for split, d in sets.items():
                with torch.no_grad():
                    plan = net(*(torch.from_numpy(d[k]) for k in ("ego", key, "dM"))).numpy().astype(np.float64)
                r = evaluate(pool, outputs_for_rows(pool, d["rows"], plan), d["labels"], metric="vad")
                rows.append({"model": name, "seed": seed, "eval_split": split, "L2_avg": r["L2"]["avg"],
                             "col_avg": r["collision"]["avg"]})
                print(rows[-1], flush=True)
            atomic_write_json(out_path, {"rows": rows, "checkpoint": ckpt}, indent=1)


if __name__ == "__main__":
    main(*sys.argv[1:4])
