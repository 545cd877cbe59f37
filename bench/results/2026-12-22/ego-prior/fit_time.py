"""The time the ego prior adds to a training: model.reference.fit_ego_net (300 epochs, batch 1024,
one torch thread) on the ego states of the first 10 % and of all 700 train clips' frames; median
of three fits each.

    python fit_time.py      # prints: budget, frames, median seconds
"""

import os
import sys
import time

sys.path.insert(0, os.path.abspath(os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "..", "..")))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from curation.pool import load_pool  # noqa: E402
from model.common import ego_state, set_threads  # noqa: E402
from model.reference import EgoMLPConfig, fit_ego_net  # noqa: E402


def main():
    set_threads()
    train = load_pool(None, None).split("train")
    for frac in (0.1, 1.0):
        rows = train.frame_rows(list(train.clip_ids[: int(len(train) * frac)]))
        args = (torch.from_numpy(ego_state(train, rows)), torch.from_numpy(train.ego_fut[rows].astype(np.float32)),
                torch.from_numpy(train.ego_fut_mask[rows].astype(np.float32)),
                torch.from_numpy(train.command_index[rows].astype(np.int64)))
        times = []
        for _ in range(3):
            t0 = time.perf_counter()
            fit_ego_net(*args, EgoMLPConfig(device="cpu"), 0)
            times.append(time.perf_counter() - t0)
        print(frac, len(rows), "frames, median", round(sorted(times)[1], 1), "s")


if __name__ == "__main__":
    main()
