"""Nothing lost: every command refuses an output that is or holds one of its inputs,
``--overwrite`` replaces only what the command itself writes, view names never
escape the output folder, and a failed run leaves nothing behind."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path

import pytest
from click.testing import CliRunner

from shapesil_cli.main import cli
from stages.formats.fileformats import MANIFEST_NAME, read_json, read_manifest

PROJECT = Path(__file__).resolve().parents[1]
SAMPLE = PROJECT / "sample_data" / "box"


def run(*args):
    return CliRunner().invoke(cli, [str(a) for a in args])


def tree(folder):
    """{relative path: sha256} of every file under ``folder``."""
    folder = Path(folder)
    return {p.relative_to(folder).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def failed(r, *needles):
    assert r.exit_code == 1, r.output
    assert "Traceback" not in r.output
    lines = [x for x in r.output.splitlines() if x.strip()]
    assert lines[-1].startswith("Error:"), r.output
    for n in needles:
        assert n in r.output, (n, r.output)


@pytest.fixture
def cap(tmp_path):
    dst = tmp_path / "p" / "cap"
    shutil.copytree(SAMPLE, dst)
    return dst


# --- an output that is or holds an input ----------------------------------------------------

def test_reconstruct_into_its_own_capture_is_refused(cap):
    before = tree(cap)
    failed(run("reconstruct", cap, "-o", cap, "--overwrite"), "holds an input of this command")
    assert tree(cap) == before


def test_reconstruct_into_the_folder_above_the_capture_is_refused(cap):
    (cap.parent / "unrelated.txt").write_text("keep me")
    before = tree(cap.parent)
    failed(run("reconstruct", cap, "-o", cap.parent, "--overwrite"), "holds an input of this command")
    assert tree(cap.parent) == before


def test_reconstruct_relative_parent_into_dot_is_refused(cap, monkeypatch):
    monkeypatch.chdir(cap / "images")
    before = tree(cap)
    failed(run("reconstruct", "../", "-o", ".", "--overwrite"), "holds an input")
    assert tree(cap) == before


def test_carve_onto_its_views_file_is_refused(cap):
    before = tree(cap)
    failed(run("carve", cap / "views.json", "-o", cap / "views.json", "--overwrite"),
           "is an input of this command")
    assert tree(cap) == before


def test_report_simulate_and_capture_from_dir_refuse_their_inputs(cap, tmp_path):
    r = run("reconstruct", cap, "-o", tmp_path / "run")
    assert r.exit_code == 0, r.output
    before = tree(tmp_path / "run")
    failed(run("report", tmp_path / "run", "-o", tmp_path / "run", "--overwrite"), "holds an input")
    assert tree(tmp_path / "run") == before
    scene = tmp_path / "scenes" / "s.json"
    scene.parent.mkdir()
    shutil.copy(PROJECT / "sample_data" / "box.scene.json", scene)
    failed(run("simulate", scene, "-o", scene.parent, "--overwrite"), "holds an input")
    assert sorted(os.listdir(scene.parent)) == ["s.json"]
    before = tree(cap)
    failed(run("capture", "--from-dir", cap / "images", "-o", cap / "images" / "sub", "--kind", "poses"),
           "lies inside the input folder")
    assert tree(cap) == before


def test_fit_and_evaluate_refuse_their_inputs(cap, tmp_path):
    assert run("carve", cap, "-o", tmp_path / "c.ply").exit_code == 0
    before = (tmp_path / "c.ply").read_bytes()
    failed(run("fit", tmp_path / "c.ply", "-o", tmp_path / "c.ply", "--overwrite"), "is an input")
    assert (tmp_path / "c.ply").read_bytes() == before
    assert run("fit", tmp_path / "c.ply", "-o", tmp_path / "s.json").exit_code == 0
    failed(run("evaluate", tmp_path / "s.json", "--truth", cap / "truth.json", "-o", cap / "truth.json",
               "--overwrite"), "is an input")
    assert json.loads((cap / "truth.json").read_text())["format"] == "shapesil.truth/1"


# --- --overwrite replaces only what the command wrote ------------------------------------------

def test_the_readme_pipeline_keeps_the_thesis_fit(cap, tmp_path):
    """carve, fit (thesis), fit --views, then reconstruct into the same folder: the
    reconstruct replaces its own files and leaves thesis.json alone."""
    out = tmp_path / "out"
    assert run("carve", cap, "-o", out / "cloud.ply").exit_code == 0
    assert run("fit", out / "cloud.ply", "-o", out / "thesis.json").exit_code == 0
    assert run("fit", out / "cloud.ply", "--views", cap, "-o", out / "superquadric.json").exit_code == 0
    thesis = (out / "thesis.json").read_bytes()
    (out / "notes.txt").write_text("my notes")
    r = run("reconstruct", cap, "-o", out, "--overwrite")
    assert r.exit_code == 0, r.output
    assert (out / "thesis.json").read_bytes() == thesis and (out / "notes.txt").read_text() == "my notes"
    assert read_manifest(out) == {"reconstruct": ["cloud.ply", "superquadric.json"]}
    read_json(out / MANIFEST_NAME, "output")  # the manifest is a valid shapesil.output/1 file


def test_overwrite_keeps_other_commands_files_and_drops_only_its_own_stale_ones(cap, tmp_path):
    seg = tmp_path / "seg"
    assert run("segment", cap, "-o", seg, "-q").exit_code == 0
    (seg / "mine.txt").write_text("user file")
    assert run("reconstruct", seg, "-o", seg / "run", "-q").exit_code == 0
    # a second segment run with a renamed view: the old view's mask was segment's own, so it goes
    doc = json.loads((cap / "views.json").read_text())
    doc["views"][0]["name"] = "renamed"
    (cap / "views.json").write_text(json.dumps(doc))
    assert run("segment", cap, "-o", seg, "--overwrite", "-q").exit_code == 0
    names = sorted(os.listdir(seg))
    assert "renamed.png" in names and "view_00.png" not in names
    assert (seg / "mine.txt").read_text() == "user file" and (seg / "run" / "superquadric.json").is_file()


def test_a_folder_of_someone_elses_files_is_never_written_into(cap, tmp_path):
    docs = tmp_path / "Documents"
    docs.mkdir()
    (docs / "thesis.docx").write_text("years of work")
    # the first answer is the last: no hint to --overwrite that --overwrite would then refuse
    r = run("reconstruct", cap, "-o", docs)
    failed(r, "holds files shapesil did not write (thesis.docx); choose a new or empty folder")
    assert "--overwrite" not in r.output
    failed(run("reconstruct", cap, "-o", docs, "--overwrite"), "holds files shapesil did not write")
    assert sorted(os.listdir(docs)) == ["thesis.docx"]
    empty = tmp_path / "empty"
    empty.mkdir()
    assert run("reconstruct", cap, "-o", empty, "-q").exit_code == 0  # an empty folder is fine


def test_a_namesake_shapesil_did_not_write_is_not_replaced(cap, tmp_path):
    out = tmp_path / "out"
    assert run("reconstruct", cap, "-o", out, "-q").exit_code == 0
    (out / MANIFEST_NAME).unlink()
    (out / "cloud.ply").write_text("my own cloud, not a PLY")  # same name, not shapesil's
    before = tree(out)
    failed(run("reconstruct", cap, "-o", out, "--overwrite"), "would replace cloud.ply, which shapesil did not write")
    assert tree(out) == before


# --- names that are paths ------------------------------------------------------------------------

def test_view_names_never_escape_the_output_folder(tmp_path):
    scene = json.loads((PROJECT / "sample_data" / "box.scene.json").read_text())
    for v, name in zip(scene["views"], ["../../escaped", "/abs/x", "ok"]):
        v["name"] = name
    scene["camera"] = {"width": 160, "height": 120, "fov_deg": 50}
    (tmp_path / "s.json").write_text(json.dumps(scene))
    r = run("simulate", tmp_path / "s.json", "-o", tmp_path / "a" / "b" / "sim", "-q")
    assert r.exit_code == 0, r.output
    written = set(tree(tmp_path))
    assert all(p.startswith(("s.json", "a/b/sim/")) for p in written), written
    assert "a/b/sim/images/escaped.png" in written and "a/b/sim/silhouettes/abs_x.png" in written
    # reconstruct's segment step names its silhouettes the same way
    doc = json.loads((tmp_path / "a" / "b" / "sim" / "views.json").read_text())
    for v in doc["views"]:
        del v["silhouette"]
    (tmp_path / "a" / "b" / "sim" / "views.json").write_text(json.dumps(doc))
    r = run("reconstruct", tmp_path / "a" / "b" / "sim", "-o", tmp_path / "a" / "b" / "rec", "-q",
            "--segment-method", "nonblack")
    assert r.exit_code == 0, r.output
    assert all(p.startswith(("s.json", "a/b/sim/", "a/b/rec/")) for p in tree(tmp_path))
    assert (tmp_path / "a" / "b" / "rec" / "silhouettes" / "escaped.png").is_file()


def test_duplicate_view_names_and_unknown_render_values_are_refused(tmp_path):
    scene = json.loads((PROJECT / "sample_data" / "box.scene.json").read_text())
    for v in scene["views"]:
        v["name"] = "same"
    (tmp_path / "dup.json").write_text(json.dumps(scene))
    failed(run("simulate", tmp_path / "dup.json", "-o", tmp_path / "o"), "two views are named 'same'")
    scene = json.loads((PROJECT / "sample_data" / "box.scene.json").read_text())
    scene["render"] = {"style": "bogus"}
    (tmp_path / "bogus.json").write_text(json.dumps(scene))
    failed(run("simulate", tmp_path / "bogus.json", "-o", tmp_path / "o"), "render style 'bogus'")
    scene["render"] = {"styel": "plain"}
    (tmp_path / "typo.json").write_text(json.dumps(scene))
    failed(run("simulate", tmp_path / "typo.json", "-o", tmp_path / "o"), "render has no key 'styel'")
    assert not (tmp_path / "o").exists()


def test_stale_temporaries_of_a_killed_run_are_cleaned(cap, tmp_path):
    dead = 2 ** 22 + 17  # above pid_max's default: no such process
    stale = tmp_path / f".out.tmp-{dead}-abc.tmp"
    stale.mkdir()
    (stale / "cloud.ply").write_text("half")
    assert run("reconstruct", cap, "-o", tmp_path / "out", "-q").exit_code == 0
    assert not stale.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out", "p"]


# --- one overwrite rule, everywhere ------------------------------------------------------------

@pytest.fixture
def rec(cap, tmp_path):
    """A reconstruct output folder (cloud.ply, superquadric.json, its manifest)."""
    out = tmp_path / "rec"
    assert run("reconstruct", cap, "-o", out, "-q", "--no-refine").exit_code == 0
    return out


def test_overwrite_replaces_a_single_file_only_when_shapesil_wrote_it_as_this_commands_kind(rec, tmp_path):
    notes = tmp_path / "notes.txt"
    notes.write_text("my notes")
    failed(run("fit", rec / "cloud.ply", "-o", notes, "--overwrite"),
           "this command writes a superquadric file (.json); a name ending in '.txt' would say otherwise")
    mine = tmp_path / "mine.json"
    mine.write_text('{"mine": true}')
    failed(run("fit", rec / "cloud.ply", "-o", mine, "--overwrite"), "shapesil did not write it")
    assert notes.read_text() == "my notes" and mine.read_text() == '{"mine": true}'
    before = tree(rec)
    failed(run("export", rec / "superquadric.json", "-o", rec / "cloud.ply", "--overwrite"),
           "is a shapesil cloud file, not the mesh file this command writes")
    failed(run("fit", rec / "cloud.ply", "-o", rec / "superquadric.json", "--overwrite"),
           "shapesil reconstruct wrote it (its folder's manifest says so)")
    assert tree(rec) == before
    own = tmp_path / "sq.json"
    assert run("fit", rec / "cloud.ply", "-o", own, "-q").exit_code == 0
    assert run("fit", rec / "cloud.ply", "-o", own, "-q", "--overwrite").exit_code == 0  # its own: replaced


def test_a_folder_another_command_wrote_is_not_this_commands_to_overwrite(rec):
    before = tree(rec)
    r = run("simulate", PROJECT / "sample_data" / "box.scene.json", "-o", rec, "--overwrite")
    failed(r, "holds the output of shapesil reconstruct, which this command (simulate) does not replace")
    r = run("simulate", PROJECT / "sample_data" / "box.scene.json", "-o", rec)
    failed(r, "holds the output of shapesil reconstruct")
    assert "--overwrite" not in r.output.split("Error:")[-1]
    assert tree(rec) == before


def _same_numbers(a, b, rel=1e-12):
    """Two parsed JSON documents equal, floats to ``rel`` (the last bits of a pose's sines differ between
    CPUs' SIMD paths: an AVX-512 machine wrote -0.2588190451025208 for -0.25881904510252074)."""
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(_same_numbers(a[k], b[k], rel) for k in a)
    if isinstance(a, list):
        return isinstance(b, list) and len(a) == len(b) and all(_same_numbers(x, y, rel) for x, y in zip(a, b))
    if isinstance(a, float) or isinstance(b, float):
        return isinstance(a, (int, float)) and isinstance(b, (int, float)) and abs(a - b) <= rel * max(1.0, abs(a))
    return a == b


def test_make_sample_data_rerenders_the_shipped_samples(tmp_path):
    box = tmp_path / "sample_data" / "box"
    shutil.copytree(PROJECT / "sample_data", tmp_path / "sample_data")
    before, views = tree(box), json.loads((box / "views.json").read_text())
    r = run("-q", "simulate", tmp_path / "sample_data" / "box.scene.json", "-o", box, "--overwrite")
    assert r.exit_code == 0, r.output
    after = tree(box)
    # the same render (the images byte for byte) and the same manifest; the poses to the last bits
    assert {k: v for k, v in after.items() if k != "views.json"} == {k: v for k, v in before.items()
                                                                     if k != "views.json"}
    assert after.keys() == before.keys() and _same_numbers(json.loads((box / "views.json").read_text()), views)


def test_after_make_demo_the_first_help_example_is_not_a_dead_end(cap, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert run("-q", "reconstruct", cap, "-o", "out/demo", "--overwrite").exit_code == 0  # make demo
    r = run("reconstruct", cap / "views.json", "-o", "out/")
    failed(r, "use --overwrite")
    r = run("-q", "reconstruct", cap / "views.json", "-o", "out/", "--overwrite")  # the hint works
    assert r.exit_code == 0, r.output
    assert (tmp_path / "out" / "superquadric.json").is_file() and (tmp_path / "out" / "demo" / "cloud.ply").is_file()


def test_batch_output_inside_its_input_is_refused(cap, tmp_path):
    caps = cap.parent
    failed(run("batch", caps, "-o", caps / "results"), "lies inside the input folder")
    failed(run("batch", caps, "-o", caps), "is the folder this batch reads (ROOT)")
    assert not (caps / "results").exists()


# --- killed runs ----------------------------------------------------------------------------------

def _start(args, tmp_path):
    import subprocess
    import sys

    with open(tmp_path / "stderr.txt", "w") as log:  # the child has its own copy of the descriptor
        proc = subprocess.Popen([sys.executable, "-m", "shapesil_cli.main", *map(str, args)],
                                stdout=subprocess.DEVNULL, stderr=log, cwd=tmp_path)
    return proc, tmp_path / "stderr.txt"


@pytest.mark.slow
@pytest.mark.parametrize("how", ["SIGTERM", "SIGKILL"])
def test_a_run_killed_before_it_wrote_its_outputs_leaves_nothing(cap, tmp_path, how):
    import signal

    from polling import wait_until

    out = tmp_path / "out"
    before = sorted(p.name for p in tmp_path.iterdir())
    proc, err = _start(["reconstruct", cap, "-o", out, "--points", "3000000"], tmp_path)
    try:  # a carve of three million points reports its progress: it is busy, nothing written yet
        wait_until(lambda: "carve" in err.read_text() or proc.poll() is not None, timeout_s=120,
                   what="the carve under way")
        assert proc.poll() is None, err.read_text()
        proc.send_signal(getattr(signal, how))
        proc.wait(timeout=60)
    finally:
        proc.kill()
    assert not out.exists()
    left = sorted(p.name for p in tmp_path.iterdir() if p.name != "stderr.txt")
    assert left == before, left  # no output, and no temporary either
    assert "Traceback" not in err.read_text()


@pytest.mark.slow
def test_a_run_killed_after_it_wrote_its_outputs_is_fine(cap, tmp_path):
    import signal

    from polling import wait_until

    out = tmp_path / "out"
    # the grasp planning after reconstruct stands for "work after the outputs": kill reconstruct as soon as
    # its outputs are there; they are complete (renamed into place whole) and every reader takes them
    proc, err = _start(["reconstruct", cap, "-o", out, "--no-refine"], tmp_path)
    try:
        wait_until(lambda: (out / "superquadric.json").exists() or proc.poll() is not None, timeout_s=120,
                   what="the outputs")
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=60)
    finally:
        proc.kill()
    assert read_manifest(out)["reconstruct"] == sorted(["cloud.ply", "superquadric.json"])
    read_json(out / "superquadric.json", "superquadric")
    r = run("evaluate", out / "superquadric.json")
    assert r.exit_code == 0, r.output
    assert run("fit", out / "cloud.ply", "-o", tmp_path / "again.json", "-q").exit_code == 0
