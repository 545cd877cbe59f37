"""The marimo server that ``activead app`` starts: ``python -m curation.viz.app_server <marimo args>``.

It is marimo's own command line, plus one thing first: when ``$ACTIVEAD_APP_PREWARM`` holds a JSON
``{"dataroot", "version", "splits", "split"}``, a background thread opens that pool through
:func:`curation.viz.notebook.open_pool` while the server starts, so that the first notebook session
finds it in the process-wide cache (the sessions of ``marimo run`` are threads of this process)
instead of reading the dataset again. A failure there is left to the notebook, which reports it.
"""

from __future__ import annotations

import json
import os
import sys
import threading

PREWARM_ENV = "ACTIVEAD_APP_PREWARM"


def _prewarm(spec: dict) -> None:
    from curation.viz import notebook as nb

    try:
        t = nb.open_pool(spec.get("dataroot"), spec.get("version"), spec.get("splits"), spec.get("split"),
                         progress=False)
        print(f"activead app: pool held for the notebooks ({len(t)} clips)", file=sys.stderr, flush=True)
    except Exception as e:  # the notebook opening it says what is wrong, in its own output
        print(f"activead app: the pool was not read ahead ({type(e).__name__}: {e})", file=sys.stderr, flush=True)


def main() -> None:
    raw = os.environ.get(PREWARM_ENV)
    if raw:
        try:
            spec = json.loads(raw)
        except ValueError:
            spec = None
        if isinstance(spec, dict):
            threading.Thread(target=_prewarm, args=(spec,), name="activead-prewarm", daemon=True).start()
    from marimo._cli.cli import main as marimo_main  # what `python -m marimo` runs

    marimo_main(prog_name="marimo")


if __name__ == "__main__":
    main()
