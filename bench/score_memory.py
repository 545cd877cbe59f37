"""Peak memory of `activead score` on outputs with many agents: loading alone, scoring with the
bounded SC/AU passes (criteria.AGENT_CHUNK agents at a time) and scoring in one piece.

    python bench/score_memory.py --dataroot D --version V [--agents 4000000] [--modes 1]

Writes a float16 outputs file (every frame of the pool, agents spread evenly, all confident) to a
temporary folder, runs each variant in its own process and prints its peak RSS (ru_maxrss).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

LOAD = "from curation.outputs import load_outputs; load_outputs({path!r})"
SCORE = ("import functools; from curation.pool import load_pool; from curation.outputs import load_outputs; "
         "import curation.select.criteria as C; {patch}"
         "p = load_pool({root!r}, {version!r}, progress=False); "
         "C.clip_scores(p, load_outputs({path!r}), p.clip_ids)")
ONE_PIECE = "C.frame_kernels = functools.partial(C.frame_kernels, max_agents=10**15); "


def write_outputs(path: str, root: str, version: str, n_agents: int, k: int) -> None:
    from curation.pool import load_pool

    pool = load_pool(root, version, progress=False)
    tok = pool.frames["sample_token"].to_numpy(str)
    f = len(tok)
    rng = np.random.default_rng(0)
    cnt = np.full(f, n_agents // f)
    cnt[: n_agents - cnt.sum()] += 1
    prob = np.zeros((n_agents, k), np.float16)
    prob[:, 0] = 1
    np.savez(path, schema=np.array("activead.outputs/v1"), sample_token=tok,
             ego_plan=np.zeros((f, 3, 6, 2), np.float16),
             agent_offsets=np.concatenate([[0], np.cumsum(cnt)]).astype(np.int64),
             agent_xy=rng.integers(0, 4, (n_agents, 2)).astype(np.float16), agent_score=np.ones(n_agents, np.float16),
             agent_class=np.zeros(n_agents, np.int8),
             agent_traj=rng.integers(0, 4, (n_agents, k, 6, 2)).astype(np.float16), agent_mode_prob=prob)


def peak_rss_mb(code: str) -> float:
    """Peak RSS (MB) of a fresh Python process running ``code``."""
    script = (f"import resource, sys; sys.path.insert(0, {ROOT!r}); exec({code!r}); "
              "print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)")
    r = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True)
    return int(r.stdout.split()[-1]) / 1024


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dataroot", required=True)
    ap.add_argument("--version", required=True)
    ap.add_argument("--agents", type=int, default=4_000_000)
    ap.add_argument("--modes", type=int, default=1)
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        path = os.path.join(d, "outputs.npz")
        write_outputs(path, a.dataroot, a.version, a.agents, a.modes)
        size = os.path.getsize(path) / 2**20
        print(f"outputs: {a.agents} agents x {a.modes} modes, float16, {size:.0f} MB on disk")
        for name, code in (("load only", LOAD.format(path=path)),
                           ("score, bounded passes", SCORE.format(patch="", root=a.dataroot, version=a.version,
                                                                 path=path)),
                           ("score, one piece", SCORE.format(patch=ONE_PIECE, root=a.dataroot, version=a.version,
                                                            path=path))):
            print(f"{name:<24} peak RSS {peak_rss_mb(code):8.0f} MB")


if __name__ == "__main__":
    from curation.errors import run_script
    run_script(main, "bench/score_memory.py")
