"""Bad input: each problem raises one PoolError naming the file, the record and the field."""

import json
import os

import pyarrow as pa
import pyarrow.compute  # noqa: F401
import pytest

from curation.errors import PoolError
from curation.pool import load_pool
from curation.pool.jsontable import read_columns


def table(root, version, name):
    return os.path.join(root, version, f"{name}.json")


def edit(root, version, name, fn):
    p = table(root, version, name)
    with open(p) as f:
        recs = json.load(f)
    fn(recs)
    with open(p, "w") as f:
        json.dump(recs, f, indent=0)
    return recs


def test_missing_table(copy):
    root, version = copy
    os.remove(table(root, version, "ego_pose"))
    with pytest.raises(PoolError, match=r"ego_pose\.json: table not found"):
        load_pool(root, version)


def test_missing_version_folder(copy):
    root, _ = copy
    with pytest.raises(PoolError, match="v1.0-trainval.*not found"):
        load_pool(root, "v1.0-trainval")


@pytest.mark.parametrize("name", ["scene", "sample_data"])
def test_malformed_json_names_line(copy, name):
    """A broken record the reader needs (for sample_data: a LIDAR_TOP key frame; records of other
    sensors are skipped unparsed, by design) is reported with its line and column."""
    root, version = copy
    p = table(root, version, name)
    text = open(p).read()
    at = text.index("samples/LIDAR_TOP", len(text) // 3) if name == "sample_data" else len(text) // 2
    cut = text.rindex('"token"', 0, at)
    open(p, "w").write(text[:cut] + '"token" "x",' + text[cut + 7:])
    with pytest.raises(PoolError, match=rf"{name}\.json: malformed JSON at line \d+ column \d+"):
        load_pool(root, version)


def test_truncated_large_table(copy):
    root, version = copy
    p = table(root, version, "sample_data")
    text = open(p).read()
    open(p, "w").write(text[: len(text) // 2])
    with pytest.raises(PoolError, match=r"sample_data\.json: malformed JSON"):
        load_pool(root, version)


@pytest.mark.parametrize("body", ["[" * 100_000 + "]" * 100_000, "[1, 2, 3]"])
@pytest.mark.parametrize("name", ["ego_pose", "sample_data"])
def test_a_streamed_table_without_records_is_named(copy, name, body):
    """A large table that is an array but holds no record (nested arrays, numbers) is refused naming
    that table, not read as empty (which would surface as another table's dangling token)."""
    root, version = copy
    with open(table(root, version, name), "w") as f:
        f.write(body)
    with pytest.raises(PoolError, match=rf"{name}\.json: expected a JSON array of records \(objects\), found"):
        load_pool(root, version)


@pytest.mark.parametrize("name,index,field", [("scene", 2, "description"),             # read whole
                                              ("sample_data", 7, "ego_pose_token")])  # streamed
def test_record_missing_a_field(copy, name, index, field):
    root, version = copy
    recs = edit(root, version, name, lambda r: r[index].pop(field))
    with pytest.raises(PoolError) as e:
        load_pool(root, version)
    assert e.value.token == recs[index]["token"] and e.value.field == field
    assert f"{name}.json" in str(e.value)


def test_dangling_ego_pose_token(copy):
    root, version = copy

    def f(recs):
        lidar_key = [r for r in recs if r["is_key_frame"] and "LIDAR_TOP" in r["filename"]]
        lidar_key[3]["ego_pose_token"] = "deadbeef"
    recs = edit(root, version, "sample_data", f)
    bad = [r for r in recs if r["ego_pose_token"] == "deadbeef"][0]
    with pytest.raises(PoolError, match="deadbeef") as e:
        load_pool(root, version)
    assert e.value.token == bad["token"] and e.value.field == "ego_pose_token"


def test_dangling_log_token(copy):
    root, version = copy
    recs = edit(root, version, "scene", lambda r: r[1].update(log_token="nolog"))
    with pytest.raises(PoolError, match="nolog") as e:
        load_pool(root, version)
    assert e.value.token == recs[1]["token"] and e.value.field == "log_token"


def test_broken_sample_chain(copy):
    root, version = copy
    recs = edit(root, version, "sample", lambda r: r[5].update(next="elsewhere"))
    with pytest.raises(PoolError, match="sample chain of scene-0001 is broken") as e:
        load_pool(root, version)
    assert e.value.token == recs[5]["token"] and e.value.field == "next"


def test_sample_without_lidar(copy):
    root, version = copy
    samples = json.load(open(table(root, version, "sample")))
    target = samples[4]["token"]
    edit(root, version, "sample_data",
         lambda r: r.__setitem__(slice(None), [x for x in r if not (x["sample_token"] == target and x["is_key_frame"]
                                                                   and "LIDAR_TOP" in x["filename"])]))
    with pytest.raises(PoolError, match="no LIDAR_TOP key-frame") as e:
        load_pool(root, version)
    assert e.value.token == target


def test_malformed_can_file(copy):
    root, version = copy
    p = os.path.join(root, "can_bus", "scene-0001_pose.json")
    msgs = json.load(open(p))
    del msgs[3]["vel"]
    json.dump(msgs, open(p, "w"))
    with pytest.raises(PoolError, match=r"scene-0001_pose\.json.*message #3.*'vel'"):
        load_pool(root, version)


@pytest.mark.parametrize("where", ["ego_pose", "calibrated_sensor", "can"])
def test_a_finite_but_absurd_magnitude_is_refused(copy, where):
    """1e308 m is finite, but the BEV's float32 casts and the kinematics overflow on it: refused,
    naming file, record and field, in one line."""
    root, version = copy
    if where == "can":
        p = os.path.join(root, "can_bus", "scene-0001_pose.json")
        msgs = json.load(open(p))
        msgs[3]["vel"][0] = 1e308
        json.dump(msgs, open(p, "w"))
        pattern, field = r"scene-0001_pose\.json: record message #3: field 'vel': holds \[1e\+308", "vel"
    else:
        edit(root, version, where, lambda r: [x.__setitem__("translation", [1e308, 0.0, 0.0]) for x in r])
        pattern, field = rf"{where}\.json: record \w+: field 'translation': holds \[1e\+308, 0\.0, 0\.0\], beyond", "translation"
    with pytest.raises(PoolError, match=pattern) as e:
        load_pool(root, version)
    assert e.value.field == field and "\n" not in str(e.value)


def test_streaming_reader_across_tiny_chunks(dataset):
    root, version, _ = dataset
    p = table(root, version, "sample_data")
    schema = pa.schema([("token", pa.string()), ("timestamp", pa.int64()), ("is_key_frame", pa.bool_())])
    small = read_columns(p, schema, chunk_bytes=97)
    big = read_columns(p, schema)
    ref = json.load(open(p))
    assert small.column("token").to_pylist() == big.column("token").to_pylist() == [r["token"] for r in ref]
    assert small.column("timestamp").to_pylist() == [r["timestamp"] for r in ref]


def test_compact_json_is_read_too(dataset, tmp_path):
    root, version, _ = dataset
    ref = json.load(open(table(root, version, "ego_pose")))
    p = tmp_path / "ego_pose.json"
    p.write_text(json.dumps(ref, separators=(",", ":")))
    schema = pa.schema([("token", pa.string()), ("translation", pa.list_(pa.float64()))])
    t = read_columns(str(p), schema, chunk_bytes=1000)
    assert t.column("translation").to_pylist() == [r["translation"] for r in ref]


@pytest.mark.parametrize("fmt", [dict(indent=0), dict(), dict(separators=(",", ":")), dict(indent=2)])
def test_prefilters_select_the_same_rows_in_every_layout(dataset, tmp_path, fmt):
    from curation.pool.jsontable import Prefilter
    root, version, _ = dataset
    sd = json.load(open(table(root, version, "sample_data")))
    ep = json.load(open(table(root, version, "ego_pose")))
    (tmp_path / "sd.json").write_text(json.dumps(sd, **fmt))
    (tmp_path / "ep.json").write_text(json.dumps(ep, **fmt))
    schema = pa.schema([("token", pa.string()), ("is_key_frame", pa.bool_())])
    got = read_columns(str(tmp_path / "sd.json"), schema, chunk_bytes=4096,
                       keep=lambda t: t.column("is_key_frame"), prefilter=Prefilter(flag=("is_key_frame", b"true")))
    assert got.column("token").to_pylist() == [r["token"] for r in sd if r["is_key_frame"]]
    want = [r["token"] for r in ep[::7]]
    got = read_columns(str(tmp_path / "ep.json"), pa.schema([("token", pa.string())]), chunk_bytes=3000,
                       keep=lambda t: pa.compute.is_in(t.column("token"), value_set=pa.array(want)),
                       prefilter=Prefilter(tokens=("token", want)))
    assert got.column("token").to_pylist() == want


@pytest.mark.parametrize("field, value", [("translation", 5), ("translation", [0, 0]), ("rotation", "wxyz"),
                                          ("rotation", [1, 0, 0, 0.5])])
def test_a_malformed_lidar_calibration_is_one_error(copy, field, value):
    """A number, a short list or a string where the calibration's list belongs (a number used to
    crash the check itself with a TypeError)."""
    root, version = copy
    sensors = json.load(open(table(root, version, "sensor")))
    lidar = {s["token"] for s in sensors if s["channel"] == "LIDAR_TOP"}
    recs = edit(root, version, "calibrated_sensor",
                lambda r: next(c for c in r if c["sensor_token"] in lidar).update({field: value}))
    bad = next(c for c in recs if c["sensor_token"] in lidar)
    from curation.pool.nuscenes import load_lidar_sweeps
    for load in (lambda: load_pool(root, version), lambda: load_lidar_sweeps(root, version)):
        with pytest.raises(PoolError) as e:
            load()
        assert (e.value.token, e.value.field) == (bad["token"], field) and "calibrated_sensor.json" in str(e.value)
