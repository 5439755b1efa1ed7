"""shapesil reconstruct VIEWS_JSON -o OUT_DIR"""

from __future__ import annotations

import dataclasses

import click

from stages.carve import CarveOptions
from stages.fit import FitOptions
from stages.reconstruct import ReconstructOptions, run_reconstruct
from stages.parts import PartsOptions
from stages.refine import RefineOptions
from stages.segment import SegmentOptions

from .fit import print_result
from .options import output_option, overwrite_option, shapesil_command, step_printer, support_plane_option

# the stages reconstruct runs, in order; batch runs the same
PIPELINE = (SegmentOptions, CarveOptions, FitOptions, RefineOptions, PartsOptions, ReconstructOptions)


@shapesil_command("reconstruct", stages=PIPELINE)
@click.argument("views", type=click.Path())
@output_option("Folder to write cloud.ply and superquadric.json into.")
@support_plane_option()
@overwrite_option
def reconstruct(views, output, support_plane, overwrite, reconstruct_options, **_stages):
    """Carve, fit and refine: VIEWS (views.json or its folder) to a superquadric.

    Writes OUT_DIR/cloud.ply and OUT_DIR/superquadric.json (with the fit
    diagnostics, per-view agreement and every option used), and prints the
    parameters as JSON. An object one superquadric does not describe (a mug, a
    hammer, an L bracket) is described as several parts (--parts auto, the
    default; --parts N forces N, --parts 1 is the thesis's one superquadric).
    Views with images but no silhouettes are segmented first
    (the segment options), and the silhouettes written to OUT_DIR too. With a
    support plane (--support-plane, or views.json's) nothing is carved below it
    and the superquadric rests on it. Steps that take more than a second report
    their progress on stderr (-q silences it).

    \b
    Example:
      shapesil reconstruct sample_data/box/views.json -o out/
      shapesil reconstruct capture/ -o out/ --dilate 2 --points 5000 --no-refine
      shapesil reconstruct capture/ -o out/ --support-plane 0,0,1,0 --pose-sigma 0.3,0.003
      shapesil reconstruct mug/ -o out/ --parts 2
    """
    if support_plane is not None:
        reconstruct_options = dataclasses.replace(reconstruct_options, support_plane=tuple(float(v) for v in support_plane))
    doc = run_reconstruct(views, output, reconstruct_options, overwrite, progress=step_printer())
    print_result(doc)

