"""A team's own planner through the `activead.planners` entry-point group, as pip installs one: a
package and its ``*.dist-info/entry_points.txt`` on the path of a real `activead` process.

The good planner trains, saves, loads, predicts, evaluates and runs a loop. Each mistake a plugin
author makes (an entry point that does not load, a missing method, ``fit`` without ``seed``, an
option it does not take, ``predict`` returning the wrong thing or too few frames or NaN, a ``save``
that fails half-way) ends in one line naming the planner, exit 2, and nothing half-written.
"""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
import textwrap

import pytest

pytestmark = pytest.mark.integration

PLUGIN = textwrap.dedent('''
    """acme-planner: constant velocity times a factor fitted on the labeled clips (JSON checkpoint)."""
    import json
    import os

    import numpy as np

    from curation.outputs import PlannerOutputs

    STEPS = np.arange(1, 7) * 0.5  # s


    def outputs(pool, clip_ids, scale, nan=False, half=False):
        fr = pool.frames[pool.frames["clip_id"].isin(list(clip_ids))]
        if half:
            fr = fr.iloc[: len(fr) // 2]
        n = len(fr)
        plan = np.zeros((n, 3, 6, 2))
        plan[..., 0] = (scale * fr["speed"].to_numpy(float))[:, None, None] * STEPS  # x forward
        if nan and n:
            plan[0, 0, 0, 0] = np.nan
        return PlannerOutputs(sample_token=fr["sample_token"].to_numpy(), ego_plan=plan,
                              agent_offsets=np.zeros(n + 1, np.int64), agent_xy=np.zeros((0, 2)),
                              agent_score=np.zeros(0), agent_class=np.zeros(0, np.int8),
                              agent_traj=np.zeros((0, 1, 6, 2)), agent_mode_prob=np.zeros((0, 1)))


    class Fitted:
        faults = {}

        def __init__(self, scale):
            self.scale = scale

        def predict(self, pool, clip_ids):
            if self.faults.get("none"):
                return None
            return outputs(pool, clip_ids, self.scale, **{k: v for k, v in self.faults.items() if k != "none"})

        def save(self, path):
            with open(path, "w") as f:
                f.write('{"scale": ')
                if os.environ.get("ACME_FAIL_SAVE"):
                    raise OSError(28, "No space left on device")
                f.write(json.dumps(self.scale) + "}")


    class Acme:
        fitted = Fitted

        def __init__(self, epochs: int = 1, device: str = "auto"):
            self.epochs = epochs

        def fit(self, pool, labeled_ids, oracle, seed):
            oracle.reveal(labeled_ids)
            return self.fitted(1.0 + 0.01 * (seed % 3))

        def load(self, path):
            with open(path) as f:
                return self.fitted(float(json.load(f)["scale"]))


    def variant(**faults):
        return type("AcmeVariant", (Acme,), {"fitted": type("FittedVariant", (Fitted,), {"faults": faults})})


    AcmeNaN, AcmeHalf, AcmeNone = variant(nan=True), variant(half=True), variant(none=True)


    class AcmeNoOptions(Acme):
        def __init__(self):
            pass


    class AcmeSeedName(Acme):
        def fit(self, pool, labeled_ids, oracle, rng_seed):
            return Fitted(1.0)


    class AcmeNoLoad:
        def fit(self, pool, labeled_ids, oracle, seed):
            return Fitted(1.0)


    class AcmeFitsItself(Acme):  # what "fit, then predict" alone suggests: fit returns the planner
        def fit(self, pool, labeled_ids, oracle, seed):
            return self


    INSTANCE = Acme()
''')

ENTRY_POINTS = {"acme": "Acme", "acme-nan": "AcmeNaN", "acme-half": "AcmeHalf", "acme-none": "AcmeNone",
                "acme-no-options": "AcmeNoOptions", "acme-seed-name": "AcmeSeedName", "acme-no-load": "AcmeNoLoad",
                "acme-fits-itself": "AcmeFitsItself", "acme-instance": "INSTANCE", "acme-missing": "Nope"}


@pytest.fixture(scope="module")
def plugin(tmp_path_factory):
    """A folder holding the package ``acme_planner`` and its dist-info, as ``pip install`` leaves them."""
    d = tmp_path_factory.mktemp("site")
    (d / "acme_planner").mkdir()
    (d / "acme_planner" / "__init__.py").write_text(PLUGIN)
    info = d / "acme_planner-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: acme-planner\nVersion: 0.1\n")
    eps = [f"{k} = acme_planner:{v}" for k, v in ENTRY_POINTS.items()] + ["acme-no-module = acme_nope:Acme"]
    (info / "entry_points.txt").write_text("[activead.planners]\n" + "\n".join(eps) + "\n")
    return str(d)


def cli(plugin, dataset, *args):
    root, version, _ = dataset
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([plugin, os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep),
           "ACTIVEAD_TORCH_THREADS": "1"}
    return subprocess.run([sys.executable, "-c", "from curation.cli import main; main()", *args,
                           "--dataroot", root, "--version", version], capture_output=True, text=True, env=env,
                          timeout=300)


def _sha(path) -> str:
    return hashlib.sha256(open(path, "rb").read()).hexdigest()


def test_a_teams_planner_trains_predicts_evaluates_and_runs_the_loop(plugin, dataset, tmp_path):
    ck, out = str(tmp_path / "acme.json"), str(tmp_path / "val.npz")
    p = cli(plugin, dataset, "train", "--planner", "acme", "--all", "--epochs", "2", "--seed", "1", "--out", ck)
    assert p.returncode == 0, p.stderr
    assert json.load(open(ck)) == {"scale": 1.01}
    p = cli(plugin, dataset, "predict", "--checkpoint", ck, "--planner", "acme", "--split", "val", "--out", out)
    assert p.returncode == 0 and "predicted " in p.stdout, p.stderr
    p = cli(plugin, dataset, "evaluate", "--outputs", out, "--split", "val", "--json")
    assert p.returncode == 0, p.stderr
    res = json.loads(p.stdout)
    assert res["frames"] > 0 and 0 < res["L2"]["avg"] < 3, res["L2"]  # about constant velocity's
    # a checkpoint in the planner's own format names the way out when --planner is left off
    p = cli(plugin, dataset, "predict", "--checkpoint", ck, "--split", "val", "--out", str(tmp_path / "x.npz"))
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1, p.stderr
    assert f"{ck}: not a readable checkpoint" in p.stderr and "give --planner NAME" in p.stderr
    run = str(tmp_path / "run")
    p = cli(plugin, dataset, "loop", "--planner", "acme", "--strategy", "activead", "--schedule", "0.34,0.67",
            "--out", run)
    assert p.returncode == 0 and "round 1: 2 labeled clips" in p.stdout, p.stderr
    for k in ("00", "01"):  # each round's checkpoint is the planner's own file, written through the boundary
        assert set(json.load(open(os.path.join(run, "rounds", k, "planner.ckpt")))) == {"scale"}
    p = cli(plugin, dataset, "curate", "--planner", "acme", "--budget", "0.67", "--rounds", "2",
            "--out", str(tmp_path / "labels.json"))
    assert p.returncode == 0 and len(json.load(open(tmp_path / "labels.json"))["selected"]) == 2, p.stderr
    # the benchmark in one process, in spawned ones (--jobs 2) and on a local Ray instance: the same rows
    import importlib.util

    import pandas as pd

    rows = []
    engines = [("--jobs", "1"), ("--jobs", "2")]
    if importlib.util.find_spec("ray") is not None:  # a real local Ray instance, its workers on the same path
        engines.append(("--engine", "ray"))
    for flag, value in engines:
        b = str(tmp_path / f"bench-{value}")
        p = cli(plugin, dataset, "bench", "--preset", "quick", "--planner", "acme", "--strategies", "random,activead",
                "--eval-split", "val", flag, value, "--out", b)
        assert p.returncode == 0, p.stderr
        df = pd.read_parquet(os.path.join(b, "results.parquet"))
        rows.append(df.sort_values(list(df.columns[:-1]), kind="stable").reset_index(drop=True))
    assert set(rows[0].strategy) >= {"random", "activead", "full"}
    for other in rows[1:]:
        pd.testing.assert_frame_equal(rows[0], other)


@pytest.mark.parametrize("name, extra, message", [
    ("acme-missing", [], "planner 'acme-missing': entry point 'acme_planner:Nope' does not load (AttributeError"),
    ("acme-no-module", [], "entry point 'acme_nope:Acme' does not load (ModuleNotFoundError"),
    ("acme-instance", [], "entry point 'acme_planner:INSTANCE' is a Acme, not a class or factory"),
    ("acme-no-load", [], "made a AcmeNoLoad without load() (docs/DESIGN.md §2)"),
    ("acme-seed-name", [], "planner 'acme-seed-name': fit() must take the keyword 'seed'"),
    ("acme-no-options", ["--epochs", "3"], "planner 'acme-no-options' takes no --epochs"),
    ("acme-fits-itself", [], "planner 'acme-fits-itself': fit() returned a AcmeFitsItself without predict() and save()"),
])
def test_a_planner_that_breaks_the_protocol_is_one_line_before_anything_is_written(plugin, dataset, tmp_path, name,
                                                                                    extra, message):
    ck = tmp_path / "ck.json"
    p = cli(plugin, dataset, "train", "--planner", name, "--all", *extra, "--out", str(ck))
    assert p.returncode == 2, p.stderr
    assert p.stderr.count("\n") == 1 and "Traceback" not in p.stderr and message in p.stderr, p.stderr
    assert sorted(os.listdir(tmp_path)) == [], os.listdir(tmp_path)


@pytest.mark.parametrize("name, message", [
    ("acme-none", "planner 'acme-none': predict() returned a NoneType, not PlannerOutputs"),
    ("acme-half", "planner 'acme-half': predict() left out key frames of"),
    ("acme-nan", "planner 'acme-nan': predict(): PlannerOutputs: key 'ego_plan': non-finite value"),
])
def test_what_a_teams_predict_returns_is_checked_and_the_previous_outputs_stay(plugin, dataset, tmp_path, name,
                                                                               message):
    ck, out = tmp_path / "ck.json", tmp_path / "val.npz"
    ck.write_text('{"scale": 1.0}')
    out.write_bytes(b"previous outputs")
    p = cli(plugin, dataset, "predict", "--checkpoint", str(ck), "--planner", name, "--split", "val",
            "--out", str(out))
    assert p.returncode == 2, p.stderr
    assert p.stderr.count("\n") == 1 and "Traceback" not in p.stderr and message in p.stderr, p.stderr
    assert out.read_bytes() == b"previous outputs" and sorted(os.listdir(tmp_path)) == ["ck.json", "val.npz"]


def test_a_save_that_fails_half_way_leaves_the_previous_checkpoint(plugin, dataset, tmp_path, monkeypatch):
    ck = tmp_path / "acme.json"
    assert cli(plugin, dataset, "train", "--planner", "acme", "--all", "--out", str(ck)).returncode == 0
    before = _sha(ck)
    monkeypatch.setenv("ACME_FAIL_SAVE", "1")
    p = cli(plugin, dataset, "train", "--planner", "acme", "--all", "--seed", "2", "--out", str(ck))
    assert p.returncode == 2 and p.stderr.count("\n") == 1, p.stderr
    assert f"{ck}: cannot write (No space left on device)" in p.stderr
    assert _sha(ck) == before and sorted(os.listdir(tmp_path)) == ["acme.json"]
