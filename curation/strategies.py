"""The strategy registry (docs/DESIGN.md §9): every selection strategy declared once.

A :class:`Strategy` has a canonical ``name``, ``aliases``, what it ``needs`` (a subset of
:data:`NEEDS`: ``outputs`` = the planner's outputs on the candidate clips, ``embedding`` = the
planner's per-frame embeddings on every clip of the pool, ``sensors`` = raw sensor rasters), a frozen
``Params`` dataclass (``get_params()``), and ``init`` (round 0, nothing labeled) and ``query`` (the
later rounds) functions::

    init(pool, n, params, seed, inputs) -> Selection
    query(pool, labeled, n, params, seed, inputs) -> Selection

``inputs`` is an :class:`Inputs` (outputs, sensors, label-free embeddings, engine, allow_fewer). The
loop, ``activead select``, ``activead strategies``, the notebooks, ``manifest verify`` and the
benchmark presets all read :data:`STRATEGIES`; adding a strategy is one :func:`register` call (see
the bottom of this file and docs/DESIGN.md §9).
"""

from __future__ import annotations

import dataclasses
import inspect
import math
from collections.abc import Callable
from dataclasses import dataclass, field

from curation.errors import MissingInputError, SelectionError
from curation.select.criteria import CRITERIA, DELTA_D, EPS_A
from curation.select.plus import DE_KINDS, NORMALISE, PICKS, QUOTAS, activead_plus_selection

NEEDS = ("outputs", "embedding", "sensors")
SEED_MAX = 2**32 - 1  # a run's or a selection's seed lies in [0, SEED_MAX] (numpy's legacy range; torch takes it too)


@dataclass(frozen=True)
class Params:
    """Base of every strategy's parameters: frozen, JSON-able fields only."""

    def get_params(self) -> dict:
        """{field: value} with tuples as lists (what a manifest records)."""
        return {f.name: (list(v) if isinstance(v := getattr(self, f.name), tuple) else v)
                for f in dataclasses.fields(self)}

    @classmethod
    def from_dict(cls, d: dict, where: str = "params"):
        """The Params of the known keys of ``d`` (other keys ignored), each coerced to its field's
        type; a bad value raises :class:`SelectionError` naming ``where.key``."""
        kw = {}
        for f in dataclasses.fields(cls):
            if f.name not in d or d[f.name] is None:
                continue
            kw[f.name] = _coerce(f, d[f.name], f"{where}.{f.name}")
        return cls(**kw)

    def __post_init__(self):
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, float) and not math.isfinite(v):
                raise SelectionError(f"{_flag(f.name)} must be finite, got {v}")
            lo = f.metadata.get("min")
            if lo is not None and isinstance(v, int | float) and v < lo:
                raise SelectionError(f"{_flag(f.name)} must be >= {lo:g}, got {v}")
            if isinstance(v, list):
                object.__setattr__(self, f.name, v := tuple(v))
            choices = f.metadata.get("choices")
            if choices is not None and isinstance(v, str):
                if v not in choices:
                    raise SelectionError(f"{_flag(f.name)} must be one of {', '.join(choices)}, got {v!r}")
            elif choices is not None:
                bad = [x for x in v if x not in choices]
                if bad or not v:
                    raise SelectionError(f"{_flag(f.name)} takes a non-empty subset of "
                                         f"{','.join(choices)}, got {','.join(map(str, v))}")


def _flag(name: str) -> str:
    """A parameter as the CLI spells it (``eps_a`` -> ``--eps-a``)."""
    return "--" + name.replace("_", "-")


def _coerce(f: dataclasses.Field, v, where: str):
    t = f.type  # a string under `from __future__ import annotations`, a type from make_dataclass
    try:
        if t in ("float", float):
            if isinstance(v, bool):
                raise TypeError
            return float(v)
        if t in ("bool", bool):
            if isinstance(v, str) and v.lower() in ("true", "1", "yes", "false", "0", "no"):
                return v.lower() in ("true", "1", "yes")
            if not isinstance(v, bool):
                raise TypeError
            return v
        if t in ("str", str):
            if not isinstance(v, str):
                raise TypeError
            return v
        if t in ("int", int):
            if isinstance(v, bool) or (isinstance(v, float) and not v.is_integer()):
                raise TypeError
            return int(v)
        if str(t).startswith("tuple"):
            if isinstance(v, str):
                v = [p.strip() for p in v.split(",") if p.strip()]
            return tuple(str(x) for x in v)
        return v
    except (TypeError, ValueError):
        raise SelectionError(f"{where}: expected {t}, got {v!r}") from None


def param(default, help: str, **meta):
    """A Params field with its CLI help, optional ``min``/``choices`` checks, and ``init=True`` for a
    parameter of the init step only (not offered by ``activead select``, which runs the query step)."""
    return field(default=default, metadata={"help": help, **meta})


@dataclass
class Inputs:
    """What a front end hands a strategy besides the pool: planner ``outputs`` (PlannerOutputs),
    ``sensors`` (callable (pool, clip_ids) -> (F, C, H, W) rasters), ``embeddings`` (callable pool ->
    (n_clips, D) label-free clip embeddings in pool order), a scoring ``engine``, ``allow_fewer``."""

    outputs: object | None = None
    sensors: Callable | None = None
    embeddings: Callable | None = None
    engine: object | None = None
    allow_fewer: bool = False


@dataclass(frozen=True)
class Strategy:
    """One declared strategy; see the module docstring."""

    name: str
    params: type[Params]
    query: Callable
    init: Callable | None = None
    needs: tuple[str, ...] = ()
    aliases: tuple[str, ...] = ()
    help: str = ""

    def __post_init__(self):
        bad = [n for n in self.needs if n not in NEEDS]
        if bad:
            raise ValueError(f"strategy {self.name}: unknown needs {bad} (allowed {NEEDS})")

    def make_params(self, **values) -> Params:
        """Params from keyword values; keys that are not fields are ignored (e.g. a loop config)."""
        return self.params.from_dict(values)

    def select(self, step: str, pool, n: int, labeled=(), params: Params | None = None, seed: int = 0,
               inputs: Inputs | None = None):
        """Run ``step`` ("init" or "query"); the Selection carries this strategy's name."""
        params = params if params is not None else self.params()
        inputs = inputs or Inputs()
        if step == "init":
            fn = self.init or self.query
            sel = fn(pool, n, params, seed, inputs) if self.init else fn(pool, list(labeled), n, params, seed, inputs)
        elif step == "query":
            sel = self.query(pool, list(labeled), n, params, seed, inputs)
        else:
            raise SelectionError(f"unknown step '{step}' (init or query)")
        return dataclasses.replace(sel, strategy=self.name)

    @property
    def runs_on_engine(self) -> bool:
        """Whether the query step can score through a scoring engine (``Inputs.engine``, e.g. Ray)."""
        return self.query is _activead

    def describe(self) -> dict:
        """``{"name", "aliases", "needs", "params"}`` with params as {field: default}."""
        return {"name": self.name, "aliases": list(self.aliases), "needs": list(self.needs),
                "params": self.params().get_params()}


#: canonical name -> Strategy, in declaration order
STRATEGIES: dict[str, Strategy] = {}
_ALIASES: dict[str, str] = {}


def register(strategy: Strategy) -> Strategy:
    """Add a strategy; its name and aliases must be new."""
    for key in (strategy.name, *strategy.aliases):
        if key in _ALIASES:
            raise ValueError(f"strategy name '{key}' is already taken by '{_ALIASES[key]}'")
    STRATEGIES[strategy.name] = strategy
    for key in (strategy.name, *strategy.aliases):
        _ALIASES[key] = strategy.name
    return strategy


def names(with_aliases: bool = False) -> list[str]:
    """Canonical names in declaration order (and their aliases after them if asked)."""
    return list(_ALIASES) if with_aliases else list(STRATEGIES)


def get(name: str) -> Strategy:
    """The strategy called ``name`` or one of its aliases; else :class:`SelectionError`."""
    if name not in _ALIASES:
        raise SelectionError(f"unknown strategy '{name}' (one of {', '.join(STRATEGIES)})")
    return STRATEGIES[_ALIASES[name]]


def catalogue() -> dict:
    """What ``activead strategies --json`` prints."""
    return {"strategies": [s.describe() for s in STRATEGIES.values()]}


# ---------------------------------------------------------------------------- adapters
def _need(inputs: Inputs, what: str, strategy: str):
    v = getattr(inputs, what)
    if v is None:
        raise MissingInputError(f"strategy '{strategy}' needs {what} (none given)", what=what)
    return v


def outputs_query(fn: Callable, name: str, source: str = "outputs", skip: tuple[str, ...] = (),
                  rename: dict | None = None) -> Callable:
    """A ``query`` over ``fn(pool, outputs, n, labeled=..., [seed=...], allow_fewer=..., **params)``:
    the shape of every selection function that reads planner outputs (activead-plus included).

    Every Params field that ``fn`` accepts is passed, except those in ``skip`` and those marked
    ``init=True`` (the initial set's ``gamma``); ``rename`` maps a field to ``fn``'s keyword (``{"quota_gamma": "gamma"}``)."""
    accepts = set(inspect.signature(fn).parameters)
    rename = dict(rename or {})

    def query(pool, labeled, n, params, seed, inputs):
        init_only = {f.name for f in dataclasses.fields(params) if f.metadata.get("init")}
        kw = {rename.get(k, k): (tuple(v) if isinstance(v, list) else v)
              for k, v in params.get_params().items() if k not in skip and k not in init_only}
        kw = {k: v for k, v in kw.items() if k in accepts}
        if "seed" in accepts:
            kw["seed"] = seed
        sel = fn(pool, _need(inputs, source, name), n, labeled=labeled, allow_fewer=inputs.allow_fewer, **kw)
        for fname, key in rename.items():  # also under the Params field's name, so verify re-runs with it
            if key in sel.params:              # (the function's own key stays: older manifests hold it)
                sel.params[fname] = sel.params[key]
        return sel

    return query


# ---------------------------------------------------------------------------- the strategies
@dataclass(frozen=True)
class NoParams(Params):
    pass


@dataclass(frozen=True)
class EgoDiversityParams(Params):
    gamma: float = param(0.5, "Ego-Diversity exponent γ (1 proportional, 0 uniform).", min=0.0)


@dataclass(frozen=True)
class VAALParams(Params):
    epochs: int = param(15, "VAE + discriminator training epochs.", min=1)


@dataclass(frozen=True)
class ActiveFTParams(Params):
    temperature: float = param(0.07, "Softmax temperature τ of the centroid similarity.", min=0.0)
    lr: float = param(1e-3, "Adam learning rate of the centroids.", min=0.0)
    max_iter: int = param(300, "Adam iterations on the centroids.", min=1)
    batch_size: int = param(100_000, "Embeddings per optimisation batch.", min=1)


@dataclass(frozen=True)
class ActiveADParams(Params):
    gamma: float = param(0.5, "γ of the Ego-Diversity initial set.", min=0.0, init=True)
    alpha: float = param(1.0, "Weight α of the soft-collision criterion.")
    beta: float = param(1.0, "Weight β of the agent-uncertainty criterion.")
    eps_a: float = param(EPS_A, "Agent score threshold εa.")
    delta_d: float = param(DELTA_D, "Distance offset δd (m) of agent uncertainty.")
    use: tuple[str, ...] = param(CRITERIA, "Criteria of the score, e.g. DE or DE,SC.", choices=CRITERIA)


def variant(base: type[Params], **defaults) -> type[Params]:
    """``base`` with other defaults (an ablation row: same method, other settings); each default keeps
    its field's help and checks."""
    fields = {f.name: f for f in dataclasses.fields(base)}
    spec = [(k, fields[k].type, param(v, fields[k].metadata.get("help", ""),
                                      **{m: x for m, x in fields[k].metadata.items() if m != "help"}))
            for k, v in defaults.items()]
    name = base.__name__ + "_" + "_".join(f"{k}_{v}" for k, v in defaults.items()).replace(",", "_")
    return dataclasses.make_dataclass("".join(c if c.isalnum() else "_" for c in name), spec, bases=(base,),
                                      frozen=True)


def _random(pool, labeled, n, params, seed, inputs):
    from curation.select import random_selection
    return random_selection(pool, n, labeled, seed, inputs.allow_fewer)


def _random_init(pool, n, params, seed, inputs):
    return _random(pool, [], n, params, seed, inputs)


def _ego_diversity(pool, labeled, n, params, seed, inputs):
    from curation.select import ego_diversity
    return ego_diversity(pool, n, params.gamma, labeled, seed, inputs.allow_fewer)


def _ego_diversity_init(pool, n, params, seed, inputs):
    return _ego_diversity(pool, [], n, params, seed, inputs)


def _coreset(pool, labeled, n, params, seed, inputs):
    from curation.select import coreset_selection
    return coreset_selection(pool, _need(inputs, "outputs", "coreset"), n, labeled, seed, inputs.allow_fewer)


def _vaal(pool, labeled, n, params, seed, inputs):
    from curation.select.vaal import vaal_selection
    return vaal_selection(pool, _need(inputs, "sensors", "vaal"), n, labeled, seed, params.epochs,
                          inputs.allow_fewer)


def _activeft(pool, labeled, n, params, seed, inputs):
    """On the planner outputs' embedding when given, else on the label-free encoder's embeddings."""
    from curation.select import activeft_selection
    if inputs.outputs is not None:
        source = inputs.outputs
    elif inputs.embeddings is not None:
        source = inputs.embeddings(pool)
    else:
        raise MissingInputError("strategy 'activeft' needs embeddings: planner outputs with an `embedding` key, "
                                "or sensor inputs for its label-free encoder", what="embeddings")
    return activeft_selection(pool, source, n, labeled, seed, params.temperature, params.lr, params.max_iter,
                              params.batch_size, inputs.allow_fewer)


def _activeft_init(pool, n, params, seed, inputs):
    return _activeft(pool, [], n, params, seed, inputs)


def _activead(pool, labeled, n, params, seed, inputs):
    """The planning criteria; through ``inputs.engine`` when one is given (Ray)."""
    from curation.select import activead_selection
    outputs = _need(inputs, "outputs", "activead")
    args = dict(alpha=params.alpha, beta=params.beta, eps_a=params.eps_a, delta_d=params.delta_d,
                allow_fewer=inputs.allow_fewer, use=tuple(params.use))
    if inputs.engine is not None and hasattr(inputs.engine, "activead_selection"):
        return inputs.engine.activead_selection(pool, outputs, n, labeled, **args)
    return activead_selection(pool, outputs, n, labeled, **args)


register(Strategy("random", NoParams, _random, _random_init, help="n unlabeled clips uniformly at random."))
register(Strategy("ego-diversity", EgoDiversityParams, _ego_diversity, _ego_diversity_init,
                  aliases=("diversity", "ego_diversity", "ed"),
                  help="Ego-Diversity: the budget over subset × category by γ, speed-spread picks."))
register(Strategy("coreset", NoParams, _coreset, _random_init, needs=("embedding",),
                  help="Random start, then k-center greedy over the planner's clip embeddings."))
register(Strategy("vaal", VAALParams, _vaal, _random_init, needs=("sensors",),
                  help="Random start, then the lowest VAAL discriminator scores on the sensor input."))
register(Strategy("activeft", ActiveFTParams, _activeft, _activeft_init, needs=("sensors",),
                  help="ActiveFT: parametric centroids on label-free (or given) clip embeddings."))
register(Strategy("activead", ActiveADParams, _activead, _ego_diversity_init, needs=("outputs",),
                  help="ActiveAD: Ego-Diversity start, then the top n by L = DE + α·SC + β·AU."))
register(Strategy("ed+de", variant(ActiveADParams, use=("DE",)), _activead, _ego_diversity_init, needs=("outputs",),
                  help="Ablation: Ego-Diversity start, then Displacement Error only."))
register(Strategy("ed+de+sc", variant(ActiveADParams, use=("DE", "SC")), _activead, _ego_diversity_init, needs=("outputs",),
                  help="Ablation: Ego-Diversity start, then DE + α·SC."))
register(Strategy("ra+de+sc+au", ActiveADParams, _activead, _random_init, needs=("outputs",),
                  help="Ablation: random start, then the full ActiveAD score."))


# ActiveAD-plus (curation/select/plus.py) and its ablations: our improvement, kept apart from the paper's method
@dataclass(frozen=True)
class PlusParams(ActiveADParams):
    quota_gamma: float = param(1.0, "γ of the per-leaf quotas of the queried clips.", min=0.0)
    quotas: str = param("deficit", "How queried clips are spread over the leaves.", choices=QUOTAS)
    normalise: str = param("leaf", "Min-max normalise the criteria per leaf or over the pool.", choices=NORMALISE)
    bins: bool = param(True, "Spread each leaf's picks over speed bins.")
    pick: str = param("score", "Inside a bin: the best score, the bin's centre clip, the most typical clip, "
                               "or the best score among the more typical half; with bins off: the top scores, "
                               "farthest-first among a few times the quota of top scores (kcenter), a draw "
                               "∝ score (sample), or kernel herding towards the leaf's mix on the embeddings, "
                               "among all (herding) or a few times the quota of top scores (herding-top).",
                      choices=PICKS)
    de: str = param("total", "DE as it is, its reducible part (minus the DE of an out-of-fold ego-status MLP "
                             "fitted on the pool's recorded trajectories), or the disagreement of an ensemble of "
                             "ego-status MLPs fitted on the labeled clips.", choices=DE_KINDS)


_PLUS = outputs_query(activead_plus_selection, "activead-plus", rename={"quota_gamma": "gamma"})
register(Strategy("activead-plus", PlusParams, _PLUS, _ego_diversity_init, needs=("outputs",),
                  help="ActiveAD-plus: per-leaf deficit quotas, criteria normalised per leaf, speed bins."))
register(Strategy("plus-no-criteria", variant(PlusParams, pick="centre"), _PLUS, _ego_diversity_init,
                  needs=("outputs",), help="Ablation of activead-plus: bin centres instead of the criteria."))
register(Strategy("plus-no-bins", variant(PlusParams, bins=False), _PLUS, _ego_diversity_init, needs=("outputs",),
                  help="Ablation of activead-plus: no speed bins."))
register(Strategy("plus-ed-quotas", variant(PlusParams, quotas="proportional", quota_gamma=0.5), _PLUS,
                  _ego_diversity_init, needs=("outputs",),
                  help="Ablation of activead-plus: Ego-Diversity's γ-proportional quotas."))
register(Strategy("plus-sc-au", variant(PlusParams, use=("SC", "AU")), _PLUS, _ego_diversity_init,
                  needs=("outputs",), help="Ablation of activead-plus: SC + AU only (no Displacement Error)."))
register(Strategy("plus-typical", variant(PlusParams, pick="typical"), _PLUS, _ego_diversity_init,
                  needs=("outputs",), help="Ablation of activead-plus: the most typical clip of each bin."))
register(Strategy("plus-typical-score", variant(PlusParams, pick="typical-score"), _PLUS, _ego_diversity_init,
                  needs=("outputs",),
                  help="Ablation of activead-plus: the best score among each bin's more typical half."))
register(Strategy("plus-reducible", variant(PlusParams, de="reducible", use=("DE",)), _PLUS, _ego_diversity_init,
                  needs=("outputs",),
                  help="Variant of activead-plus: the reducible DE alone (minus an out-of-fold reference's DE)."))
register(Strategy("plus-reducible-all", variant(PlusParams, de="reducible"), _PLUS, _ego_diversity_init,
                  needs=("outputs",),
                  help="Variant of activead-plus: the reducible DE with SC and AU."))
register(Strategy("plus-epistemic", variant(PlusParams, de="epistemic", use=("DE",)), _PLUS, _ego_diversity_init,
                  needs=("outputs",),
                  help="Variant of activead-plus: an ensemble's plan disagreement instead of DE (query by committee)."))
register(Strategy("plus-kcenter", variant(PlusParams, bins=False, pick="kcenter"), _PLUS, _ego_diversity_init,
                  needs=("outputs", "embedding"),
                  help="Variant of activead-plus: farthest-first on the embeddings among each leaf's best scores, no bins."))
register(Strategy("plus-sample", variant(PlusParams, bins=False, pick="sample"), _PLUS, _ego_diversity_init,
                  needs=("outputs",),
                  help="Variant of activead-plus: each leaf's batch drawn with probability ∝ score, no bins."))
register(Strategy("plus-reducible-kcenter", variant(PlusParams, de="reducible", use=("DE",), bins=False,
                                                    pick="kcenter"), _PLUS, _ego_diversity_init,
                  needs=("outputs", "embedding"),
                  help="Variant of plus-reducible: farthest-first on the embeddings among each leaf's best reducible DEs."))
register(Strategy("plus-herding", variant(PlusParams, bins=False, pick="herding"), _PLUS, _ego_diversity_init,
                  needs=("outputs", "embedding"),
                  help="Variant of activead-plus: kernel herding on the embeddings towards each leaf's mix "
                       "(the criteria only break ties)."))
register(Strategy("plus-reducible-herding", variant(PlusParams, de="reducible", use=("DE",), bins=False,
                                                    pick="herding-top"), _PLUS, _ego_diversity_init,
                  needs=("outputs", "embedding"),
                  help="Variant of plus-reducible: kernel herding towards each leaf's mix among its best reducible DEs."))


#: ``activead curate``'s strategy when none is given, and why: chosen on val by
#: curation.benchmark.val_default (the best of val_ranking, the mean ratio to random of L2 and
#: collision at 20 % and 30 %, VAD's metric, 3 seeds, whose L2 is no worse than random's at both
#: budgets); test was only reported. Re-chosen on 2026-12-24 with the presets' planner, the same.
CURATE_DEFAULT = "plus-no-criteria"
CURATE_DEFAULT_WHY = ("on val in bench/results/2026-12-24/paper-prior (the whole paper preset with lidar-bev-prior, "
                      "the presets' planner) it is the best-ranked strategy whose L2 is no worse than random's at "
                      "20 % and 30 % (mean ratio to random of L2 and collision 1.000, L2 0.989 / 0.994 of random's; "
                      "of the candidates, activead's variants and random, only random ranks above it), as with lidar-bev in bench/results/2026-12-22/paper "
                      "(0.947, L2 0.991 / 0.993). It is on par with random, not better: over seeds 0-5 "
                      "(bench/results/2026-12-22/selection-reducible-seeds345, lidar-bev) its val L2 is "
                      "0.996 / 1.005 of random's, inside twice the seed spread")
