"""Annotation-cost budgets (docs/DESIGN.md §11): the kernels, Ego-Diversity in cost, every strategy's
fill, the clips unit unchanged, and the bad inputs through the CLI (one line, exit 2)."""

from __future__ import annotations

import json
import os

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from curation import api, strategies
from curation.cost import (
    Budget,
    CostError,
    CostModel,
    clip_sums,
    cost_quotas,
    deficit_topup,
    fill_order,
    frame_detections,
    greedy_fill,
    leaf_fill,
    read_cost_csv,
    realised_boxes,
    select_within_budget,
)
from curation.outputs import save_outputs
from curation.pool import load_pool
from curation.select.diversity import diversity_pick_cost
from tests.builder import VERSION, build_dataset, random_outputs
from tests.integration.test_select_cli import run as _cli  # the in-process CLI runner

costs_st = st.lists(st.integers(0, 50), min_size=0, max_size=40)


# ----------------------------------------------------------------- kernels
@settings(max_examples=200, deadline=None)
@given(costs_st, st.integers(0, 400))
def test_greedy_fill_never_exceeds_and_leaves_out_nothing_that_fits(costs, budget):
    c = np.array(costs, dtype=np.float64)
    take = greedy_fill(c, budget)
    assert c[take].sum() <= budget
    left = budget - c[take].sum()
    assert (c[~take] > left).all()  # every clip left out costs more than what is left
    # the walk takes the longest prefix that fits
    k = int(np.searchsorted(np.cumsum(c), budget, side="right"))
    assert take[:k].all()


@settings(max_examples=100, deadline=None)
@given(st.lists(st.tuples(st.floats(0, 1), st.integers(0, 30)), min_size=1, max_size=30))
def test_fill_order_ratio_and_score(rows):
    score = np.array([r[0] for r in rows])
    cost = np.array([r[1] for r in rows], dtype=np.float64)
    rank = np.empty(len(rows), np.int64)
    rank[np.lexsort((np.arange(len(rows)), -score))] = np.arange(1, len(rows) + 1)
    assert rank[fill_order(score, cost, rank, "score")].tolist() == list(range(1, len(rows) + 1))
    o = fill_order(score, cost, rank, "ratio")
    assert sorted(o.tolist()) == list(range(len(rows)))
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.where(cost > 0, score / np.where(cost > 0, cost, 1), np.inf)[o]
    assert (r[:-1] >= r[1:] - 1e-12).all()  # best score per unit cost first
    with pytest.raises(CostError):
        fill_order(score, cost, rank, "knapsack")


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.floats(0.01, 1), st.integers(0, 200)), min_size=1, max_size=16),
       st.integers(0, 1500), st.booleans())
def test_cost_quotas_sum_and_caps(leaves, total, integral):
    P = np.array([x[0] for x in leaves])
    P = P / P.sum()
    cap = np.array([x[1] for x in leaves], dtype=np.float64)
    q = cost_quotas(P, cap, float(total), integral)
    assert (q <= cap + 1e-6).all() and (q >= -1e-9).all()
    assert q.sum() == pytest.approx(min(total, cap.sum()), abs=1e-6)
    if integral:
        assert np.allclose(q, np.round(q))


@settings(max_examples=200, deadline=None)
@given(st.lists(st.integers(1, 40), min_size=1, max_size=30), st.integers(0, 300))
def test_leaf_fill_fits_and_stops_within_the_cheapest_left_out(costs, quota):
    c = np.array(costs, dtype=np.float64)
    pos = leaf_fill(c, quota)
    assert len(set(pos.tolist())) == len(pos) and c[pos].sum() <= quota
    rest = np.setdiff1d(np.arange(c.size), pos)
    if rest.size:
        assert quota - c[pos].sum() < c[rest].min()


@settings(max_examples=150, deadline=None)
@given(st.lists(st.integers(0, 5), min_size=0, max_size=12), st.floats(0, 1))
def test_frame_detections_and_clip_sums_match_a_loop(per_frame_agents, thr):
    rng = np.random.default_rng(len(per_frame_agents))
    offsets = np.concatenate([[0], np.cumsum(per_frame_agents)]).astype(np.int64)
    score = rng.random(int(offsets[-1]))
    got = frame_detections(offsets, score, thr)
    want = [int((score[offsets[f]:offsets[f + 1]] >= thr).sum()) for f in range(len(per_frame_agents))]
    assert got.tolist() == want
    if want:
        cut = [len(want) // 2, len(want) - len(want) // 2]
        assert clip_sums(got, cut).tolist() == [sum(want[:cut[0]]), sum(want[cut[0]:])]


@settings(max_examples=150, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 3), st.integers(1, 30)), min_size=1, max_size=25),
       st.integers(1, 300), st.floats(0, 1))
def test_ego_diversity_cost_shares_within_one_clip_of_their_quota(clips, budget, gamma):
    subsets, cats = ("DS", "DR", "NS", "NR"), ("S", "L")
    df = pd.DataFrame({"subset": [subsets[a] for a, _ in clips], "category": [cats[i % 2] for i in range(len(clips))],
                       "avg_speed": np.linspace(1, 9, len(clips))},
                      index=[f"c{i:03d}" for i in range(len(clips))])
    cost = np.array([c for _, c in clips], dtype=np.float64)
    ids, t = diversity_pick_cost(df, cost, float(budget), gamma)
    by_id = pd.Series(cost, index=df.index)
    assert len(set(ids)) == len(ids) and by_id[ids].sum() <= budget
    leaf = df["subset"] + df["category"]
    for r in t.itertuples(index=False):
        mine = by_id[leaf == r.subset + r.category]
        got = by_id[[i for i in ids if leaf[i] == r.subset + r.category]].sum()
        assert got == pytest.approx(r.picked)
        assert got <= r.quota + mine.max() + 1e-9          # at most one clip above its quota
        assert got >= r.quota - mine.max() - 1e-9          # and at most one clip below it
    assert t["quota"].sum() == pytest.approx(min(budget, cost.sum()))


def test_deficit_topup_gives_the_leaf_furthest_below_quota():
    leaf = np.array([0, 0, 1, 1])
    cost = np.array([5.0, 5.0, 5.0, 5.0])
    taken = np.array([True, False, False, False])
    out = deficit_topup(leaf, cost, taken, np.array([6.0, 9.0]), 5.0)
    assert out.tolist() == [True, False, True, False]


# ----------------------------------------------------------------- on a fixture pool
@pytest.fixture(scope="module")
def pool(tmp_path_factory):
    root = str(tmp_path_factory.mktemp("cost"))
    build_dataset(root, lidar=False, extra_scenes=30, seed=5)
    return load_pool(root, VERSION, progress=False)


@pytest.fixture(scope="module")
def outputs(pool):
    return random_outputs(pool, 2)


def test_boxes_estimate_is_the_detections_over_the_key_frames(pool, outputs):
    ids = pool.clip_ids[:5]
    got = CostModel("boxes", box_score=0.3).estimate(pool, ids, outputs)
    fr = pool.frames
    tok = dict(zip(outputs.sample_token, range(outputs.n_frames), strict=True))
    for cid in ids:
        n = 0
        for t in fr.loc[fr.clip_id == cid, "sample_token"]:
            f = tok[t]
            n += int((outputs.agent_score[outputs.agent_offsets[f]:outputs.agent_offsets[f + 1]] >= 0.3).sum())
        assert got[cid] == n
    frames = CostModel("frames").estimate(pool, ids)
    assert frames.tolist() == pool.clips.loc[ids, "n_frames"].tolist()


@pytest.mark.parametrize("name", [n for n in strategies.names() if n != "vaal"])
def test_every_strategy_fills_the_budget_without_exceeding_it(pool, outputs, name):
    strat = strategies.get(name)
    model = CostModel("boxes")
    labeled = list(pool.split("train").clip_ids[:6])
    train = pool.split("train")
    costs = model.estimate(train, [c for c in train.clip_ids if c not in labeled], outputs)
    b = Budget(float(costs.median() * 4), model)
    sel = select_within_budget(strat, "query", train, b, labeled, None, 1, strategies.Inputs(outputs=outputs))
    assert sel.strategy == strat.name and not set(sel.ids) & set(labeled)
    spent = costs[sel.ids].sum()
    assert spent <= b.amount and sel.cost["total"] == spent and sel.params["n"] == len(sel.ids)
    assert sel.cost["per_clip"] == costs[sel.ids].astype(int).tolist()
    if strat.query is strategies._activead:  # the greedy fill leaves out nothing that still fits
        left = costs.drop(sel.ids)
        assert (left > b.amount - spent).all()


def test_criteria_fills_differ_by_rule_and_ratio_takes_more_score_per_box(pool, outputs):
    train = pool.split("train")
    strat = strategies.get("activead")
    model = CostModel("boxes")
    got = {}
    for fill in ("ratio", "score"):
        sel = select_within_budget(strat, "query", train, Budget(200.0, model, fill), [], None, 0,
                                   strategies.Inputs(outputs=outputs))
        got[fill] = sel
    s = got["score"].scores
    assert got["score"].ids[0] == s.sort_values("rank").index[0]  # the best score leads the score fill
    ratio = s["score"] / model.estimate(train, s.index, outputs)
    assert got["ratio"].ids[0] == ratio.idxmax()


def test_clips_unit_is_byte_identical_to_n(pool, outputs, tmp_path):
    """--budget-unit clips --budget N is --n N: the same manifest bytes, no cost block, the old CSV header."""
    from curation.manifest import CSV_COLUMNS

    path = str(tmp_path / "o.npz")
    save_outputs(path, outputs)
    for name in ("random", "ego-diversity", "activead", "activead-plus", "coreset"):
        a, b = str(tmp_path / f"{name}-n.json"), str(tmp_path / f"{name}-b.json")
        api.select_and_write(pool, name, a, n=7, outputs_path=path, seed=3)
        n, cost = api.cost_budget("clips", 7.0)
        assert cost is None
        api.select_and_write(pool, name, b, n=n, outputs_path=path, seed=3)
        assert open(a, "rb").read() == open(b, "rb").read()
        assert open(a[:-5] + ".csv", "rb").read() == open(b[:-5] + ".csv", "rb").read()
        assert "cost" not in json.load(open(a))
        assert open(a[:-5] + ".csv").readline().strip().split(",") == list(CSV_COLUMNS)


def test_cost_manifest_records_and_verifies(pool, outputs, tmp_path):
    from curation.manifest import read_manifest, verify_manifest

    o = str(tmp_path / "o.npz")
    save_outputs(o, outputs)
    csv_file = tmp_path / "costs.csv"
    csv_file.write_text("clip_id,cost\n" + "".join(f"{c},{1.5 + i % 4}\n" for i, c in enumerate(pool.clip_ids)))
    for unit, extra in (("boxes", {}), ("frames", {}), ("cost", {"cost_csv": str(csv_file)})):
        _, b = api.cost_budget(unit, 150.0 if unit != "cost" else 9.0, **extra)
        out = str(tmp_path / f"{unit}.json")
        sel, m, _ = api.select_and_write(pool, "activead", out, outputs_path=o, cost=b)
        d = json.load(open(out))
        assert d["cost"]["unit"] == unit and d["cost"]["total"] == sum(r["cost"] for r in d["selected"])
        assert d["cost"]["total"] <= d["cost"]["budget"]
        assert open(out[:-5] + ".csv").readline().strip().endswith(",cost")
        assert verify_manifest(read_manifest(out), pool, path=out)[0]
    # a cost changed behind the manifest's back is caught (the CSV's sha256)
    csv_file.write_text(csv_file.read_text().replace(",1.5\n", ",2.5\n", 1))
    ok, msg = verify_manifest(read_manifest(str(tmp_path / "cost.json")), pool, path=str(tmp_path / "cost.json"))
    assert not ok and "cost.model.csv" in msg


def test_realised_boxes_count_the_oracle_labels(pool):
    from curation.oracle import Oracle

    ids = pool.split("train").clip_ids[:3]
    labels = Oracle(pool).reveal(ids)
    got = realised_boxes(pool, labels)
    assert got.index.tolist() == list(ids)
    assert got.sum() == int(labels.offsets[-1])
    assert (got == 4 * pool.clips.loc[ids, "n_frames"]).all()  # the fixture has four agents a frame


def test_read_cost_csv_errors(pool, tmp_path):
    cid = pool.clip_ids[0]
    cases = {
        "unknown.csv": ("clip_id,cost\nnot-a-clip,3\n", "field 'clip_id': 'not-a-clip' is not a clip of this pool"),
        "nan.csv": (f"clip_id,cost\n{cid},nan\n", "field 'cost': 'nan' is not a number in [0, 1e+12]"),
        "neg.csv": (f"clip_id,cost\n{cid},-2\n", "field 'cost': '-2' is not a number in [0, 1e+12]"),
        "huge.csv": (f"clip_id,cost\n{cid},1e308\n", "line 2: field 'cost': '1e308' is not a number in [0, 1e+12]"),
        "nocol.csv": (f"clip_id,price\n{cid},2\n", "column 'cost' is missing"),
        "twice.csv": (f"clip_id,cost\n{cid},2\n{cid},3\n", "appears twice"),
        "twocols.csv": (f"clip_id,cost,cost\n{cid},2,3\n", "line 1: column 'cost' appears 2 times"),
    }
    for name, (text, msg) in cases.items():
        p = tmp_path / name
        p.write_text(text)
        with pytest.raises(CostError, match="^" + str(p).replace(".", r"\.") + ".*" + msg.replace("(", r"\(")
                           .replace(")", r"\)").replace(".", r"\.").replace("[", r"\[").replace("+", r"\+")):
            read_cost_csv(str(p), pool)


def test_read_cost_csv_takes_a_byte_order_mark_and_refuses_a_fifo(pool, tmp_path):
    """A spreadsheet's UTF-8 export starts with a BOM (its header was 'column clip_id is missing');
    a FIFO given as the table is refused before it is opened (the read would block forever)."""
    cid = pool.clip_ids[0]
    p = tmp_path / "bom.csv"
    p.write_bytes(f"\ufeffclip_id,cost\n{cid},2.5\n".encode())
    assert read_cost_csv(str(p), pool).to_dict() == {cid: 2.5}
    os.mkfifo(tmp_path / "fifo.csv")
    with pytest.raises(CostError, match=r"fifo\.csv: is a FIFO, device or socket, not a cost CSV$"):
        read_cost_csv(str(tmp_path / "fifo.csv"), pool)
    with pytest.raises(CostError, match=r"--cost-constant must be a number in \(0, 1e\+12\], got 1e\+308"):
        CostModel(unit="cost", constant=1e308)


# ----------------------------------------------------------------- the CLI: one line, exit 2
def test_bad_budgets_and_cost_files_are_one_line_errors(pool, outputs, tmp_path, capsys, monkeypatch):
    src = pool.source
    base = ["--dataroot", src.dataroot, "--version", src.version, "--out", str(tmp_path / "m.json")]
    o = str(tmp_path / "o.npz")
    save_outputs(o, outputs)
    unknown = tmp_path / "unknown.csv"
    unknown.write_text("clip_id,cost\nscene-9999,3\n")
    nan = tmp_path / "nan.csv"
    nan.write_text(f"clip_id,cost\n{pool.clip_ids[0]},NaN\n")
    nocol = tmp_path / "nocol.csv"
    nocol.write_text("id,cost\nx,1\n")
    cases = [
        (["select", "random", *base, "--budget-unit", "frames", "--budget", "2"],
         "--budget 2 frames is smaller than the cheapest candidate clip"),
        (["select", "activead", *base, "--outputs", o, "--budget-unit", "boxes", "--budget", "0.5"],
         "--budget 0.5 boxes is smaller than the cheapest candidate clip"),
        (["select", "random", *base, "--budget-unit", "cost", "--cost-csv", str(unknown), "--budget", "5"],
         f"{unknown}: line 2: field 'clip_id': 'scene-9999' is not a clip of this pool"),
        (["select", "random", *base, "--budget-unit", "cost", "--cost-csv", str(nan), "--budget", "5"],
         f"{nan}: line 2: field 'cost': 'NaN' is not a number in [0, 1e+12]"),
        (["select", "random", *base, "--budget-unit", "cost", "--cost-csv", str(nocol), "--budget", "5"],
         f"{nocol}: column 'clip_id' is missing"),
        (["select", "random", *base, "--budget-unit", "boxes", "--budget", "50"],
         "--budget-unit boxes needs --outputs"),
        (["select", "random", *base, "--budget-unit", "frames", "--budget", "50", "--n", "3"],
         "--n and --fraction count clips"),
    ]
    for argv, msg in cases:
        code, out, err = _cli(argv, capsys, monkeypatch)
        assert code == 2, (argv, out, err)
        lines = err.strip().splitlines()
        assert len(lines) == 1 and msg in lines[0] and "Traceback" not in err, err
    assert not (tmp_path / "m.json").exists()  # nothing written on a refused budget


# ----------------------------------------------------------------- loop config and the benchmark's table
def test_loop_config_in_clips_keeps_its_identity_and_checks_cost_fields():
    from curation.loop import LoopConfig

    d = LoopConfig("random").to_dict()
    assert not {"budget_unit", "cost_csv", "cost_constant", "box_score", "cost_fill"} & set(d)
    assert LoopConfig("random", budget_unit="boxes").to_dict()["budget_unit"] == "boxes"
    with pytest.raises(CostError, match="--budget-unit cost needs exactly one"):
        LoopConfig("random", budget_unit="cost")
    with pytest.raises(CostError, match="--cost-fill must be one of"):
        LoopConfig("random", budget_unit="frames", cost_fill="knapsack")


def test_benchmark_table_of_l2_against_realised_boxes():
    from curation.benchmark import realised_points, realised_table

    realised = {"random/seed0": {"0.1": {"clips": 10, "frames": 400, "boxes": 1000},
                                 "0.2": {"clips": 20, "frames": 800, "boxes": 3000}},
                "random/seed1": {"0.1": {"clips": 10, "frames": 400, "boxes": 2000},
                                 "0.2": {"clips": 20, "frames": 800, "boxes": 5000}}}
    rows = pd.DataFrame([{"strategy": "random", "budget": b, "seed": s, "metric": "L2_avg", "value": v}
                         for b, s, v in ((0.1, 0, 1.0), (0.1, 1, 1.2), (0.2, 0, 0.8), (0.2, 1, 0.8))])
    p = realised_points(rows, realised)
    assert p["boxes"].tolist() == [1500, 4000] and p["L2_avg"].tolist() == pytest.approx([1.1, 0.8])
    t = realised_table(rows, realised)
    assert "| random | 20% | 20 | 4000 | 0.800 | -0.1200 |" in t  # (0.8 − 1.1) / 2.5 k boxes


def test_metric_boxes_chart_draws_a_line_per_strategy(tmp_path):
    from curation.viz.charts import ChartError, metric_boxes_chart, save_png

    pts = pd.DataFrame({"strategy": ["random", "random", "activead"], "budget": [0.1, 0.2, 0.1],
                        "clips": [10, 20, 10], "boxes": [1500.0, 4000.0, 1200.0], "L2_avg": [1.1, 0.8, 1.0]})
    spec = metric_boxes_chart(pts).to_dict()
    assert spec["encoding"]["x"]["field"] == "boxes" and spec["encoding"]["color"]["field"] == "strategy"
    assert len(spec["datasets"][next(iter(spec["datasets"]))]) == 3
    assert save_png(metric_boxes_chart(pts), str(tmp_path / "c.png"))
    with pytest.raises(ChartError, match="no finite 'L2_avg'"):
        metric_boxes_chart(pts.assign(L2_avg=np.nan))
