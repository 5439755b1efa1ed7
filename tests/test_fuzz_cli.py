"""Never a traceback: the fuzzed inputs and output paths that used to end in one now
get one line naming the file and the problem, exit code 1 (2 for usage), and leave
nothing behind."""

from __future__ import annotations

import csv
import json
import shutil
import tempfile
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from shapesil_cli.main import cli
from stages.formats.fileformats import write_json
from stages.formats.superquadric_file import superquadric_document

PROJECT = Path(__file__).resolve().parents[1]
SAMPLE = PROJECT / "sample_data" / "box"
BOX = np.array([0.03, 0.02, 0.04, 0.1, 0.1, 0.3, 0.0, 0.0, 0.6, 0.1, 0.04])


def run(*args):
    return CliRunner().invoke(cli, [str(a) for a in args])


def failed(r, *needles, code=1):
    assert r.exit_code == code, r.output
    assert "Traceback" not in r.output and "Error" in r.output, r.output
    for n in needles:
        assert n in r.output, (n, r.output)


@pytest.fixture
def cap(tmp_path):
    dst = tmp_path / "cap"
    shutil.copytree(SAMPLE, dst)
    return dst


@pytest.fixture
def sq_json(tmp_path):
    p = tmp_path / "sq.json"
    write_json(p, superquadric_document(BOX))
    return p


# --- output paths ---------------------------------------------------------------------------

def _read_only(monkeypatch):
    """The output folder refuses writes (tests run as root, so chmod cannot show it)."""
    def deny(*a, **k):
        raise PermissionError(13, "Permission denied")
    monkeypatch.setattr(tempfile, "mkstemp", deny)
    monkeypatch.setattr(tempfile, "mkdtemp", deny)


@pytest.mark.parametrize("command", ["simulate", "carve", "fit", "reconstruct", "evaluate", "export"])
def test_a_read_only_output_folder_is_one_line(command, cap, sq_json, tmp_path, monkeypatch):
    out = tmp_path / "ro"
    assert run("carve", cap, "-o", tmp_path / "c.ply").exit_code == 0
    args = {"simulate": ["simulate", PROJECT / "sample_data" / "box.scene.json", "-o", out],
            "carve": ["carve", cap, "-o", out / "c.ply"],
            "fit": ["fit", tmp_path / "c.ply", "-o", out / "s.json"],
            "reconstruct": ["reconstruct", cap, "-o", out],
            "evaluate": ["evaluate", sq_json, "--truth", cap / "truth.json", "-o", out / "e.json"],
            "export": ["export", sq_json, "-o", out / "m.stl"]}[command]
    _read_only(monkeypatch)
    failed(run(*args), "permission denied")


@pytest.mark.parametrize("command", ["carve", "fit", "evaluate", "export"])
def test_an_existing_folder_where_a_file_is_written(command, cap, sq_json, tmp_path):
    folder = tmp_path / "afolder"
    folder.mkdir()
    assert run("carve", cap, "-o", tmp_path / "c.ply").exit_code == 0
    args = {"carve": ["carve", cap, "-o", folder], "fit": ["fit", tmp_path / "c.ply", "-o", folder],
            "evaluate": ["evaluate", sq_json, "--truth", cap / "truth.json", "-o", folder],
            "export": ["export", sq_json, "-o", folder / "x.stl"]}[command]
    if command == "export":
        (folder / "x.stl").mkdir()
    for overwrite in ([], ["--overwrite"]):
        failed(run(*args, *overwrite), "is a folder; give a file name")


@pytest.mark.parametrize("command", ["carve", "reconstruct", "simulate", "segment"])
def test_an_output_below_a_file(command, cap, tmp_path):
    f = tmp_path / "plainfile"
    f.write_text("x")
    out = f / "out"
    args = {"carve": ["carve", cap, "-o", out / "c.ply"], "reconstruct": ["reconstruct", cap, "-o", out],
            "simulate": ["simulate", PROJECT / "sample_data" / "box.scene.json", "-o", out],
            "segment": ["segment", cap, "-o", out]}[command]
    failed(run(*args), "is a file, not a folder")
    assert f.read_text() == "x"


def test_a_file_where_a_folder_output_goes(cap, tmp_path):
    f = tmp_path / "out"
    f.write_text("x")
    failed(run("reconstruct", cap, "-o", f, "--overwrite"), "exists and is a file")
    assert f.read_text() == "x"


# --- malformed files --------------------------------------------------------------------------

@pytest.mark.parametrize("header,needle", [
    ("ply\nformat ascii 1.0\nelement vertex 3\nproperty float\nproperty float y\nproperty float z\nend_header\n",
     "PLY property without a name"),
    ("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float x\nproperty float z\nend_header\n",
     "declares property 'x' twice"),
    ("ply\nformat ascii 1.0\nelement vertex -5\nproperty float x\nproperty float y\nproperty float z\nend_header\n",
     "negative count"),
    ("ply\nformat binary_little_endian 1.0\nelement vertex 99999999999\nproperty float x\nproperty float y\n"
     "property float z\nend_header\n", "announces 99999999999 vertices"),
    ("ply\nformat ascii 1.0\nelement vertex 3\nproperty list uchar int\nend_header\n", "PLY property without a name"),
])
def test_broken_ply_headers(tmp_path, header, needle):
    p = tmp_path / "c.ply"
    p.write_text(header + "1 2 3\n" * 3)
    failed(run("fit", p, "-o", tmp_path / "s.json"), str(p), needle)
    assert not (tmp_path / "s.json").exists()


def test_a_deeply_nested_views_file(tmp_path):
    p = tmp_path / "views.json"
    p.write_text("[" * 100_000 + "]" * 100_000)
    failed(run("carve", p, "-o", tmp_path / "c.ply"), "nested too deeply")


@pytest.mark.parametrize("value", ["Infinity", "-Infinity", "NaN"])
def test_non_finite_numbers_in_a_scene(tmp_path, value):
    text = (PROJECT / "sample_data" / "box.scene.json").read_text()
    doc = json.loads(text)
    doc["views"][0]["distance"] = 12345.0
    (tmp_path / "s.json").write_text(json.dumps(doc).replace("12345.0", value))
    failed(run("simulate", tmp_path / "s.json", "-o", tmp_path / "o"), f"views/0/distance is {value}")
    assert not (tmp_path / "o").exists()


def test_a_huge_camera_is_refused_before_allocating(tmp_path):
    doc = json.loads((PROJECT / "sample_data" / "box.scene.json").read_text())
    doc["camera"] = {"width": 40000, "height": 40000, "fov_deg": 50}
    (tmp_path / "s.json").write_text(json.dumps(doc))
    failed(run("simulate", tmp_path / "s.json", "-o", tmp_path / "o"), "40000x40000 image is larger than shapesil",
           "at most 20000 pixels a side")
    views = json.loads((SAMPLE / "views.json").read_text())
    views["views"][0]["camera"]["width"] = 40000
    (tmp_path / "views.json").write_text(json.dumps(views))
    failed(run("carve", tmp_path / "views.json", "-o", tmp_path / "c.ply"), "larger than shapesil handles")


def test_export_resolution_limit(sq_json, tmp_path):
    r = run("export", sq_json, "-o", tmp_path / "m.stl", "--resolution", "40000")
    assert r.exit_code == 2 and "8<=x<=2048" in r.output and not (tmp_path / "m.stl").exists()


def test_absurd_sizes_do_not_reach_a_urdf(tmp_path):
    x = BOX.copy()
    x[0] = 1e300
    p = tmp_path / "huge.json"
    write_json(p, {**superquadric_document(BOX), "parts": superquadric_document(x)["parts"], "volume": 1.0})
    failed(run("export", p, "-o", tmp_path / "o.urdf"), "no finite volume")
    assert not list(tmp_path.glob("o*"))


def test_a_file_name_with_dashes_keeps_the_urdf_well_formed(sq_json, tmp_path):
    odd = tmp_path / "x---y-.json"
    shutil.copy(sq_json, odd)
    r = run("export", odd, "-o", tmp_path / "obj.urdf", "--mass", "0.2")
    assert r.exit_code == 0, r.output
    ET.parse(tmp_path / "obj.urdf")  # a "--" inside a comment would make this raise


def test_a_formula_as_dataset_name_is_not_a_formula_in_the_csv(tmp_path):
    root = tmp_path / "root"
    shutil.copytree(SAMPLE, root / "=HYPERLINK(evil)")
    shutil.copytree(SAMPLE, root / "+plus")
    r = run("batch", root, "-o", tmp_path / "res", "-q", "--jobs", "1", "--no-evaluate")
    assert r.exit_code == 0, r.output
    with open(tmp_path / "res" / "summary.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    names = sorted(row["name"] for row in rows)
    assert names == ["'+plus", "'=HYPERLINK(evil)"]
    assert all(not row["output"].startswith(("=", "+", "-", "@")) for row in rows)
    summary = json.loads((tmp_path / "res" / "summary.json").read_text())
    assert sorted(d["name"] for d in summary["datasets"]) == ["+plus", "=HYPERLINK(evil)"]  # JSON keeps the name


def test_a_views_file_of_another_version_of_cloud_comment(cap, tmp_path):
    assert run("carve", cap, "-o", tmp_path / "c.ply").exit_code == 0
    data = (tmp_path / "c.ply").read_bytes().replace(b'"format":"shapesil.cloud/1"', b'"format":"shapesil.cloud/7"')
    (tmp_path / "new.ply").write_bytes(data)
    failed(run("fit", tmp_path / "new.ply", "-o", tmp_path / "s.json"), "newer than this shapesil reads")


# --- a sweep of wrong files and arguments through every command --------------------------------

SWEEP = [
    "calibrate intrinsics nope/x.png --board 9x6 --square 25mm -o c.json",
    "calibrate intrinsics cap/images --board 9x6 --square 25mm -o c.json",
    "calibrate intrinsics cap/images --board 9x6 --square 25 -o c.json",
    "calibrate handeye --camera empty.json --poses empty.json cap/images -o h.json",
    "calibrate handeye --camera cap/views.json --poses cap/views.json -o h.json",
    "export cap/truth.json -o x.stl",
    "export empty.json -o x.stl",
    "export cap/views.json -o x.zip",
    "export cap/truth.json -o cap",
    "batch cap/views.json -o res",
    "batch nope -o res",
    "batch d -o res",
    "report cap/views.json -o rep",
    "report d -o rep",
    "report cap -o rep",
    "segment empty.json -o s",
    "segment cap/truth.json -o s",
    "segment g.ply -o s",
    "carve noel.ply -o c.ply",
    "carve cap -o d",
    "carve cap -o cap/images/view_00.png --overwrite",
    "fit noel.ply -o f.json",
    "fit g.ply -o f.json",
    "fit cap/views.json -o f.json",
    "fit d -o f.json",
    "reconstruct d -o r",
    "reconstruct empty.json -o r",
    "reconstruct cap -o r --points 5",
    "reconstruct cap -o r --config empty.json",
    "reconstruct cap -o r --config d",
    "reconstruct cap -o r --segment-method sharp",
    "simulate cap/views.json -o sim",
    "simulate empty.json -o sim",
    "simulate d -o sim",
    "evaluate cap/views.json --truth cap/truth.json",
    "evaluate cap/truth.json --truth cap/views.json",
    "capture --from-dir nope -o cc",
    "capture --from-dir d -o cc",
    "capture --from-dir cap -o cc",
    "sim-hardware empty.json -o sh",
    "sim-hardware cap/views.json -o sh",
]


@pytest.mark.parametrize("args", SWEEP)
def test_a_sweep_of_wrong_inputs_ends_in_one_line_and_writes_nothing(args, tmp_path, monkeypatch):
    shutil.copytree(SAMPLE, tmp_path / "cap")
    (tmp_path / "empty.json").write_text("{}")
    (tmp_path / "g.ply").write_text("garbage")
    (tmp_path / "noel.ply").write_text("ply\nformat ascii 1.0\nend_header\n")
    (tmp_path / "d").mkdir()
    before = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    monkeypatch.chdir(tmp_path)
    r = CliRunner().invoke(cli, args.split())
    assert r.exit_code in (1, 2), r.output
    assert "Traceback" not in r.output
    lines = [x for x in r.output.splitlines() if x.strip()]
    assert lines[-1].startswith("Error:") and len(lines[-1]) < 400, r.output
    assert sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*")) == before
