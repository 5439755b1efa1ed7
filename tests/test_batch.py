"""shapesil batch: discovery, parallel runs, failure isolation, incremental reruns,
summaries, Dask, and the batch report."""

from __future__ import annotations

import csv
import json
import shutil

import cv2
import pytest
from click.testing import CliRunner

from shapesil_cli.main import cli
from stages import batch as bt
from stages.report import THUMB_WIDTH
from stages.sim.simulate import orthogonal_views, scene_from_dict, simulate_capture

W, H = 320, 240
OBJECTS = {
    "lab/box": {"type": "box", "size": [0.5, 0.4, 0.7], "pose": {"euler_zyz_deg": [20, 30, 0], "position": [0.02, 0, 0]}},
    "lab/cylinder": {"type": "cylinder", "radius": 0.25, "height": 0.7, "pose": {"euler_zyz_deg": [0, 40, 10]}},
    "sq": {"type": "superquadric", "params": {"a1": 0.3, "a2": 0.2, "a3": 0.4, "e1": 0.5, "e2": 0.7,
                                              "phi": 0.4, "theta": 1.1, "psi": -0.6, "px": 0.05, "py": -0.02, "pz": 0.03}},
}


def scene(obj):
    return {"format": "shapesil.scene/1", "units": "m", "object": obj,
            "camera": {"width": W, "height": H, "fov_deg": 50}, "views": orthogonal_views(2.5)}


@pytest.fixture(scope="module")
def captures(tmp_path_factory):
    src = tmp_path_factory.mktemp("captures")
    for name, obj in OBJECTS.items():
        simulate_capture(scene_from_dict(scene(obj)), src / name)
    return src


@pytest.fixture
def root(captures, tmp_path):
    r = tmp_path / "root"
    shutil.copytree(captures, r)
    return r


def add_bad(root):
    """Two broken captures: malformed views.json, and a silhouette that is missing."""
    shutil.copytree(root / "sq", root / "broken" / "json")
    (root / "broken" / "json" / "views.json").write_text("{ nope")
    shutil.copytree(root / "sq", root / "broken" / "nosil")
    (root / "broken" / "nosil" / "silhouettes" / "view_01.png").unlink()


def read_csv(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_discover_skips_results_hidden_and_capture_subfolders(root, captures):
    (root / ".hidden").mkdir()
    shutil.copytree(captures / "sq", root / ".hidden" / "cap")
    shutil.copytree(captures / "sq", root / "sq" / "images" / "nested")  # inside a capture: not a dataset
    results = root / "results"
    shutil.copytree(captures / "sq", results / "sq")  # results inside ROOT are not inputs
    found = bt.discover(root, results)
    assert [d.name for d in found] == ["lab/box", "lab/cylinder", "sq"]
    assert all(d.truth is not None and d.truth.name == "truth.json" for d in found)


@pytest.mark.slow
def test_batch_parallel_failures_summary_and_incremental(root, tmp_path):
    add_bad(root)
    results = tmp_path / "results"
    runner = CliRunner()
    res = runner.invoke(cli, ["batch", str(root), "-o", str(results), "--jobs", "2"])
    assert res.exit_code == 1, res.output
    assert res.stdout.strip() == str(results / "summary.json")
    assert "Error: 2 of 5 datasets failed (listed in" in res.stderr
    assert "5 datasets found" in res.stderr and "5/5  ok 3  failed 2  skipped 0" in res.stderr
    assert "ETA" in res.stderr and "/s" in res.stderr
    assert "iou" in res.stderr and "median" in res.stderr  # aggregate statistics at the end

    # failures are logged in their own folder and listed first in the summary
    log = (results / "broken" / "json" / "error.log").read_text()
    assert "views.json: malformed JSON" in log
    assert "view_01.png: no such file" in (results / "broken" / "nosil" / "error.log").read_text()
    assert not (results / "broken" / "json" / "superquadric.json").exists()
    rows = read_csv(results / "summary.csv")
    assert [r["name"] for r in rows] == ["broken/json", "broken/nosil", "lab/box", "lab/cylinder", "sq"]
    assert [r["status"] for r in rows] == ["failed", "failed", "ok", "ok", "ok"]
    assert rows[0]["log"] == "broken/json/error.log" and "malformed JSON" in rows[0]["error"]
    summary = bt.read_summary(results / "summary.json")
    assert summary["counts"] == {"total": 5, "ok": 3, "failed": 2, "skipped": 0}
    for r in summary["datasets"][2:]:
        assert set(r["params"]) == set(bt.PARAM_NAMES) and r["volume"] > 0
        assert r["evaluation"]["iou"] >= 0.85, r["name"]
        assert r["evaluation"]["centre_error_relative"] <= 0.05, r["name"]
        assert r["fit"]["mean_view_iou"] > 0.9 and r["fit"]["iterations"] > 0
        assert all(r["times"][k] >= 0 for k in ("carve", "fit", "refine", "evaluate", "total"))
        assert (results / r["name"] / "superquadric.json").is_file() and (results / r["name"] / "cloud.ply").is_file()
        ev = json.loads((results / r["name"] / "evaluation.json").read_text())
        assert ev["iou"] == pytest.approx(r["evaluation"]["iou"])
    assert summary["aggregate"]["iou"]["n"] == 3
    assert summary["aggregate"]["iou"]["min"] == pytest.approx(min(r["evaluation"]["iou"] for r in summary["datasets"][2:]))
    assert float(rows[2]["a1"]) == pytest.approx(summary["datasets"][2]["params"]["a1"])

    # unchanged: all successful ones skipped, failures retried (and fail again); -q silences progress
    res = runner.invoke(cli, ["batch", str(root), "-o", str(results), "-q"])
    assert res.exit_code == 1
    assert res.stderr.strip().splitlines() == [f"Error: 2 of 5 datasets failed (listed in {results / 'summary.csv'})"]
    s2 = bt.read_summary(results / "summary.json")
    assert s2["counts"]["skipped"] == 3
    assert [r["params"] for r in s2["datasets"][2:]] == [r["params"] for r in summary["datasets"][2:]]

    # fix one failure, change one silhouette's content: only those two run
    (root / "broken" / "json" / "views.json").write_text((root / "sq" / "views.json").read_text())
    sil = root / "lab" / "box" / "silhouettes" / "view_00.png"
    m = cv2.imread(str(sil), cv2.IMREAD_UNCHANGED)
    m[0, 0] = 255 - m[0, 0]
    cv2.imwrite(str(sil), m)
    res = runner.invoke(cli, ["batch", str(root), "-o", str(results), "--jobs", "1"])
    assert res.exit_code == 1
    assert "5 datasets: 4 ok (2 skipped, unchanged), 1 failed; 3 run" in res.stderr
    s3 = {r["name"]: r for r in bt.read_summary(results / "summary.json")["datasets"]}
    assert s3["broken/json"]["status"] == "ok" and not s3["broken/json"]["skipped"]
    assert not (results / "broken" / "json" / "error.log").exists()
    assert not s3["lab/box"]["skipped"] and s3["sq"]["skipped"] and s3["lab/cylinder"]["skipped"]

    # changed options rerun everything; --force too
    shutil.rmtree(root / "broken" / "nosil")
    res = runner.invoke(cli, ["batch", str(root), "-o", str(results), "--no-refine", "--jobs", "1", "--json"])
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    assert out["counts"] == {"total": 4, "ok": 4, "failed": 0, "skipped": 0}
    doc = json.loads((results / "sq" / "superquadric.json").read_text())
    assert doc["fit"]["options"]["do_refine"] is False
    res = runner.invoke(cli, ["batch", str(root), "-o", str(results), "--no-refine", "--force", "--json", "-j", "1"])
    assert json.loads(res.stdout)["counts"]["skipped"] == 0
    res = runner.invoke(cli, ["batch", str(root), "-o", str(results), "--no-refine", "--json", "-j", "1"])
    assert json.loads(res.stdout)["counts"]["skipped"] == 4


@pytest.mark.slow
def test_batch_on_dask_local_cluster(root, tmp_path):
    import distributed  # the optional extra shapesil[dask]: make test installs it, so this never skips
    add_bad(root)
    results = tmp_path / "results"
    with distributed.LocalCluster(n_workers=1, threads_per_worker=2, processes=False, protocol="tcp",
                                  host="127.0.0.1", dashboard_address=None) as cluster:
        assert cluster.scheduler_address.startswith("tcp://127.0.0.1:")
        res = CliRunner().invoke(cli, ["batch", str(root), "-o", str(results), "--scheduler", cluster.scheduler_address])
    assert res.exit_code == 1, res.output
    assert "Error: 2 of 5 datasets failed" in res.stderr and "5/5  ok 3  failed 2" in res.stderr
    summary = bt.read_summary(results / "summary.json")
    assert summary["run"]["scheduler"] == cluster.scheduler_address
    assert [r["status"] for r in summary["datasets"]] == ["failed", "failed", "ok", "ok", "ok"]
    assert "malformed JSON" in (results / "broken" / "json" / "error.log").read_text()
    assert all(r["evaluation"]["iou"] >= 0.85 for r in summary["datasets"][2:])


@pytest.mark.slow  # waits for the 10 s connection timeout
def test_batch_unreachable_scheduler_is_a_clear_error(root, tmp_path):
    import socket

    import distributed  # noqa: F401  (installed by make test)

    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    res = CliRunner().invoke(cli, ["batch", str(root), "-o", str(tmp_path / "r"), "--scheduler", f"tcp://127.0.0.1:{port}"])
    assert res.exit_code == 1
    assert f"tcp://127.0.0.1:{port}: cannot connect to the Dask scheduler" in res.stderr
    assert "Traceback" not in res.output


@pytest.mark.parametrize("args,code,message", [
    (["--scheduler", "localhost:8786"], 2, "expected an address like tcp://HOST:PORT"),
    (["--jobs", "0"], 2, "--jobs"),
    (["--jobs", "2", "--scheduler", "tcp://127.0.0.1:1"], 2, "--jobs does not apply with --scheduler"),
])
def test_batch_bad_usage(root, tmp_path, args, code, message):
    res = CliRunner().invoke(cli, ["batch", str(root), "-o", str(tmp_path / "r")] + args)
    assert res.exit_code == code and message in res.stderr
    assert not (tmp_path / "r").exists()


def test_help_has_examples():
    res = CliRunner().invoke(cli, ["batch", "--help"])
    assert res.exit_code == 0 and "shapesil batch captures/ -o results/ --jobs 2" in res.output
    assert "--scheduler tcp://" in res.output


def test_batch_bad_input(root, tmp_path):
    runner = CliRunner()
    res = runner.invoke(cli, ["batch", str(tmp_path / "none"), "-o", str(tmp_path / "r")])
    assert res.exit_code == 1 and "none: no such folder" in res.stderr
    (tmp_path / "empty").mkdir()
    res = runner.invoke(cli, ["batch", str(tmp_path / "empty"), "-o", str(tmp_path / "r")])
    assert res.exit_code == 1 and "no captures found (folders with a views.json)" in res.stderr
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "thesis.tex").write_text("mine")
    res = runner.invoke(cli, ["batch", str(root), "-o", str(foreign)])
    assert res.exit_code == 1 and "is not a shapesil batch results folder (use --overwrite" in res.stderr
    assert sorted(p.name for p in foreign.iterdir()) == ["thesis.tex"]
    res = runner.invoke(cli, ["batch", str(root), "-o", str(root / "sq")])
    assert res.exit_code == 1 and "is a capture folder" in res.stderr
    assert not (tmp_path / "r").exists()


@pytest.mark.slow
def test_batch_report_index(root, tmp_path):
    add_bad(root)
    results = tmp_path / "results"
    res = CliRunner().invoke(cli, ["batch", str(root), "-o", str(results), "-q", "-j", "1"])
    assert res.exit_code == 1
    out = tmp_path / "report"
    res = CliRunner().invoke(cli, ["report", str(results), "-o", str(out), "-q"])
    assert res.exit_code == 0, res.output
    assert res.stdout.strip() == str(out / "index.html")
    page = (out / "index.html").read_text()
    body = page[page.index("<tbody>"):]
    order = [body.index(n) for n in ("broken/json", "broken/nosil", "lab/box", "lab/cylinder", ">sq<")]
    assert order == sorted(order)  # failures first, then by name
    assert body.count('<tr class="failed">') == 2 and body.count('<tr class="ok">') == 3
    assert 'class="sortable"' in page and "addEventListener('click'" in page
    thumbs = sorted((out / "thumbs").glob("*.png"))
    assert len(thumbs) == 3
    for t in thumbs:
        img = cv2.imread(str(t))
        assert img.shape == (round(H * THUMB_WIDTH / W), THUMB_WIDTH, 3)
    hist = cv2.imread(str(out / "histograms.png"))
    assert hist is not None and hist.shape[1] <= 1200  # histograms three to a row
    for name in ("lab_box", "lab_cylinder", "sq"):
        sub = out / "datasets" / name
        assert (sub / "index.html").is_file() and (sub / "cloud.png").is_file()
        assert len(list((sub / "views").glob("*.png"))) == 3
        assert "Evaluation against the truth" in (sub / "index.html").read_text()
    assert "malformed JSON" in page and "../results/broken/json/error.log" in page
    # without the per-dataset pages: the table and histograms only, drawn in this process
    res = CliRunner().invoke(cli, ["report", str(results), "-o", str(tmp_path / "quick"), "--no-pages", "-j", "1"])
    assert res.exit_code == 0, res.output
    assert sorted(p.name for p in (tmp_path / "quick").iterdir()) == [".shapesil-output.json", "histograms.png", "index.html"]
    assert (tmp_path / "quick" / "index.html").read_text().count("<tr class=") == 5


def test_batch_segments_images_only_capture_and_report_finds_its_views(root, tmp_path):
    cap = tmp_path / "imgs" / "only"
    shutil.copytree(root / "sq", cap)
    doc = json.loads((cap / "views.json").read_text())
    for v in doc["views"]:
        del v["silhouette"]
    (cap / "views.json").write_text(json.dumps(doc))
    shutil.rmtree(cap / "silhouettes")
    results = tmp_path / "results"
    res = CliRunner().invoke(cli, ["batch", str(tmp_path / "imgs"), "-o", str(results), "-q", "-j", "1"])
    assert res.exit_code == 0, res.output
    out = results / "only"
    assert len(list((out / "silhouettes").glob("*.png"))) == 3  # segmented by reconstruct, kept with the result
    row = bt.read_summary(results / "summary.json")["datasets"][0]
    assert row["status"] == "ok" and row["evaluation"]["iou"] >= 0.9
    assert not list(cap.glob("silhouettes"))  # the inputs are untouched
    res = CliRunner().invoke(cli, ["report", str(out), "-o", str(tmp_path / "page"), "-q"])
    assert res.exit_code == 0, res.output
    assert len(list((tmp_path / "page" / "views").glob("*.png"))) == 3


def test_rows_aggregates_and_index_of_multi_part_results():
    """Issue 19: a dataset described by several parts: its row counts them (params: the largest
    part's), the aggregates and the CSV take it, and the HTML index shows a parts column."""
    import numpy as np

    from stages.evaluate import evaluate_params
    from stages.formats.superquadric_file import superquadric_document
    from stages.geometry.solids import SuperquadricSolid, Union
    from stages.report import batch_index_html

    X = np.array([[0.03, 0.03, 0.04, 0.1, 1.0, 0, 0, 0, 0, 0, 0.04],
                  [0.014, 0.004, 0.012, 0.1, 0.1, 0, 0, 0, 0.042, 0, 0.04]])
    doc = superquadric_document(X, fit={"warnings": []}, quality={"mean_view_iou": 0.98})
    evaluation = evaluate_params(X, Union([SuperquadricSolid(x) for x in X]), 100_000)
    assert evaluation["parameters"] is None
    rows = [bt._rowify("mug", "ok", "mug", "mug/views.json", None, doc, evaluation, {"total": 1.0}),
            bt._rowify("box", "ok", "box", "box/views.json", None, superquadric_document(X[0]),
                       evaluate_params(X[0], SuperquadricSolid(X[0]), 100_000), {"total": 1.0})]
    assert rows[0]["parts"] == 2 and rows[1]["parts"] == 1
    assert rows[0]["params"]["a1"] == X[0, 0]                     # the largest part's
    assert rows[0]["evaluation"]["rotation_error_deg"] is None and rows[1]["evaluation"]["rotation_error_deg"] is not None
    agg = bt.aggregate({"iou": [r["evaluation"]["iou"] for r in rows],
                        "rotation_error_deg": [r["evaluation"]["rotation_error_deg"] for r in rows]})
    assert agg["iou"]["n"] == 2 and agg["rotation_error_deg"]["n"] == 1
    line = next(csv.reader([bt._csv_line(rows[0])]))
    assert line[bt.CSV_COLUMNS.index("parts")] == "2"
    page = batch_index_html({"counts": {"ok": 2}, "aggregate": agg}, [{"row": r} for r in rows], None, "t")
    head = page[page.index("<thead>"):page.index("</thead>")]
    assert "<th>parts</th>" in head
    cells = [row.split("</td>") for row in page.split("<tr")[1:] if "mug" in row][0]
    assert cells[5].endswith(">2")                                   # the parts column, after warnings
