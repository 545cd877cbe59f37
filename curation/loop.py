"""The active-learning loop (the paper's Algorithm 1) over any Planner and any strategy.

Round k trains a planner from scratch on the labeled clips (labels only through the Oracle),
evaluates it on the held-out split, and, unless the schedule ends, predicts on the unlabeled
training clips and selects the next clips. Every round is checkpointed atomically as a folder
``RUN_DIR/rounds/NN/`` (state.json with the labeled ids and the round each joined, the next
selection with its scores, the metrics, the RNG seeds; the planner checkpoint; the manifest),
so a run killed at any point resumes from its last finished round and ends with exactly the
selection and metrics of an uninterrupted run.

Rounds that strategies share (the same labeled set, planner and fit seed: e.g. the Ego-Diversity
initial set of activead and its ablations) are trained once when a ``cache_dir`` is given.
"""

from __future__ import annotations

import hashlib
import json
import math
import numbers
import os
import shutil
from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import numpy as np
import pandas as pd

import curation
from curation import strategies
from curation.errors import ActiveADError, SelectionError
from curation.io import atomic_dir, atomic_write_json, json_safe
from curation.oracle import Oracle
from curation.outputs import PlannerOutputs, load_outputs, save_outputs
from curation.planner import progress_kw
from curation.pool import Pool
from curation.pool.rules import DEFAULT_TAU_C
from curation.runlock import run_folder_lock
from curation.select.criteria import DELTA_D, EPS_A

STATE_SCHEMA = "activead.loop/v1"
#: a round cache's detection / motion metrics of an eval split (curation.metrics_perception.perception_metrics)
PERCEPTION_FILE = "perception_{split}.json"


#: the strategy registry (curation.strategies): the loop runs any strategy declared there
STRATEGIES = strategies.STRATEGIES


@dataclass(frozen=True)
class LoopConfig:
    """Everything that determines a run. schedule: cumulative budgets as fractions of the train split."""

    strategy: str
    schedule: tuple[float, ...] = (0.1, 0.2, 0.3)
    seed: int = 0
    gamma: float = 0.5
    tau_c: float = DEFAULT_TAU_C
    alpha: float = 1.0
    beta: float = 1.0
    eps_a: float = EPS_A
    delta_d: float = DELTA_D
    planner: str = "lidar-bev"
    planner_params: dict = field(default_factory=dict)
    train_split: str = "train"
    eval_split: str = "val"
    extra_eval_splits: tuple[str, ...] = ()  # also evaluated every round (e.g. ("test",)); never used to select
    # the schedule's unit (docs/DESIGN.md §11): clips, or fractions of the train split's frames, boxes or cost
    budget_unit: str = "clips"
    cost_csv: str | None = None
    cost_constant: float | None = None
    box_score: float = 0.5
    cost_fill: str = "ratio"

    def __post_init__(self):
        strategies.get(self.strategy)  # an unknown name raises SelectionError listing the known ones
        sched = tuple(float(s) for s in self.schedule)
        object.__setattr__(self, "schedule", sched)
        extra = tuple(str(x) for x in self.extra_eval_splits)
        object.__setattr__(self, "extra_eval_splits", extra)
        if self.eval_split in extra or len(set(extra)) != len(extra) or self.train_split in (self.eval_split, *extra):
            raise SelectionError(f"evaluation splits must be distinct and not the train split, got "
                                 f"{[self.eval_split, *extra]} (train {self.train_split!r})")
        if not sched or any(not 0 < s <= 1 for s in sched) or any(b <= a for a, b in zip(sched, sched[1:])):
            raise SelectionError(f"schedule must be increasing fractions in (0, 1], got {list(sched)}")
        for name in ("gamma", "tau_c", "alpha", "beta", "eps_a", "delta_d"):  # NaN passes every comparison
            v = getattr(self, name)
            if not isinstance(v, numbers.Real) or not math.isfinite(v):
                raise SelectionError(f"{name} must be a finite number, got {v}")
        if self.gamma < 0:
            raise SelectionError(f"gamma must be >= 0, got {self.gamma}")
        if self.tau_c < 0:
            raise SelectionError(f"tau_c must be >= 0, got {self.tau_c}")
        model = self.cost_model()
        if model is not None:
            from curation.cost import Budget
            Budget(1.0, model, self.cost_fill)  # checks the fill rule

    def cost_model(self):
        """The curation.cost.CostModel of a schedule in frames, boxes or cost; None for clips."""
        from curation.cost import CostModel
        model = CostModel(self.budget_unit, self.box_score, self.cost_constant, self.cost_csv)
        return None if self.budget_unit == "clips" else model

    def to_dict(self) -> dict:
        d = asdict(self)
        d["schedule"] = list(self.schedule)
        d["extra_eval_splits"] = list(self.extra_eval_splits)
        if not d["extra_eval_splits"]:  # runs from before the field existed keep their identity
            del d["extra_eval_splits"]
        if self.budget_unit == "clips":  # so do runs in clips from before cost budgets
            for k in ("budget_unit", "cost_csv", "cost_constant", "box_score", "cost_fill"):
                del d[k]
        return d

    @property
    def eval_splits(self) -> tuple[str, ...]:
        """Every evaluated split, the selection-free primary one (``eval_split``) first."""
        return (self.eval_split, *self.extra_eval_splits)


@dataclass
class RoundResult:
    round: int
    budget: int
    labeled: list[str]
    metrics: dict
    next_ids: list[str]
    scores: pd.DataFrame | None
    eval_metrics: dict = field(default_factory=dict)  # split -> evaluate() dict; metrics is the eval_split's
    realised: dict = field(default_factory=dict)  # the labeled set's realised cost: {"clips", "frames", "boxes"}


def budgets(n_train: int, schedule) -> list[int]:
    """Cumulative clip budgets: round(fraction · n_train), at least one clip more each round."""
    out = []
    for s in schedule:
        b = max(int(np.floor(s * n_train + 0.5)), (out[-1] + 1) if out else 1)
        out.append(min(b, n_train))
    return out


def fit_seed(seed: int, round_: int) -> int:
    """The seed rule ``seed·1000 + round``: the planner's fit in a round, and the selection made for
    that round (its init or query step); depends on the run seed and the round, not the strategy."""
    return int(seed) * 1000 + int(round_)


def plans_only(o: PlannerOutputs) -> PlannerOutputs:
    """The ego plans of ``o`` without its agents or embedding (all that planning metrics read)."""
    z = np.zeros
    return PlannerOutputs(sample_token=o.sample_token, ego_plan=o.ego_plan,
                          agent_offsets=z(o.n_frames + 1, np.int64), agent_xy=z((0, 2)), agent_score=z(0),
                          agent_class=z(0, np.int8), agent_traj=z((0, 1, 6, 2)), agent_mode_prob=z((0, 1)))


def _hash(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:20]


def realised_cost(train: Pool, oracle: Oracle, labeled: list[str]) -> dict:
    """What the labeled clips cost once labeled: {"clips", "frames" (key frames), "boxes" (the
    Oracle's count on them)}."""
    if not labeled:
        return {"clips": 0, "frames": 0, "boxes": 0}
    return {"clips": len(labeled), "frames": int(train.clips.loc[labeled, "n_frames"].sum()),
            "boxes": int(oracle.box_counts(labeled).sum())}


class ActiveLearningLoop:
    """Algorithm 1. ``planner`` is any curation.planner.Planner; ``sensor_inputs`` (optional) is a
    callable (pool, clip_ids) -> (F, C, H, W) rasters of every key frame, needed by VAAL and by
    ActiveFT's label-free encoder; ``on_round`` is called after each checkpoint (tests inject
    failures there)."""

    def __init__(self, pool: Pool, planner, config: LoopConfig, out_dir: str, cache_dir: str | None = None,
                 sensor_inputs: Callable | None = None, progress: bool = True,
                 on_round: Callable[[RoundResult], None] | None = None, engine=None, fit_last: bool = True):
        self.full = pool.with_tau_c(config.tau_c)
        self.train = self.full.split(config.train_split)
        self.val = self.full.split(config.eval_split)
        self.evals = {s: self.full.split(s) for s in config.eval_splits}
        self.planner, self.config, self.out_dir = planner, config, os.path.abspath(out_dir)
        self.cache_dir = cache_dir
        self.sensor_inputs = sensor_inputs
        self.progress = progress
        self.on_round = on_round
        self.engine = engine
        self.fit_last = fit_last
        self.spec = strategies.get(config.strategy)
        self.params = self.spec.make_params(gamma=config.gamma, alpha=config.alpha, beta=config.beta,
                                            eps_a=config.eps_a, delta_d=config.delta_d)
        self._sel = self._sel_inputs = None  # the last query's Selection and Inputs (for the manifest)
        self.cost_model = config.cost_model()
        # clips: cumulative clip counts; frames/boxes/cost: none (each round's is found when it is selected)
        self.budgets = budgets(len(self.train), config.schedule) if self.cost_model is None else \
            [None] * len(config.schedule)
        if self.cost_model is None and len(set(self.budgets)) < len(self.budgets):  # rounds capped by the clips left: none retrains for nothing
            k = next(i for i in range(1, len(self.budgets)) if self.budgets[i] == self.budgets[i - 1])
            raise SelectionError(f"schedule: {len(self.budgets)} rounds on {len(self.train)} {config.train_split} "
                                 f"clips, but round {k} would add no clip (budgets {self.budgets[:k + 1]}); "
                                 f"use at most {k} rounds")
        self.oracle = Oracle(self.full, free_splits=config.eval_splits)

    # ------------------------------------------------------------------ state on disk
    def _round_dir(self, k: int) -> str:
        return os.path.join(self.out_dir, "rounds", f"{k:02d}")

    def _run_identity(self) -> dict:
        return {"schema": STATE_SCHEMA, "config": self.config.to_dict(), "pool": self.full.source.to_dict(),
                "fingerprint": self.full.fingerprint, "budgets": self.budgets, "fit_last": self.fit_last}

    def _prepare(self, resume: bool) -> int:
        """Create or check RUN_DIR; return the first round still to run."""
        ident = self._run_identity()
        path = os.path.join(self.out_dir, "run.json")
        if os.path.exists(path):
            with open(path) as f:
                have = json.load(f)
            if not resume:
                raise ActiveADError(f"{self.out_dir} already holds a run; pass --resume to continue it "
                                    f"or choose another --out")
            for k in ("config", "fingerprint", "budgets", "fit_last"):
                if have.get(k) != ident[k]:
                    raise ActiveADError(f"{path}: field '{k}' differs from this run's "
                                        f"({have.get(k)!r} != {ident[k]!r}); resume with the same settings")
        else:
            os.makedirs(self.out_dir, exist_ok=True)
            atomic_write_json(path, ident, indent=1)
        done = 0
        while os.path.exists(os.path.join(self._round_dir(done), "state.json")):
            done += 1
        # a half-written round folder (killed mid-write) is discarded
        tmp_root = os.path.join(self.out_dir, "rounds")
        if os.path.isdir(tmp_root):
            for name in os.listdir(tmp_root):
                if ".tmp" in name:
                    shutil.rmtree(os.path.join(tmp_root, name), ignore_errors=True)
        return done

    def load_round(self, k: int) -> RoundResult:
        d = self._round_dir(k)
        with open(os.path.join(d, "state.json")) as f:
            st = json.load(f)
        scores = None
        if os.path.exists(os.path.join(d, "scores.parquet")):
            scores = pd.read_parquet(os.path.join(d, "scores.parquet"))
        return RoundResult(st["round"], st["budget"], [r["id"] for r in st["labeled"]], st["metrics"],
                           st["next"], scores, st.get("eval_metrics") or {self.config.eval_split: st["metrics"]},
                           st.get("realised") or {})

    # ------------------------------------------------------------------ one round
    def run(self, resume: bool = False) -> list[RoundResult]:
        """Run (or resume) every round; the run folder is locked (fcntl) meanwhile."""
        with run_folder_lock(self.out_dir):
            return self._run(resume)

    def _run(self, resume: bool) -> list[RoundResult]:
        start = self._prepare(resume)
        results = [self.load_round(k) for k in range(start)]
        joined: dict[str, int] = {}
        for r in results:
            for cid in r.labeled:
                joined.setdefault(cid, r.round)
        if start == 0:
            labeled: list[str] = []
            new = self._initial(self.budgets[0])
        else:
            labeled = list(results[-1].labeled)
            new = list(results[-1].next_ids)
        for k in range(start, len(self.budgets)):
            for cid in new:
                joined.setdefault(cid, k)
            labeled = labeled + list(new)
            if (self.cost_model is None and len(labeled) != self.budgets[k]) or len(set(labeled)) != len(labeled):
                raise ActiveADError(f"round {k}: {len(labeled)} labeled clips, expected {self.budgets[k]} distinct")
            self.oracle.reveal(labeled)
            last = k + 1 == len(self.budgets)
            if last and not self.fit_last:  # curation: the final labeled set needs no training
                fitted, evals, unl_out = None, {}, None
            else:
                # only the planning criteria and coreset read the planner's outputs on the train clips
                uses_outputs = bool({"outputs", "embedding"} & set(self.spec.needs)) or \
                    self.config.budget_unit == "boxes"  # boxes are estimated from the planner's detections
                fitted, evals, unl_out = self._train_eval(k, labeled, need_outputs=not last and uses_outputs)
            metrics = evals.get(self.config.eval_split, {})
            next_ids, scores, sel_params = [], None, {}
            if k + 1 < len(self.budgets):
                n_next = self.budgets[k + 1] - self.budgets[k] if self.cost_model is None else None
                sel = self._query(k, labeled, n_next, unl_out)
                next_ids, scores, sel_params = list(sel.ids), sel.scores, sel.params
            res = RoundResult(k, len(labeled) if self.cost_model is not None else self.budgets[k], list(labeled),
                              metrics, next_ids, scores, evals, self.realised(labeled))
            self._checkpoint(res, joined, fitted, sel_params)
            results.append(res)
            if self.on_round is not None:
                self.on_round(res)
            new = next_ids
        return results

    def cache_key(self, k: int, labeled) -> str:
        """The round cache's key: the labeled set, planner, fit seed, pool and evaluated splits."""
        ev = self.config.eval_split if not self.config.extra_eval_splits else list(self.config.eval_splits)
        return _hash({"labeled": sorted(labeled), "planner": self.config.planner,
                      "params": self.config.planner_params, "seed": fit_seed(self.config.seed, k),
                      "pool": self.full.fingerprint, "eval": ev})

    def _train_eval(self, k: int, labeled: list[str], need_outputs: bool):
        """Fit on ``labeled``, evaluate on every eval split, predict on the unlabeled train clips.
        Returns (fitted, {split: metrics}, outputs or None). Shared between strategies through the
        cache when the labeled set and fit seed match; the cache also keeps each split's plans
        (``plans_<split>.npz``, outputs without agents) so that metrics can be recomputed later, and
        their detection / motion metrics (:data:`PERCEPTION_FILE`)."""
        from curation.metrics import evaluate
        cdir = os.path.join(self.cache_dir, self.cache_key(k, labeled)) if self.cache_dir else None
        # coreset measures distances to the labeled clips too, so it needs outputs on every train clip
        every = "embedding" in self.spec.needs
        labeled_set = set(labeled)
        targets = self.train.clip_ids if every else [c for c in self.train.clip_ids if c not in labeled_set]
        out_name = "train.npz" if every else "unlabeled.npz"
        if cdir and os.path.exists(os.path.join(cdir, "metrics.json")):
            fitted = self.planner.load(os.path.join(cdir, "planner.ckpt"))
            with open(os.path.join(cdir, "metrics.json")) as f:
                stored = json.load(f)
            evals = stored["by_split"] if "by_split" in stored else {self.config.eval_split: stored}
            out = None
            if need_outputs:
                opath = os.path.join(cdir, out_name)
                if os.path.exists(opath):
                    before = _file_id(opath)
                    out = load_outputs(opath)
                    ident = before if _file_id(opath) == before else None
                else:
                    out = self._predict(fitted, self.train, targets)
                    mine = f"{opath}.{os.getpid()}.tmp"  # this process's file, then put in place
                    save_outputs(mine, out)
                    ident = _file_id(mine)
                    os.replace(mine, opath)
                self._outputs_file = (out, opath, ident)
            return fitted, evals, out
        fitted = self.planner.fit(self.train, labeled, self.oracle, seed=fit_seed(self.config.seed, k),
                                  **progress_kw(self.planner.fit, self.progress))
        evals, plans, perception = {}, {}, {}
        for name, split in self.evals.items():
            o = self._predict(fitted, split, split.clip_ids)
            labels = self.oracle.labels(split.clip_ids)
            evals[name] = evaluate(split, o, labels)
            plans[name] = plans_only(o)
            if cdir:  # the plans drop the agents: their detection and motion metrics are kept instead
                from curation.metrics_perception import perception_metrics
                perception[name] = perception_metrics(o, labels)
        out = self._predict(fitted, self.train, targets) if need_outputs else None
        if cdir:
            if os.path.isdir(cdir) and not os.path.exists(os.path.join(cdir, "metrics.json")):
                shutil.rmtree(cdir, ignore_errors=True)  # an incomplete entry (an older layout): redone
            # keyed by its inputs: a parallel benchmark task that published the same key first wins
            ident = None
            with atomic_dir(cdir, exists="keep") as tmp:
                fitted.save(os.path.join(tmp, "planner.ckpt"))
                if out is not None:
                    save_outputs(os.path.join(tmp, out_name), out)
                    ident = _file_id(os.path.join(tmp, out_name))
                for name, p in plans.items():
                    save_outputs(os.path.join(tmp, f"plans_{name}.npz"), p)
                    atomic_write_json(os.path.join(tmp, PERCEPTION_FILE.format(split=name)),
                                      json_safe(perception[name]))
                stored = evals[self.config.eval_split] if not self.config.extra_eval_splits else {"by_split": evals}
                atomic_write_json(os.path.join(tmp, "metrics.json"), stored, indent=1)
            if out is not None:  # our file is the cache's only if our entry was the one published
                opath = os.path.join(cdir, out_name)
                self._outputs_file = (out, opath, ident if _file_id(opath) == ident else None)
        return fitted, evals, out

    def _predict(self, fitted, pool: Pool, clip_ids) -> PlannerOutputs:
        if self.engine is not None:
            return self.engine.predict(fitted, pool, clip_ids)
        return fitted.predict(pool, clip_ids, **progress_kw(fitted.predict, self.progress))

    # ------------------------------------------------------------------ selection
    def _inputs(self, outputs: PlannerOutputs | None) -> strategies.Inputs:
        need = set(self.spec.needs)
        sensors = self._rasters() if "sensors" in need else None
        return strategies.Inputs(outputs=outputs, sensors=sensors,
                                 embeddings=(lambda _pool: self._label_free_embeddings()) if sensors else None)

    def _initial(self, n: int | None):
        """Round 0: the strategy's init step, seeded by the round-0 seed rule."""
        seed, inputs = fit_seed(self.config.seed, 0), self._inputs(None)
        if self.cost_model is not None:
            return list(self._select_cost("init", [], None, seed, inputs).ids)
        sel = self.spec.select("init", self.train, n, [], self.params, seed, inputs)
        return list(sel.ids)

    def _query(self, k: int, labeled: list[str], n: int | None, outputs):
        """After round k: the strategy's query step on the unlabeled train clips (seed rule, round k + 1)."""
        inputs = self._inputs(outputs)
        seed = fit_seed(self.config.seed, k + 1)
        if self.cost_model is not None:
            sel = self._select_cost("query", labeled, self.config.schedule[k + 1], seed, inputs)
        else:
            sel = self.spec.select("query", self.train, n, labeled, self.params, seed, inputs)
        self._sel, self._sel_inputs = sel, inputs
        return sel

    def _select_cost(self, step: str, labeled: list[str], fraction: float | None, seed: int, inputs):
        """A round's selection under a schedule in frames, boxes or cost: :func:`select_cost_round`."""
        return select_cost_round(self.spec, self.train, self.config, self.params, step, labeled, fraction, seed,
                                 inputs, self.oracle)

    def realised(self, labeled: list[str]) -> dict:
        return realised_cost(self.train, self.oracle, labeled)

    def _rasters(self):
        if self.sensor_inputs is None:
            raise ActiveADError(f"strategy '{self.config.strategy}' needs the planner's sensor inputs "
                                f"(planner '{self.config.planner}' provides none)")
        return self.sensor_inputs

    def _label_free_embeddings(self):
        """ActiveFT's label-free clip embeddings of the train split (computed once per run)."""
        if getattr(self, "_emb", None) is None:
            from curation.select.encoder import label_free_embeddings
            self._emb = label_free_embeddings(self.train, self._rasters(), seed=self.config.seed,
                                              cache_dir=self.cache_dir)
        return self._emb

    # ------------------------------------------------------------------ checkpoint
    def _checkpoint(self, res: RoundResult, joined: dict[str, int], fitted, sel_params: dict) -> None:
        from curation.manifest import manifest_from_selection, write_manifest
        d = self._round_dir(res.round)
        with atomic_dir(d) as tmp:
            if fitted is not None:
                fitted.save(os.path.join(tmp, "planner.ckpt"))
            if res.scores is not None:
                res.scores.to_parquet(os.path.join(tmp, "scores.parquet"))
            state = {
                "schema": STATE_SCHEMA, "round": res.round, "budget": res.budget,
                "labeled": [{"id": c, "round": joined[c]} for c in res.labeled], "next": res.next_ids,
                "selection_params": sel_params, "metrics": res.metrics, "eval_metrics": res.eval_metrics,
                "rng": {"fit_seed": fit_seed(self.config.seed, res.round),
                        "selection_seed": fit_seed(self.config.seed, res.round + 1)},
                "oracle_cost": self.oracle.cost, "realised": res.realised, "tool_version": curation.__version__,
            }
            if res.next_ids:  # the next selection, with the inputs it read kept beside it (for verify)
                write_manifest(os.path.join(tmp, "manifest.json"),
                               manifest_from_selection(self.train, self._sel, labeled=res.labeled,
                                                       round=res.round + 1,
                                                       budget=self.budgets[res.round + 1],
                                                       base_dir=tmp, **self._keep_inputs(tmp)))
            atomic_write_json(os.path.join(tmp, "state.json"), state, indent=1)


    def _keep_inputs(self, tmp: str) -> dict:
        """Write the last query's outputs (``outputs.npz``) and label-free embeddings (``embeddings.npy``)
        into the round folder (the outputs as a hard link to the round cache's file when they came from
        it: cache and runs then hold them once); returns manifest_from_selection's path arguments."""
        got, inputs = {}, self._sel_inputs
        if inputs is None:
            return got
        if inputs.outputs is not None:
            got["outputs_path"] = os.path.join(tmp, "outputs.npz")
            if not _link_same_file(getattr(self, "_outputs_file", None), inputs.outputs, got["outputs_path"]):
                save_outputs(got["outputs_path"], inputs.outputs)
        if inputs.embeddings is not None:
            got["embeddings_path"] = os.path.join(tmp, "embeddings.npy")
            np.save(got["embeddings_path"], inputs.embeddings(self.train), allow_pickle=False)
        return got


def _file_id(path: str) -> tuple[int, int, int, int] | None:
    """(device, inode, size, mtime ns) of ``path``, None if it is gone. Files are replaced, never
    written in place, so this names one content (size and mtime guard against a reused inode)."""
    try:
        st = os.stat(path)
    except OSError:
        return None
    return st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns


def _link_same_file(record, outputs, dst: str) -> bool:
    """Hard-link ``dst`` to the round cache's outputs file when ``record`` = (outputs, path, file id)
    says that file holds these very ``outputs`` and the path still names it (a parallel process may
    have published its own entry first). False where no link was made (no cache, another file
    system, another file): the caller writes a copy."""
    if record is None or record[0] is not outputs or record[2] is None:
        return False
    try:
        os.link(record[1], dst)
    except OSError:
        return False
    if _file_id(dst) == record[2]:
        return True
    os.unlink(dst)
    return False


def select_cost_round(spec, train: Pool, config: LoopConfig, params, step: str, labeled: list[str],
                      fraction: float | None, seed: int, inputs, oracle=None):
    """A round's selection under a schedule in frames, boxes or cost (docs/DESIGN.md §11).

    The round's budget is its fraction of the train split's total cost less what the labeled clips
    cost, and at least the cheapest candidate (one clip more each round). Frames and a constant or
    CSV cost are known for every clip. Boxes: the labeled clips' realised boxes (``oracle``'s count)
    plus the planner's estimate for the others; round 0 (``step`` init, ``fraction`` None: the
    schedule's first), before any planner, is budgeted in key frames."""
    from curation.cost import Budget, CostModel, select_within_budget
    from curation.select.selection import Selection, candidate_ids

    model = config.cost_model()
    if step == "init" and model.unit == "boxes":
        model = CostModel("frames")
    cands = candidate_ids(train, labeled)
    if not cands:  # everything is labeled (free clips, cost 0, can take all): nothing more to select
        return Selection(ids=[], strategy=spec.name, params={"n": 0, "seed": int(seed)})
    est = model.estimate(train, cands, inputs.outputs)
    if not labeled:
        spent = 0.0
    elif model.unit == "boxes":
        spent = float(oracle.box_counts(labeled).sum())
    else:
        spent = float(model.estimate(train, labeled).sum())
    frac = config.schedule[0] if fraction is None else fraction
    amount = max(frac * (spent + float(est.sum())) - spent, float(est.min()))
    if model.integral:
        amount = float(math.floor(amount + 0.5)) or 1.0
    inputs.allow_fewer = True  # a schedule that ends at 1.0 takes whatever is left
    return select_within_budget(spec, step, train, Budget(amount, model, config.cost_fill), labeled, params, seed,
                                inputs)


def run_loop(pool: Pool, planner, config: LoopConfig, out_dir: str, resume: bool = False, **kw) -> list[RoundResult]:
    """Run (or resume) a loop; see :class:`ActiveLearningLoop`."""
    return ActiveLearningLoop(pool, planner, config, out_dir, **kw).run(resume=resume)


# ---------------------------------------------------------------------------- curation
def curate(pool: Pool, planner, config: LoopConfig, run_dir: str, manifest_path: str, resume: bool = False,
           note: str | None = None, summary_path: str | None = None, summary_extra: dict | None = None,
           **kw) -> tuple[list[RoundResult], dict]:
    """The data lead's job: the whole schedule, ending in the manifest of every clip to label.

    The last budget is selected but not trained on; ``note`` (why this strategy) goes into the
    manifest's params. Returns (rounds, summary) where the summary
    has the subset and category mix of the chosen clips against the pool and, per round, the
    criteria of the picks against the candidates, updated with ``summary_extra``; written to
    ``summary_path`` (JSON) in one unit with the manifest and its CSV twin, when given.
    """
    from curation.manifest import manifest_from_selection, write_manifest
    from curation.select import Selection
    loop = ActiveLearningLoop(pool, planner, config, run_dir, fit_last=False, **kw)
    rounds = loop.run(resume=resume)
    chosen = rounds[-1].labeled
    parts = [r.scores.loc[[c for c in r.next_ids if c in r.scores.index]] for r in rounds if r.scores is not None]
    scores = pd.concat(parts) if parts else None
    if scores is not None:
        scores = scores.reindex(chosen)
    params = config.to_dict() if note is None else {**config.to_dict(), "note": note}
    sel = Selection(ids=chosen, strategy=f"loop:{config.strategy}", params=params)
    manifest = manifest_from_selection(loop.train, sel, labeled=(), round=len(rounds) - 1, budget=len(chosen))
    if scores is not None:  # the criteria of the clips picked by them (the initial set has none)
        from curation.manifest import SCORE_KEYS
        for rec in manifest.selected:
            row = scores.loc[rec["id"]]
            if pd.notna(row["score"]):
                rec["scores"] = {k: (int(row[k]) if k == "rank" else float(row[k])) for k in SCORE_KEYS}
    # the round manifests it is made of (each with its inputs), so that `manifest verify` re-checks it
    from dataclasses import replace

    from curation.manifest import file_record
    base = os.path.dirname(os.path.abspath(manifest_path))
    manifest = replace(manifest, parts=[file_record(os.path.join(loop._round_dir(r.round), "manifest.json"), base)
                                        for r in rounds if r.next_ids])
    summary = {**summarise(loop.train, rounds), **(summary_extra or {})}
    from curation.io import json_bytes
    also = [] if summary_path is None else [(summary_path, json_bytes(summary, indent=1, where=summary_path))]
    write_manifest(manifest_path, manifest, also=also)
    return rounds, summary


def summarise(train: Pool, rounds: list[RoundResult]) -> dict:
    """What was chosen and why: mixes against the pool, and the criteria of each round's picks."""
    chosen = rounds[-1].labeled
    c = train.clips

    def mix(col):
        pool_share = c[col].value_counts(normalize=True)
        pick_share = c.loc[chosen, col].value_counts(normalize=True)
        keys = sorted(set(pool_share.index) | set(pick_share.index))
        return {k: {"pool": round(float(pool_share.get(k, 0.0)), 4), "chosen": round(float(pick_share.get(k, 0.0)), 4),
                    "count": int((c.loc[chosen, col] == k).sum())} for k in keys}

    per_round = []
    for r in rounds:
        entry = {"round": r.round, "labeled": len(r.labeled), "picked_next": len(r.next_ids)}
        if r.metrics:
            entry["val_L2_avg"] = r.metrics["L2"]["avg"]
            entry["val_collision_avg"] = r.metrics["collision"]["avg"]
        if r.scores is not None and r.next_ids:
            s = r.scores
            picked = s.loc[[i for i in r.next_ids if i in s.index]]
            entry["criteria"] = {k: {"picked_mean": float(picked[k].mean()), "candidates_mean": float(s[k].mean())}
                                 for k in ("DE", "SC", "AU", "score") if k in s.columns}
        per_round.append(entry)
    return {"chosen": len(chosen), "pool": len(c), "subset": mix("subset"), "category": mix("category"),
            "rounds": per_round}
