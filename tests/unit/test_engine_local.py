"""The local engine, the wire format the Ray engine ships outputs in, and the engine options (no Ray)."""

from __future__ import annotations

import time

import numpy as np
import pandas as pd
import pytest
import typer
from hypothesis import given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from curation.engine import (
    ENGINE_OPTIONS,
    EngineError,
    EngineOpt,
    LocalEngine,
    ModelRef,
    RayAddressOpt,
    make_engine,
    outputs_to_table,
    table_to_outputs,
)
from curation.engine.base import ScoreParams, reduce_scores
from curation.engine.ray_engine import check_reachable, parse_address
from curation.errors import OutputsError, SelectionError
from curation.oracle import Oracle
from curation.outputs import PlannerOutputs, save_outputs
from curation.planner import get_planner
from curation.pool import load_pool
from curation.select import activead_selection, clip_scores, frame_criteria


def random_outputs(tokens, seed: int, k: int = 6, emb: int | None = 4) -> PlannerOutputs:
    rng = np.random.default_rng(seed)
    F = len(tokens)
    counts = rng.integers(0, 5, F)
    A = int(counts.sum())
    p = rng.random((A, k)) + 1e-3
    return PlannerOutputs(
        sample_token=np.asarray(tokens, dtype=str), ego_plan=rng.normal(0, 5, (F, 3, 6, 2)),
        agent_offsets=np.concatenate([[0], np.cumsum(counts)]), agent_xy=rng.normal(0, 8, (A, 2)),
        agent_score=rng.random(A), agent_class=rng.integers(0, 3, A), agent_traj=rng.normal(0, 8, (A, k, 6, 2)),
        agent_mode_prob=p / p.sum(1, keepdims=True), embedding=None if emb is None else rng.normal(size=(F, emb)))


@pytest.fixture(scope="module")
def pool_and_model(tmp_path_factory, dataset):
    dataroot, version, _ = dataset
    pool = load_pool(dataroot, version, progress=False)
    fitted = get_planner("ego-mlp", epochs=3).fit(pool, pool.clip_ids[:3], Oracle(pool), seed=0)
    ckpt = str(tmp_path_factory.mktemp("engine") / "mlp.ckpt")
    fitted.save(ckpt)
    return pool, fitted, ckpt


@settings(max_examples=25, deadline=None)
@given(st.integers(1, 40), st.integers(0, 10_000), st.integers(1, 7), st.booleans(), st.booleans())
def test_wire_format_round_trip_is_bit_exact(n, seed, k, with_emb, with_vel):
    import dataclasses
    o = random_outputs([f"tok{i}" for i in range(n)], seed, k, 3 if with_emb else None)
    if with_vel:
        vel = np.random.default_rng(seed).normal(0, 3, (int(o.agent_offsets[-1]), 2)).astype(np.float32)
        o = dataclasses.replace(o, agent_velocity=vel)
    back = table_to_outputs(outputs_to_table(o))
    for f in ("sample_token", "ego_plan", "agent_offsets", "agent_xy", "agent_score", "agent_class",
              "agent_traj", "agent_mode_prob"):
        np.testing.assert_array_equal(getattr(back, f), getattr(o, f), err_msg=f)
        assert getattr(back, f).dtype == getattr(o, f).dtype
    assert (back.embedding is None) == (o.embedding is None)
    if with_emb:
        np.testing.assert_array_equal(back.embedding, o.embedding)
    assert (back.agent_velocity is None) == (o.agent_velocity is None)
    if with_vel:
        np.testing.assert_array_equal(back.agent_velocity, o.agent_velocity)


def test_wire_format_with_velocity_on_some_frames_only_is_refused():
    import dataclasses
    o = random_outputs([f"tok{i}" for i in range(3)], 0)
    o = dataclasses.replace(o, agent_velocity=np.zeros((int(o.agent_offsets[-1]), 2), np.float32))
    t = outputs_to_table(o)
    t.loc[1, "has_velocity"] = False
    with pytest.raises(OutputsError, match="agent_velocity on 2 of 3 frames"):
        table_to_outputs(t)


def test_wire_format_of_no_frames():
    assert table_to_outputs(outputs_to_table(random_outputs([], 0))).n_frames == 0


def test_wire_format_survives_arrow(pool_and_model):
    pool, _, _ = pool_and_model
    o = random_outputs(pool.frames["sample_token"], 1)
    import pyarrow as pa
    t = pa.Table.from_pandas(outputs_to_table(o)).to_pandas()
    back = table_to_outputs(t)
    np.testing.assert_array_equal(back.agent_traj, o.agent_traj)


def test_sharded_reduction_equals_clip_scores(pool_and_model):
    """The map (frame_criteria per shard, any order) + driver reduction = clip_scores."""
    pool, _, _ = pool_and_model
    o = random_outputs(pool.frames["sample_token"], 2)
    cands = pool.clip_ids[1:]
    rng = np.random.default_rng(0)
    perm = rng.permutation(o.n_frames)
    parts = [frame_criteria(pool, o.take(s)) for s in np.array_split(perm, 3)]
    got = reduce_scores(pool, pd.concat(parts, ignore_index=True), cands, ScoreParams(0.5, 2.0))
    want = clip_scores(pool, o, cands, 0.5, 2.0)
    pd.testing.assert_frame_equal(got, want, atol=1e-12, rtol=0)


def test_local_engine_matches_the_library(pool_and_model, tmp_path):
    pool, fitted, ckpt = pool_and_model
    o = fitted.predict(pool, pool.clip_ids)
    with make_engine("local") as eng:
        assert isinstance(eng, LocalEngine)
        for model in (fitted, ckpt, ModelRef(ckpt, "ego-mlp")):
            o2 = eng.predict(model, pool, pool.clip_ids)
            np.testing.assert_array_equal(o2.ego_plan, o.ego_plan)
        path = str(tmp_path / "o.npz")
        save_outputs(path, o)
        want = clip_scores(pool, o, pool.clip_ids[2:])
        pd.testing.assert_frame_equal(eng.score(pool, path, pool.clip_ids[2:]), want)
        pd.testing.assert_frame_equal(eng.score(pool, ckpt, pool.clip_ids[2:]), want)
        res = eng.predict_and_score(fitted, pool, pool.clip_ids[2:], keep_outputs=True)
        pd.testing.assert_frame_equal(res.scores, want)
        assert res.outputs.n_frames == int(pool.clips["n_frames"].iloc[2:].sum())
        sel = eng.activead_selection(pool, o, 2, labeled=pool.clip_ids[:1])
        ref = activead_selection(pool, o, 2, labeled=pool.clip_ids[:1])
        assert sel.ids == ref.ids and sel.params == ref.params


def test_errors_are_domain_errors(pool_and_model, tmp_path):
    pool, fitted, ckpt = pool_and_model
    with pytest.raises(EngineError, match="unknown engine 'spark'"):
        make_engine("spark")
    with pytest.raises(EngineError, match="needs --engine ray"):
        make_engine("local", address="1.2.3.4:6379")
    with pytest.raises(EngineError, match="missing.ckpt: checkpoint not found"):
        LocalEngine().predict(str(tmp_path / "missing.ckpt"), pool, pool.clip_ids)
    with pytest.raises(SelectionError, match="eps_a"):
        LocalEngine().predict_and_score(fitted, pool, pool.clip_ids, eps_a=1.5)
    with pytest.raises(SelectionError, match="alpha"):
        ScoreParams(alpha=float("nan")).check()
    o = fitted.predict(pool, pool.clip_ids[:1])
    with pytest.raises(OutputsError, match="miss frames"):
        LocalEngine().score(pool, o, pool.clip_ids[:2])


@pytest.mark.parametrize("addr, want", [("10.0.0.5:6379", ("10.0.0.5", 6379)), ("head", ("head", 6379)),
                                        ("ray://head:10001", ("head", 10001)), ("ray://head", ("head", 10001)),
                                        ("auto", None), ("[::1]:6380", ("::1", 6380))])
def test_parse_address(addr, want):
    assert parse_address(addr) == want


def test_refused_address_is_named_quickly():
    t0 = time.perf_counter()
    with pytest.raises(EngineError, match=r"cannot reach the Ray cluster at '127\.0\.0\.1:1'"):
        check_reachable("127.0.0.1:1", timeout_s=5)
    assert time.perf_counter() - t0 < 6
    with pytest.raises(EngineError, match="not host:port"):
        parse_address("head:notaport")


def test_engine_options_parse():
    app = typer.Typer()
    seen = {}

    @app.command()
    def cmd(engine: EngineOpt = "local", ray_address: RayAddressOpt = None):
        seen.update(engine=engine, ray_address=ray_address)

    r = CliRunner().invoke(app, ["--engine", "ray", "--ray-address", "10.0.0.5:6379"])
    assert r.exit_code == 0, r.output
    assert seen == {"engine": "ray", "ray_address": "10.0.0.5:6379"}
    assert set(ENGINE_OPTIONS) == {"engine", "ray_address"}
