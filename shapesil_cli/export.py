"""shapesil export superquadric.json -o FILE"""

from __future__ import annotations

from pathlib import Path

import click

from stages.export import DEFAULT_DENSITY, DEFAULT_RESOLUTION, FORMATS, MAX_RESOLUTION, run_export
from stages.formats.fileformats import dumps

from .options import log, output_option, overwrite_option, shapesil_command


@shapesil_command("export")
@click.argument("superquadric", type=click.Path(dir_okay=False))
@output_option("Output file; the extension picks the format: .ply .stl .obj .glb (mesh) or .urdf.")
@click.option("--resolution", type=click.IntRange(8, MAX_RESOLUTION), default=DEFAULT_RESOLUTION, show_default=True,
              help="Mesh segments around the z axis (latitude uses half as many).")
@click.option("--frame", type=click.Choice(["world", "object"]), default="world", show_default=True,
              help="world: the mesh sits where the object was seen; object: centred, axes along a1, a2, a3.")
@click.option("--mass", type=click.FloatRange(min=0, min_open=True), help="URDF only: mass in kg.")
@click.option("--density", type=click.FloatRange(min=0, min_open=True),
              help=f"URDF only: density in kg/m^3 [default: {DEFAULT_DENSITY:g}, water, if no --mass].")
@click.option("--units", help="Length unit of .ply/.stl/.obj output (m, cm, mm, ...) [default: the superquadric's].")
@click.option("--name", help="URDF robot and link name [default: the output file's stem].")
@click.option("--json", "as_json", is_flag=True, help="Print a JSON summary (volumes, mass, inertia) instead of the paths.")
@overwrite_option
def export(superquadric, output, resolution, frame, mass, density, units, name, as_json, overwrite):
    """Export SUPERQUADRIC (a superquadric.json) as a watertight mesh or a URDF.

    Meshes keep the superquadric's length unit (or --units); .glb and .urdf are in
    metres. A URDF gets one link whose visual and collision geometry is the mesh
    (written beside it as <name>_mesh.stl) and whose inertia is the superquadric's
    closed-form tensor for --mass or --density. Prints the files written.

    Several parts: the mesh is their union (one watertight surface); a URDF's
    visual geometry is that union, its collision geometry one mesh per part
    (<name>_part<k>.stl), its inertia the union's; --frame object is the
    largest part's frame.

    \b
    Examples:
      shapesil export out/superquadric.json -o object.stl
      shapesil export out/superquadric.json -o object.urdf --mass 0.35
    """
    ext = Path(output).suffix.lower()
    if ext not in FORMATS:
        raise click.BadParameter(f"unknown format {ext or '(no extension)'!r}; use one of {', '.join(FORMATS)}",
                                 param_hint="'-o' / '--output'")
    if ext != ".urdf":
        for flag, value in (("--mass", mass), ("--density", density), ("--name", name)):
            if value is not None:
                raise click.BadParameter(f"applies to .urdf output only, not {ext}", param_hint=f"'{flag}'")
    if mass is not None and density is not None:
        raise click.BadParameter("give --mass or --density, not both", param_hint="'--mass' / '--density'")
    if units is not None and ext in (".glb", ".urdf"):
        raise click.BadParameter(f"{ext} files are always in metres", param_hint="'--units'")
    if ext == ".urdf" and mass is None and density is None:
        log.info("no --mass or --density: using density %g kg/m^3 (water)", DEFAULT_DENSITY)
    summary = run_export(superquadric, output, resolution, frame, mass, density, units, name, overwrite)
    log.info("mesh: %d vertices, %d faces, volume %.6g %s^3 (%s %.6g, %+.2f%%)",
             summary["vertices"], summary["faces"], summary["mesh_volume"], summary["units"],
             f"the union of {summary['parts']} parts" if "parts" in summary else "closed form",
             summary["volume"], 100 * summary["mesh_volume_error"])
    if "mass" in summary:
        log.info("mass %.6g kg, density %.6g kg/m^3", summary["mass"], summary["density"])
    if as_json:
        click.echo(dumps(summary), nl=False)
    else:
        for f in summary["files"]:
            click.echo(f)
