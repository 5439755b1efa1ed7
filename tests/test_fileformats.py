import json
import os
from pathlib import Path

import numpy as np
import pytest
import trimesh

from stages.errors import ShapesilError
from stages.formats.fileformats import (
    MANIFEST_NAME,
    atomic_dir,
    atomic_path,
    read_json,
    read_ply,
    write_json,
    write_ply,
)


def test_json_round_trip_with_numpy(tmp_path):
    doc = {"format": "shapesil.evaluation/1", "iou": np.float64(0.5), "volume_fraction": 1.0, "centre_error": 0.0,
           "m": np.eye(2)}
    write_json(tmp_path / "e.json", doc)
    back = read_json(tmp_path / "e.json", "evaluation")
    assert back["m"] == [[1.0, 0.0], [0.0, 1.0]] and back["iou"] == 0.5


@pytest.mark.parametrize("content, message", [
    ("{not json", "malformed JSON"),
    ('{"views": []}', 'missing "format"'),
    ('{"format": "shapesil.views/2", "views": []}', "newer than this shapesil reads"),
    ('{"format": "shapesil.superquadric/1", "params": {}}', "is a 'superquadric' file, expected 'views'"),
    ('{"format": "other.thing/1"}', "unknown format"),
    ('{"format": "shapesil.views/1", "views": [{"name": "a"}]}', "invalid views file at views/0"),
    ("[1, 2]", "expected a JSON object"),
])
def test_read_json_errors_name_the_file_and_problem(tmp_path, content, message):
    p = tmp_path / "views.json"
    p.write_text(content)
    with pytest.raises(ShapesilError, match=message) as exc:
        read_json(p, "views")
    assert str(p) in str(exc.value)


def test_missing_file_and_folder(tmp_path):
    with pytest.raises(ShapesilError, match="no such file"):
        read_json(tmp_path / "nope.json", "views")
    with pytest.raises(ShapesilError, match="is a folder"):
        read_json(tmp_path, "views")


def test_non_finite_numbers_are_never_written(tmp_path):
    with pytest.raises(ShapesilError, match="non-finite"):
        write_json(tmp_path / "x.json", {"a": float("nan")})
    assert list(tmp_path.iterdir()) == []


def test_atomic_path_leaves_nothing_on_failure(tmp_path):
    target = tmp_path / "out.bin"
    target.write_bytes(b"old")
    with pytest.raises(RuntimeError):
        with atomic_path(target) as tmp:
            tmp.write_bytes(b"half")
            raise RuntimeError("boom")
    assert target.read_bytes() == b"old"
    assert sorted(os.listdir(tmp_path)) == ["out.bin"]


def test_atomic_dir_refuses_and_replaces(tmp_path):
    out = tmp_path / "cap"
    with atomic_dir(out) as tmp:
        (tmp / "a.txt").write_text("1")
    with pytest.raises(ShapesilError, match="already exists"):
        with atomic_dir(out):
            pass
    with pytest.raises(RuntimeError):
        with atomic_dir(out, overwrite=True) as tmp:
            (tmp / "b.txt").write_text("2")
            raise RuntimeError("boom")
    assert sorted(os.listdir(out)) == [MANIFEST_NAME, "a.txt"]  # the failed run changed nothing
    with atomic_dir(out, overwrite=True) as tmp:
        (tmp / "b.txt").write_text("2")
    assert sorted(os.listdir(out)) == [MANIFEST_NAME, "b.txt"]  # a.txt was this command's, not rewritten
    assert sorted(os.listdir(tmp_path)) == ["cap"]


def test_ply_round_trip_and_trimesh_reads_it(tmp_path):
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(500, 3)) * 100 + [880, -924, 865]
    write_ply(tmp_path / "c.ply", pts, ['shapesil {"units": "mm"}'])
    back, comments = read_ply(tmp_path / "c.ply")
    assert np.abs(back - pts).max() < 1e-3  # float32 storage
    assert comments == ['shapesil {"units": "mm"}']
    loaded = trimesh.load(tmp_path / "c.ply")
    assert np.asarray(loaded.vertices).shape == (500, 3)


def test_ascii_ply_with_extra_properties(tmp_path):
    p = tmp_path / "a.ply"
    p.write_text("ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\n"
                 "property float z\nproperty uchar red\nend_header\n1 2 3 255\n4 5 6 0\n")
    pts, _ = read_ply(p)
    assert pts.tolist() == [[1, 2, 3], [4, 5, 6]]


@pytest.mark.parametrize("make, message", [
    (lambda p: p.write_bytes(b"hello"), "not a PLY file"),
    (lambda p: p.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 10\nproperty float x\n"
                             b"property float y\nproperty float z\nend_header\n" + b"\0" * 12), "truncated PLY"),
    (lambda p: write_ply(p, np.zeros((5, 3))), "has 5 points, need at least 20"),
    (lambda p: write_ply(p, np.vstack([np.zeros((19, 3)), [[np.nan, 0, 0]] * 5])),
     "has 19 points after dropping 5 with NaN or infinite coordinates, need at least 20"),
    (lambda p: p.write_bytes(b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nend_header\n1\n"), "no 'y' property"),
])
def test_bad_ply_files(tmp_path, make, message):
    p = tmp_path / "bad.ply"
    make(p)
    with pytest.raises(ShapesilError, match=message) as exc:
        read_ply(p, min_points=20)
    assert str(p) in str(exc.value)


def test_every_schema_is_valid_json_schema():
    import jsonschema

    from stages.formats.fileformats import SCHEMA_DIR

    for path in SCHEMA_DIR.glob("*.schema.json"):
        schema = json.loads(path.read_text())
        jsonschema.Draft202012Validator.check_schema(schema)
        assert schema["$id"].endswith(path.name)


def test_an_older_version_is_migrated_and_a_missing_migration_is_named(tmp_path, monkeypatch):
    """Every kind is at version 1 today; the reader's migration path is exercised with a made-up kind."""
    from stages.formats import fileformats as ff

    monkeypatch.setitem(ff.FORMAT_VERSIONS, "views", 2)
    p = tmp_path / "old.json"
    doc = json.loads((Path(__file__).resolve().parents[1] / "sample_data" / "box" / "views.json").read_text())
    write_json(p, doc)
    with pytest.raises(ShapesilError, match="views version 1 can no longer be read"):
        read_json(p, "views")
    monkeypatch.setitem(ff.MIGRATIONS, "views", {1: lambda d: {**d, "migrated": True}})
    monkeypatch.setattr(ff, "validate", lambda d, kind, source: None)  # no version-2 schema exists
    got = ff.read_json(p, "views")
    assert got["migrated"] is True and got["format"] == "shapesil.views/2"
