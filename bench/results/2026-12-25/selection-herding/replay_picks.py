"""Re-run each recorded query of the herding runs with this checkout's code and compare the picks
(ids, in order) with the run's manifest. argv: benchmark folders."""
import glob
import json
import sys

from curation.api import open_pool
from curation.outputs import load_outputs
from curation.select.plus import activead_plus_selection

train = open_pool(progress=False).split("train")
n = same = 0
for folder in sys.argv[1:]:
    for man in sorted(glob.glob(folder + "/runs/plus-*herding/seed*/rounds/*/manifest.json")):
        d = json.load(open(man))
        if d["step"] != "query":
            continue
        p = dict(d["params"])
        kw = {k: p[k] for k in ("alpha", "beta", "eps_a", "delta_d", "gamma", "quotas", "normalise", "bins",
                                 "pick", "de", "seed")}
        out = load_outputs(man.rsplit("/", 1)[0] + "/" + d["outputs"]["path"])
        sel = activead_plus_selection(train, out, p["n"], labeled=d["labeled"], use=tuple(p["use"]), **kw)
        want = [s["id"] for s in d["selected"]]
        n += 1
        same += sel.ids == want
        if sel.ids != want:
            print("DIFFERENT", man, len(set(sel.ids) ^ set(want)))
print(f"{same} of {n} recorded queries pick the same clips in the same order")
