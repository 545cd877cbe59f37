"""Speed of the untrusted-pickle reader (curation.safe_pickle) against the standard unpickler.

    python bench/safe_pickle.py [--samples 2000]

Builds VAD-like results (tensors per sample) and infos (dicts of arrays per record) in memory,
pickles them (protocol 4) and times ``pickle.loads`` and ``curation.safe_pickle.loads``.
"""

from __future__ import annotations

import argparse
import pickle
import time

import numpy as np
import torch

from curation.safe_pickle import loads


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--samples", type=int, default=2000)
    n = ap.parse_args().samples
    rng = np.random.default_rng(0)
    results = [{"pts_bbox": {"boxes_3d": torch.tensor(rng.random((300, 9), dtype=np.float32)),
                             "scores_3d": torch.rand(300), "labels_3d": torch.randint(0, 10, (300,)),
                             "trajs_3d": torch.rand(300, 6, 12), "ego_fut_preds": torch.rand(3, 6, 2),
                             "map_pts_3d": torch.rand(100, 20, 2)},
                "metric_results": {f"k{i}": 0.1 for i in range(20)}} for _ in range(n)]
    infos = {"infos": [{"token": "a" * 32,
                        "cams": {c: {"data_path": "x" * 80, "sensor2lidar_rotation": np.eye(3),
                                     "cam_intrinsic": np.eye(3)} for c in range(6)},
                        "sweeps": [{"data_path": "y" * 80, "timestamp": 1, "sensor2lidar_translation": np.zeros(3)}
                                   for _ in range(10)],
                        "gt_boxes": np.zeros((40, 7)), "gt_names": np.array(["car"] * 40), "can_bus": np.zeros(18),
                        "fut_valid_flag": True, "lidar2ego_rotation": [1.0, 0, 0, 0]} for _ in range(n)]}
    for name, obj in (("results", results), ("infos", infos)):
        blob = pickle.dumps(obj, protocol=4)
        t = time.perf_counter()
        pickle.loads(blob)
        t_std = time.perf_counter() - t
        t = time.perf_counter()
        loads(blob)
        t_safe = time.perf_counter() - t
        print(f"{name}: {n} samples, {len(blob) / 1e6:.1f} MB: pickle {t_std:.2f} s, safe_pickle {t_safe:.2f} s "
              f"({t_safe / n * 1000:.2f} s per 1,000)")


if __name__ == "__main__":
    from curation.errors import run_script
    run_script(main, "bench/safe_pickle.py")
