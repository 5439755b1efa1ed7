"""The README's command blocks run as written (docs tested against the CLI).

Every ```sh block in the README is marked, in an HTML comment just above it, either
``<!-- readme-test: run -->`` (run here, on a copy of the bundled sample data, with
the project's environment on PATH) or ``<!-- readme-test: skip (why) -->`` (it needs
hardware or is the set-up itself). An unmarked block fails this test, so a new one
cannot silently go untested.

The tests run the ``shapesil`` of the Python environment that runs them, so they
also check the package as users install it: ``make test-installed`` (CI) builds a
wheel, installs it into a fresh venv and runs this file there with
``SHAPESIL_EXPECT_INSTALLED=1``, which makes sure the code under test is the
installed copy, not the checkout."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

PROJECT = Path(__file__).resolve().parents[1]
BLOCK = re.compile(r"(?:<!--\s*readme-test:\s*(run|skip)([^>]*)-->\s*\n)?```sh\n(.*?)```", re.S)


def blocks():
    text = (PROJECT / "README.md").read_text()
    return [(m.group(1), (m.group(2) or "").strip(), m.group(3), text[: m.start()].count("\n") + 1)
            for m in BLOCK.finditer(text)]


def test_every_block_is_marked():
    found = blocks()
    assert found, "no sh blocks found in README.md"
    unmarked = [line for mark, _, _, line in found if mark is None]
    assert not unmarked, f"README.md sh blocks at lines {unmarked} lack a <!-- readme-test: run|skip --> mark"
    skipped = [(line, why) for mark, why, _, line in found if mark == "skip"]
    assert all(why.startswith("(") and len(why) > 5 for _, why in skipped), f"a skip needs its reason: {skipped}"
    assert sum(mark == "run" for mark, *_ in found) >= 2


@pytest.mark.slow
@pytest.mark.parametrize("line", [line for mark, _, _, line in blocks() if mark == "run"])
def test_block_runs_as_written(line, tmp_path):
    code = next(c for mark, _, c, ln in blocks() if ln == line)
    shutil.copytree(PROJECT / "sample_data", tmp_path / "sample_data")
    venv = Path(sys.executable).parent.parent
    (tmp_path / ".venv").symlink_to(venv)
    env = {**os.environ, "PATH": f"{venv / 'bin'}{os.pathsep}{os.environ.get('PATH', '')}"}
    r = subprocess.run(["bash", "-euo", "pipefail", "-c", code], cwd=tmp_path, env=env, capture_output=True,
                       text=True, timeout=600)
    assert r.returncode == 0, f"README.md block at line {line} failed:\n{code}\n--- stderr:\n{r.stderr[-3000:]}"
    assert "Traceback" not in r.stderr
    before = sorted(p.relative_to(PROJECT / "sample_data") for p in (PROJECT / "sample_data").rglob("*"))
    after = sorted(p.relative_to(tmp_path / "sample_data") for p in (tmp_path / "sample_data").rglob("*"))
    assert before == after, "a README command wrote into sample_data/"


def _env_bin():
    return Path(sys.executable).parent


def test_the_code_under_test_is_the_installed_package_when_asked():
    import shapesil_cli
    import stages

    if os.environ.get("SHAPESIL_EXPECT_INSTALLED"):
        for module in (stages, shapesil_cli):
            where = Path(module.__file__).resolve().parent
            assert where != PROJECT / module.__name__ and "site-packages" in where.parts, \
                f"{module.__name__} comes from {where}, not from an installed copy"
    for module in (stages, shapesil_cli):  # the files --config and every reader need ship with the package
        root = Path(module.__file__).parent
        assert (root / "formats" / "schemas" / "views.schema.json").is_file() if module is stages else \
            (root / "config.schema.json").is_file()


def test_config_files_round_trip_through_the_shapesil_on_path(tmp_path):
    shapesil = str(_env_bin() / "shapesil")
    shutil.copytree(PROJECT / "sample_data" / "box", tmp_path / "box")

    def sh(*args):
        r = subprocess.run([shapesil, *map(str, args)], cwd=tmp_path, capture_output=True, text=True, timeout=300)
        assert "Traceback" not in r.stderr, r.stderr
        return r

    printed = sh("reconstruct", "--support-plane", "0,0,1,0", "--pose-sigma", "0.3,0.003", "--points", "700",
                 "--print-config")
    assert printed.returncode == 0, printed.stderr
    assert "support_plane = [0.0, 0.0, 1.0, 0.0]" in printed.stdout and "pose_sigma = [0.3, 0.003]" in printed.stdout
    (tmp_path / "rt.toml").write_text(printed.stdout)
    again = sh("--config", "rt.toml", "reconstruct", "--print-config")
    assert again.returncode == 0 and again.stdout == printed.stdout, again.stderr
    r = sh("-q", "--config", "rt.toml", "carve", "box", "-o", "c.ply")
    assert r.returncode == 0, r.stderr
    header = (tmp_path / "c.ply").read_bytes().split(b"end_header")[0].decode()
    assert '"points":700' in header and "element vertex 700" in header
