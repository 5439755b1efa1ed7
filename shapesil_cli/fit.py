"""shapesil fit cloud.ply -o superquadric.json [--cloud auto|hull|surface] [--viewpoint X,Y,Z ...] [--views VIEWS_JSON]"""

from __future__ import annotations

import json

import click

from stages.fit import FitOptions
from stages.fit_surface import SurfaceFitOptions
from stages.parts import PartsOptions
from stages.reconstruct import ReconstructOptions, run_fit
from stages.refine import RefineOptions

from .options import Numbers, message_printer, output_option, overwrite_option, shapesil_command, support_plane_option


def print_result(doc):
    """The parameters as one JSON object on stdout: the units, each part's params, the union's volume."""
    click.echo(json.dumps({"units": doc["units"], "parts": [p["params"] for p in doc["parts"]],
                           "volume": doc["volume"]}))


def _viewpoints(ctx, param, values):
    return [list(v) for v in values] or None


@shapesil_command("fit", stages=(FitOptions, SurfaceFitOptions, RefineOptions, PartsOptions))
@click.argument("cloud", type=click.Path())
@output_option("superquadric.json to write.")
@click.option("--viewpoint", "viewpoints", multiple=True, type=Numbers(3, "X,Y,Z"), callback=_viewpoints,
              help="A sensor's origin (the cloud's frame and units; repeatable): the space between it and the "
                   "points is free. Replaces the PLY's 'shapesil viewpoint X Y Z' comments. Surface fit only.")
@support_plane_option("The plane the object stands on (the cloud's frame): n.x + d = 0, the object on the +n "
                      "side; the superquadric rests on it (its lowest point on the plane, which also bounds a "
                      "surface cloud's hidden underside). Overrides the --views file's support_plane.")
@click.option("--views", "views", type=click.Path(), default=None,
              help="views.json whose silhouettes refine the fit (past the thesis).")
@overwrite_option
def fit(cloud, output, viewpoints, support_plane, views, overwrite, fit_options, surface_options, refine_options,
        parts_options):
    """Fit a superquadric to CLOUD (PLY), with the cost its kind of cloud needs.

    A cloud carve wrote (its PLY header says so) gets the thesis's error-rejecting
    cost, made for a visual hull; any other cloud (a depth camera's view, two merged
    views, points on the object's surface) gets the surface fit: distance to the
    surface, an outlier model, the free space between the sensors and the points
    (--viewpoint, or the PLY's viewpoint comments) and the smallest solid that
    agrees with them. --cloud hull|surface overrides the choice, which the output
    records. With --views, refine all 11 parameters against the views'
    silhouettes (the refine options apply then); --parts auto|N then chooses the
    parts on the silhouettes, without --views on the cloud alone (a concave cloud
    is cut into pieces, each fitted by its kind's fit; fit.parts in the output
    says what was tried and why). Prints the parameters as JSON.

    \b
    Examples:
      shapesil fit out/cloud.ply -o out/thesis.json
      shapesil fit out/cloud.ply --views sample_data/box/views.json -o out/superquadric.json
      shapesil fit depth.ply --viewpoint 0.9,0.1,0.6 --support-plane 0,0,1,0 -o object.json
      shapesil fit mug.ply --parts auto -o mug.json
    """
    opt = ReconstructOptions(fit=fit_options, refine=refine_options, parts=parts_options)
    doc = run_fit(cloud, output, views, opt, overwrite, surface=surface_options, viewpoints=viewpoints,
                  support_plane=support_plane, progress=message_printer())
    print_result(doc)
