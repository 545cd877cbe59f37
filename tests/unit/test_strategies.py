"""The strategy registry: one declaration per strategy, read by the loop, `activead select`,
`activead strategies`, the notebooks and `manifest verify`; the same selections as the functions."""

from __future__ import annotations

import dataclasses
import json

import pytest

from curation import api, strategies
from curation.errors import SelectionError
from curation.pool import load_pool
from tests.integration.test_select_cli import run  # the real entry point in-process
from tests.unit.test_manifest import _outputs


@pytest.fixture(scope="module")
def pool(dataset):
    root, version, _ = dataset
    return load_pool(root, version, progress=False)


def test_every_name_and_alias_is_unique_and_resolves():
    seen = {}
    for s in strategies.STRATEGIES.values():
        assert set(s.needs) <= set(strategies.NEEDS)
        for key in (s.name, *s.aliases):
            assert key not in seen, f"{key} declared by {seen[key]} and {s.name}"
            seen[key] = s.name
            assert strategies.get(key) is s
    assert strategies.get("diversity").name == strategies.get("ego_diversity").name == "ego-diversity"
    with pytest.raises(SelectionError, match="unknown strategy 'nope' \\(one of random, ego-diversity"):
        strategies.get("nope")


def test_params_are_frozen_and_round_trip_through_get_params():
    for s in strategies.STRATEGIES.values():
        p = s.params()
        d = p.get_params()
        assert json.loads(json.dumps(d)) == d
        assert s.params.from_dict(d) == p
        if dataclasses.fields(p):
            with pytest.raises(dataclasses.FrozenInstanceError):
                setattr(p, dataclasses.fields(p)[0].name, 0)
    assert strategies.get("ed+de").params().use == ("DE",)
    assert strategies.get("ed+de+sc").params().use == ("DE", "SC")


@pytest.mark.parametrize("strategy, values, message", [
    ("activead", {"use": "DE,XX"}, "--use takes a non-empty subset of DE,SC,AU"),
    ("ego-diversity", {"gamma": -1}, "--gamma must be >= 0"),
    ("ego-diversity", {"gamma": "abc"}, "params.gamma: expected float"),
    ("activead", {"delta_d": float("nan")}, "--delta-d must be finite"),
    ("activead-plus", {"quotas": "other"}, "--quotas must be one of deficit, proportional"),
])
def test_bad_params_are_one_line_errors(strategy, values, message):
    with pytest.raises(SelectionError, match=message.replace("(", "\\(").replace(")", "\\)")):
        api.strategy_params(strategy, values)


def test_strategies_json_lists_the_registry(capsys, monkeypatch):
    code, out, err = run(["strategies", "--json"], capsys, monkeypatch)
    assert code == 0, err
    got = json.loads(out)
    assert got == strategies.catalogue()
    names = [s["name"] for s in got["strategies"]]
    assert names[:9] == ["random", "ego-diversity", "coreset", "vaal", "activeft", "activead", "ed+de", "ed+de+sc",
                         "ra+de+sc+au"]
    act = got["strategies"][names.index("activead")]
    assert act == {"name": "activead", "aliases": [], "needs": ["outputs"],
                   "params": {"gamma": 0.5, "alpha": 1.0, "beta": 1.0, "eps_a": 0.5, "delta_d": 3.0,
                              "use": ["DE", "SC", "AU"]}}
    code, out, _ = run(["strategies"], capsys, monkeypatch)
    assert code == 0 and "ego-diversity (aliases diversity, ego_diversity, ed)" in out


def test_select_has_a_command_for_every_name_and_alias():
    from curation.cli.app import select_app

    have = {c.name for c in select_app.registered_commands}
    assert set(strategies.names(with_aliases=True)) <= have


def test_registry_selections_equal_the_functions(pool):
    from curation import select as S

    o = _outputs(pool)
    lab = pool.clip_ids[:2]
    cases = [
        ("random", {}, S.random_selection(pool, 3, lab, 4)),
        ("ego-diversity", {"gamma": 0.3}, S.ego_diversity(pool, 3, 0.3, lab, 4)),
        ("activead", {"alpha": 2.0}, S.activead_selection(pool, o, 3, lab, alpha=2.0)),
        ("ed+de", {}, S.activead_selection(pool, o, 3, lab, use=("DE",))),
        ("coreset", {}, S.coreset_selection(pool, o, 3, lab, 4)),
        ("activeft", {"max_iter": 20}, S.activeft_selection(pool, o, 3, lab, 4, max_iter=20)),
    ]
    for name, params, want in cases:
        got = api.select(pool, name, 3, lab, params, seed=4, outputs=o)
        assert got.ids == want.ids and got.strategy == name, name
        assert {k: v for k, v in got.params.items() if k in want.params} == want.params
    init = api.select(pool, "activead", 3, [], {"gamma": 0.3}, seed=4, step="init")
    assert init.ids == S.ego_diversity(pool, 3, 0.3, [], 4).ids


def test_needs_are_checked_before_anything_runs(pool):
    with pytest.raises(SelectionError, match="strategy 'activead' needs planner outputs"):
        api.select(pool, "activead", 2)
    with pytest.raises(SelectionError, match="strategy 'vaal' needs sensor inputs"):
        api.select(pool, "vaal", 2)


@pytest.fixture
def toy_strategy():
    """A strategy added by one declaration (the clips with the highest mean DE, from outputs)."""
    from curation.select import Selection
    from curation.select.criteria import clip_scores
    from curation.select.selection import candidate_ids

    def worst_de_selection(pool, outputs, n, labeled=(), seed=0, allow_fewer=False, power=1.0):
        cands = candidate_ids(pool, labeled)
        s = clip_scores(pool, outputs, cands)["DE"] ** power
        ids = list(s.sort_values(ascending=False, kind="stable").index[:n])
        return Selection(ids=ids, strategy="worst-de", params={"n": n, "seed": seed, "power": power,
                                                               "allow_fewer": allow_fewer})

    @dataclasses.dataclass(frozen=True)
    class WorstParams(strategies.Params):
        power: float = strategies.param(1.0, "Exponent of DE.", min=0.0)

    strat = strategies.register(strategies.Strategy(
        "worst-de", WorstParams, strategies.outputs_query(worst_de_selection, "worst-de"),
        strategies.STRATEGIES["random"].init, needs=("outputs",), aliases=("wde",), help="Highest DE first."))
    try:
        yield strat
    finally:
        strategies.STRATEGIES.pop("worst-de")
        for k in ("worst-de", "wde"):
            strategies._ALIASES.pop(k)
        from curation.cli.app import select_app
        select_app.registered_commands[:] = [c for c in select_app.registered_commands if c.name not in ("worst-de", "wde")]


def test_one_declaration_reaches_every_front_end(toy_strategy, pool, dataset, tmp_path, capsys, monkeypatch):
    from curation.cli.select_cmds import register_select_commands
    from curation.loop import LoopConfig
    from curation.outputs import save_outputs

    register_select_commands()  # what importing the CLI does for every declared strategy
    assert LoopConfig("worst-de").strategy == "worst-de"
    assert "worst-de" in [s["name"] for s in strategies.catalogue()["strategies"]]
    root, version, _ = dataset
    op = str(tmp_path / "o.npz")
    save_outputs(op, _outputs(pool))
    out = str(tmp_path / "m.json")
    code, _, err = run(["select", "wde", "--dataroot", root, "--version", version, "--outputs", op, "--n", "2",
                        "--power", "2", "--out", out], capsys, monkeypatch)
    assert code == 0, err
    d = json.load(open(out))
    assert d["strategy"] == "worst-de" and d["params"]["power"] == 2.0 and len(d["selected"]) == 2
    code, text, err = run(["manifest", "verify", out], capsys, monkeypatch)
    assert code == 0 and text.startswith("OK"), text + err
    from curation.viz import notebook as nb
    assert "worst-de" in nb.strategy_names()
    sel = nb.select_by_command(pool, "wde", 2, outputs=_outputs(pool), power=2.0)
    assert sel.ids == [r["id"] for r in d["selected"]]


@pytest.mark.parametrize("extra", [["--quota-gamma", "0.5"], ["--de", "total"]])
def test_a_plus_manifest_records_its_params_under_their_own_names(pool, dataset, tmp_path, capsys, monkeypatch, extra):
    """A non-default quota γ (the selection function's ``gamma``) and a ``de`` equal to activead-plus's
    default but not plus-reducible's are recorded by field name, so verify re-runs the same pick."""
    from curation.outputs import save_outputs
    root, version, _ = dataset
    op = str(tmp_path / "o.npz")
    save_outputs(op, _outputs(pool))
    name = "activead-plus" if extra[0] == "--quota-gamma" else "plus-reducible"
    out = str(tmp_path / "m.json")
    code, _, err = run(["select", name, "--dataroot", root, "--version", version, "--outputs", op, "--n", "6",
                        *extra, "--out", out], capsys, monkeypatch)
    assert code == 0, err
    params = json.load(open(out))["params"]
    key = extra[0].removeprefix("--").replace("-", "_")
    assert params[key] == (0.5 if key == "quota_gamma" else "total")
    code, text, err = run(["manifest", "verify", out], capsys, monkeypatch)
    assert code == 0 and text.startswith("OK"), text + err
