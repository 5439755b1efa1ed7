"""shapesil carve VIEWS_JSON -o cloud.ply"""

from __future__ import annotations

import click

from stages.carve import CarveOptions, run_carve

from .options import output_option, overwrite_option, progress_printer, shapesil_command, support_plane_option, warn


@shapesil_command("carve", stages=(CarveOptions,))
@click.argument("views", type=click.Path())
@output_option("Point cloud to write (PLY).")
@support_plane_option()
@overwrite_option
def carve(views, output, support_plane, overwrite, carve_options):
    """Carve a surface point cloud from the silhouettes of VIEWS (views.json or its folder).

    The thesis's single-pass analytic shrink of a golden-ratio sphere onto the
    silhouette boundaries; lens distortion and cut-off silhouettes handled. A
    point is cut only when a silhouette misses it by more than --tolerance-px, and
    (with many views) only when more than --misses views agree; with a support
    plane nothing below it is kept. Writes a PLY (x, y, z float, world frame) and
    prints its path.

    \b
    Example:
      shapesil carve sample_data/box/views.json -o out/cloud.ply --points 2000
      shapesil carve cap/views.json -o out/cloud.ply --support-plane 0,0,1,0
    """
    info = run_carve(views, output, carve_options, overwrite, support_plane=support_plane,
                     progress=progress_printer("carve"))
    for w in info.warnings:
        warn(w)
    click.echo(output)
