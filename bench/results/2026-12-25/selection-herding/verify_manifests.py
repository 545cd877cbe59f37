"""curation.manifest.verify_manifest (what `activead manifest verify` runs) on every query manifest
of the herding runs, in one process so that the pool and plus-reducible's reference are read once."""
import glob
import sys

from curation.api import open_pool
from curation.manifest import read_manifest, verify_manifest

train = open_pool(progress=False).split("train")
ok = n = 0
for folder in sys.argv[1:]:
    for path in sorted(glob.glob(folder + "/runs/plus-*herding/seed*/rounds/*/manifest.json")):
        good, msg = verify_manifest(read_manifest(path), train, path)
        n += 1
        ok += good
        print(("OK  " if good else "BAD ") + path.removeprefix(folder) + ": " + msg)
print(f"{ok} of {n} manifests verified")
