"""Rebuild docs/img/report-3d.png (the picture of the report's 3D view) from the sample capture.

    .venv/bin/python docs/img/make_report_3d_picture.py [WORK_DIR] [PNG]    (or: make docs-view3d)

Runs `shapesil reconstruct`, `shapesil grasp` (on the table z = 0) and `shapesil
report` on sample_data/box in WORK_DIR (default: a temporary folder), opens the page
from the file in the system's headless Chromium (Playwright's Python package drives
it; WebGL on SwiftShader, as the tests do) and screenshots the 3D panel.
"""

import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless=new", "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync", "--no-first-run"]


def sample_report(work):
    """Reconstruct, grasp and report the sample capture in ``work``; returns the page's path."""
    exe = str(Path(sys.executable).with_name("shapesil"))
    run, rep = Path(work) / "run", Path(work) / "report"

    def sh(*args):
        subprocess.run([exe, *args, "-q"], check=True, stdout=subprocess.DEVNULL)

    sh("reconstruct", str(ROOT / "sample_data" / "box"), "-o", str(run), "--overwrite")
    sh("grasp", str(run / "superquadric.json"), "-o", str(run / "grasps.json"), "--support-plane", "0,0,1,0",
       "--overwrite")
    sh("report", str(run), "-o", str(rep), "--overwrite")
    return rep / "index.html"


def shoot(page_path, png, pick=0):
    """Screenshot the 3D panel of ``page_path`` into ``png``, grasp ``pick`` picked (None: none)."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        page = browser.new_page(viewport={"width": 1280, "height": 900})
        page.goto(Path(page_path).resolve().as_uri())
        page.wait_for_selector("div.view3d[data-ready='1']", timeout=60000)
        if pick is not None and page.locator("ol.v3-grasps li").count() > pick:
            page.locator("ol.v3-grasps li").nth(pick).click()
            page.wait_for_timeout(300)
        page.locator("div.view3d").screenshot(path=str(png))
        browser.close()


def main():
    work = Path(sys.argv[1]) if len(sys.argv) > 1 else None
    png = Path(sys.argv[2]) if len(sys.argv) > 2 else ROOT / "docs" / "img" / "report-3d.png"
    if work is None:
        with tempfile.TemporaryDirectory() as tmp:
            shoot(sample_report(tmp), png)
    else:
        work.mkdir(parents=True, exist_ok=True)
        shoot(sample_report(work), png)
    print(png)


if __name__ == "__main__":
    main()
