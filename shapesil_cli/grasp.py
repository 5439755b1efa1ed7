"""shapesil grasp superquadric.json -o grasps.json"""

from __future__ import annotations

import difflib
import json
from pathlib import Path

import click

from stages.errors import ShapesilError
from stages.formats.gripper_file import PRESETS
from stages.grasp import CONFIDENT, GraspOptions, parse_tcp, run_grasp

from .options import output_option, overwrite_option, shapesil_command, support_plane_option


@shapesil_command("grasp", stages=(GraspOptions,))
@click.argument("superquadric", type=click.Path(dir_okay=False))
@output_option("grasps.json to write (shapesil.grasps/1).")
@support_plane_option("The table, world frame: n.x + d = 0 with the object on the +n side; no part of the gripper "
                      "goes below it [default: the superquadric's views.json support_plane, else none].")
@click.option("--handeye", type=click.Path(dir_okay=False), default=None,
              help="handeye.json: its world_from_base turns each grasp into flange targets (base_from_flange).")
@click.option("--tcp", metavar="X,Y,Z[,A,B,C]", default=None,
              help="The gripper frame in the flange frame (the TCP): lengths in the superquadric's units, angles in "
                   "degrees, R = Rz(A) Ry(B) Rx(C) as KUKA's TOOL_DATA [default: the gripper's flange_from_grasp].")
@click.option("--moveit", type=click.Path(dir_okay=False), default=None,
              help="Also write the grasps as moveit_msgs/Grasp messages in metres (.yaml/.yml: YAML, else JSON).")
@click.option("--moveit-frame", default=None, metavar="FRAME_ID",
              help="frame_id of the MoveIt poses [default: world, or base_link with --handeye].")
@overwrite_option
def grasp(superquadric, output, support_plane, handeye, tcp, moveit, moveit_frame, overwrite, grasp_options):
    """Parallel-jaw grasps for SUPERQUADRIC (a superquadric.json), best first.

    Candidates come from the superquadric itself (antipodal closing lines along
    and between its axes, approaches around them, the depth that clears the palm
    and the table); each is tried under sampled pose, size and friction errors,
    and its quality is the estimated probability that it holds (0.5 and above:
    confident). An object no grasp of the gripper can hold gets no grasp and a
    message saying why. Prints a JSON summary; the grasps go to OUTPUT. The
    gripper frame: z approach, y closing, x = y x z, origin between the pads.

    \b
    Examples:
      shapesil grasp out/superquadric.json -o out/grasps.json --support-plane 0,0,1,0
      shapesil grasp out/superquadric.json -o out/grasps.json --gripper robotiq-2f85 --top 3
      shapesil grasp out/superquadric.json -o out/grasps.json --handeye handeye.json --tcp 0,0,0.1034,-45,0,0 \\
          --moveit out/grasps_moveit.yaml
    """
    if moveit_frame is not None and moveit is None:
        raise click.BadParameter("applies to --moveit output only", param_hint="'--moveit-frame'")
    if tcp is not None:
        try:
            parse_tcp(tcp)
        except ShapesilError as exc:
            raise click.BadParameter(str(exc).split(": ", 1)[-1], param_hint="'--tcp'") from None
    g = grasp_options.gripper
    if g not in PRESETS and Path(g).suffix.lower() != ".json" and not Path(g).exists():
        # a name, not a file: a mistyped preset is a usage error, not a missing file
        close = difflib.get_close_matches(g, list(PRESETS), n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        raise click.BadParameter(f"{g!r} is not a built-in gripper{hint}: the presets are {', '.join(PRESETS)}; "
                                 "or give a gripper.json file", param_hint="'--gripper'")
    frame = moveit_frame or ("base_link" if handeye is not None else "world")
    doc = run_grasp(superquadric, output, grasp_options, support_plane, handeye, tcp, moveit, frame, overwrite)
    grasps = doc["grasps"]
    click.echo(json.dumps({
        "output": str(output), "grasps": len(grasps),
        "confident": sum(1 for g in grasps if g["quality"] >= CONFIDENT),
        "best_quality": grasps[0]["quality"] if grasps else None,
        "best_kind": grasps[0]["kind"] if grasps else None,
        "message": doc["message"]}))
