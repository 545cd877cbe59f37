"""Plan heads on the annotations' boxes and velocities, the velocities with Gaussian noise.

    python bench/results/2026-12-22/velocity-tracking/noise.py OUT.json

bench/headroom.py's ``gt-boxes+velocity`` head (every train clip, 3,000 steps) with N(0, sigma²)
m/s added to each axis of every agent's velocity, in train and val alike (sigma 0, 0.5, 1, 1.5;
one draw per seed); sigma None is ``gt-boxes`` (no velocities). Seeds 0 and 1, val, VAD's metric.
"""
import os
import sys

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), "../../../.."))
sys.path[:0] = [ROOT, os.path.join(ROOT, "bench")]

import headroom as H  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from curation.api import open_pool  # noqa: E402
from curation.metrics import evaluate  # noqa: E402
from curation.oracle import Oracle  # noqa: E402
from curation.pool.writer import atomic_write_json  # noqa: E402
from model.common import outputs_for_rows, set_threads  # noqa: E402


def noisy(d: dict, sigma: float, seed: int) -> np.ndarray:
    A = d["A"].copy()
    r = np.random.default_rng(seed)
    A[..., H.VELOCITY] += (r.normal(0, sigma, A[..., H.VELOCITY].shape) / 10.0).astype(np.float32) * d["M"][..., None]
    return A


def main(out_path: str) -> None:
    set_threads()
    pool = open_pool()
    oracle = Oracle(pool)
    tr = H.split_data(pool, oracle, "train", 16)
    va = H.split_data(pool, oracle, "val", 16)
    rows = []
    for seed in (0, 1):
        for sigma in (0.0, 0.5, 1.0, 1.5, None):
            model = "gt-boxes" if sigma is None else "gt-boxes+velocity"
            trd, vad = dict(tr), dict(va)
            if sigma:
                trd["A"], vad["A"] = noisy(tr, sigma, 100 + seed), noisy(va, sigma, 200 + seed)
            net = H.train(pool, trd, model, seed, 3000)
            with torch.no_grad():
                plan = net(*(torch.from_numpy(vad[k]) for k in ("ego", "A", "M"))).numpy().astype(np.float64)
            r = evaluate(pool, outputs_for_rows(pool, vad["rows"], plan), va["labels"], metric="vad")
            rows.append({"seed": seed, "sigma": sigma, "eval_split": "val", "L2_avg": r["L2"]["avg"],
                         "col_avg": r["collision"]["avg"]})
            print(rows[-1], flush=True)
            atomic_write_json(out_path, {"rows": rows}, indent=1)


if __name__ == "__main__":
    main(sys.argv[1])
