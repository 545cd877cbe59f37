"""First-run experience of the main job: `activead app --check` from an empty cache, then again.

Builds the default pool (SUMO), its BEV cache and the first planner round under a fresh
ACTIVEAD_HOME, starts the marimo app, checks it answers and stops; then repeats with everything
cached. Prints both wall times (targets: < 10 min, < 30 s on this 2-core machine).

    python bench/first_run.py [--home /tmp/activead-first-run] [--keep]
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import time


def run(home: str) -> float:
    env = {**os.environ, "ACTIVEAD_HOME": home}
    t = time.perf_counter()
    subprocess.run([sys.executable, "-c", "from curation.cli import main; main()", "app", "--check"],
                   env=env, check=True)
    return time.perf_counter() - t


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--home", default="/tmp/activead-first-run")
    ap.add_argument("--keep", action="store_true", help="keep the cache folder afterwards")
    a = ap.parse_args()
    shutil.rmtree(a.home, ignore_errors=True)
    first = run(a.home)
    again = run(a.home)
    print(f"first run (empty cache): {first:.1f} s (target < 600 s); again: {again:.1f} s (target < 30 s)")
    if not a.keep:
        shutil.rmtree(a.home, ignore_errors=True)


if __name__ == "__main__":
    from curation.errors import run_script
    run_script(main, "bench/first_run.py")
