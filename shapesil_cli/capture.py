"""shapesil capture (--robot [opc://|kvp://]HOST[:PORT] | --robot-driver SPEC | --from-dir DIR) -o FOLDER"""

from __future__ import annotations

import click

from stages.formats.recorded import RECORDED_KINDS
from stages.robot.capture import PlanOptions
from stages.robot.driver import MotionSettings
from stages.robot.netcam import CameraSettings
from stages.robot.view_planning import Workspace

from .options import is_quiet, output_option, overwrite_option, shapesil_command, support_plane_option


def _robot_address(value):
    from stages.errors import ShapesilError
    from stages.robot.kuka_robot import parse_robot_address

    try:
        return parse_robot_address(value)
    except ShapesilError as exc:
        raise click.BadParameter(str(exc).split(": ", 1)[-1], param_hint="--robot") from None


@shapesil_command("capture", stages=(CameraSettings, MotionSettings, Workspace, PlanOptions))
@click.option("--robot", "robot", metavar="URL",
              help="The KUKA controller: HOST[:PORT] or opc://HOST[:PORT] for an OpenOPC gateway (port 7766), "
                   "kvp://HOST[:PORT] for KukaVarProxy (port 7000). With --robot-driver: the address given to it.")
@click.option("--robot-driver", "robot_driver", metavar="MODULE:CLASS",
              help="Drive another arm: a robot driver class (module:Class, path/to/file.py:Class, or an installed "
                   "entry point in shapesil.robot_drivers; see docs/capture.md).")
@click.option("--driver-option", "driver_options", multiple=True, metavar="KEY=VALUE",
              help="An option for --robot-driver (repeatable).")
@click.option("--from-dir", "from_dir", type=click.Path(file_okay=False), metavar="DIR",
              help="Build views.json from recorded images and poses or camera matrices instead.")
@output_option("Capture folder to create (views.json, images/, calibration/).")
@click.option("--intrinsics", type=click.Path(dir_okay=False), help="camera.json from `shapesil calibrate intrinsics`.")
@click.option("--handeye", type=click.Path(dir_okay=False), help="handeye.json from `shapesil calibrate handeye`.")
@click.option("--camera-password", envvar="SHAPESIL_CAMERA_PASSWORD", metavar="PASSWORD",
              help="Camera password (or the SHAPESIL_CAMERA_PASSWORD environment variable; never in a config file).")
@click.option("--robot-model", type=click.Path(dir_okay=False), metavar="URDF",
              help="Check every flange target for a joint solution within this URDF's limits.")
@click.option("--model-base", default="base_link", show_default=True, help="URDF link of the robot base ($POS_ACT's frame).")
@click.option("--model-tip", default="tool0", show_default=True, help="URDF link of the flange.")
# robot
@click.option("--opc-server", metavar="NAME", help="OPC server name (opc:// only; default: the one named KUKA/KRC).")
@click.option("--robot-item", "robot_items", multiple=True, metavar="ROLE=NAME",
              help="Rename a robot variable, e.g. request=MY_REQ (repeatable; see docs/capture.md).")
@click.option("--program", default="SHAPESIL_SERVER", show_default=True,
              help="Name of the KRL program that must be running ('' to skip the check).")
@click.option("--allow-mode", "allow_modes", multiple=True, metavar="MODE",
              help="Operating modes that allow the capture (default AUT and EX; repeat, e.g. --allow-mode T1).")
# recorded
@click.option("--kind", type=click.Choice(["auto", *RECORDED_KINDS]), default="auto",
              show_default=True, help="--from-dir: how the folder's cameras are given.")
@click.option("--select", type=click.Path(dir_okay=False), help="--from-dir: file listing the image names to use.")
@click.option("--units", help="--from-dir: length unit of the camera matrices (default m).")
@click.option("--images", "images_dir", type=click.Path(file_okay=False), help="--from-dir: folder of the images (COLMAP).")
@click.option("--resume", is_flag=True, help="Continue an interrupted robot capture in the --output folder.")
@support_plane_option("The plane the object stands on, world frame: n.x + d = 0 with the object on the +n side "
                      "(recorded in views.json; `calibrate handeye --board-plane` prints the calibration board's).")
@overwrite_option
def capture(robot, robot_driver, driver_options, from_dir, output, intrinsics, handeye, camera_password, robot_model,
            model_base, model_tip, opc_server, robot_items, program, allow_modes, kind, select, units, images_dir, resume,
            support_plane, overwrite, camera_options, robot_options, workspace_options, views_options):
    """Capture views with a robot and a camera, or from recorded files.

    With --robot: plan three mutually orthogonal views from above, centred on
    --target (or on the object found in an image from the current pose),
    drive the KUKA arm there (the shipped KRL program, through an OpenOPC
    gateway or KukaVarProxy; another arm through --robot-driver), take an
    image at each, and record views.json with the commanded and reached
    poses. A progress line per view goes to stderr; the path of views.json to
    stdout. On an error or Ctrl-C the views taken so far are kept: continue
    with --resume.

    With --from-dir: build views.json from recorded images plus flange poses
    (--poses, --intrinsics, --handeye) or camera matrices (Middlebury
    *_par.txt, 3x4 projection matrices, COLMAP cameras.txt/images.txt).

    \b
    Examples:
      shapesil capture --robot 192.168.0.10 --camera-url http://192.168.0.90 \\
          --camera-user root --intrinsics camera.json --handeye handeye.json \\
          --target 0.65,-0.45,0.33 --distance 0.4 -o capture/
      shapesil capture --robot kvp://192.168.0.10 ... -o capture/ --resume
      shapesil capture --robot-driver examples/command_driver.py:CommandDriver \\
          --driver-option program="python my_arm.py" --camera usb:0 ... -o capture/
      shapesil capture --from-dir data/dinoSparseRing \\
          --select data/dinoSparseRing/dinoSR_good_silhouette_images.txt -o dino/
    """

    def report(msg):
        if not is_quiet():
            click.echo(msg, err=True)

    from stages.robot.capture import RobotCapture, run_capture

    cam, plan = camera_options, views_options
    if bool(robot or robot_driver) == bool(from_dir):
        raise click.UsageError("give either --robot HOST (capture with the robot), --robot-driver SPEC (another arm) "
                               "or --from-dir DIR (recorded files)")
    if from_dir:
        robot_only = {"--camera-url": cam.url, "--camera": cam.spec, "--target": plan.target, "--distance": plan.distance,
                      "--resume": resume or None, "--driver-option": driver_options or None}
        used = [k for k, v in robot_only.items() if v is not None]
        if used:
            raise click.UsageError(f"{', '.join(used)} apply to --robot captures, not --from-dir")
        from stages.formats.recorded import RecordedCapture

        rec = RecordedCapture(from_dir, kind, select, units, plan.poses_file, plan.pose_units, intrinsics, handeye,
                              images_dir)
        path = run_capture(output, recorded=rec, overwrite=overwrite, report=report, support_plane=support_plane)
        click.echo(str(path))
        return

    if bool(cam.url) == bool(cam.spec):
        raise click.UsageError("a robot capture needs one camera: --camera-url URL or --camera usb:N")
    if plan.poses_file and (plan.target or plan.distance):
        raise click.UsageError("--poses gives the views explicitly; drop --target/--distance")
    if plan.target and plan.distance is None and not resume:
        raise click.UsageError("--target needs --distance (how far the camera stays from the object)")
    cfg = _robot_config(robot, robot_driver, driver_options, opc_server, robot_items, program, allow_modes,
                        robot_options)
    rc = RobotCapture(cfg, intrinsics, handeye, camera=cam, camera_password=camera_password, plan=plan,
                      workspace=workspace_options, robot_model=robot_model, model_base=model_base, model_tip=model_tip)
    path = run_capture(output, robot=rc, overwrite=overwrite, resume=resume, report=report,
                       support_plane=support_plane)
    click.echo(str(path))


def _robot_config(robot, robot_driver, driver_options, opc_server, robot_items, program, allow_modes, motion):
    """The driver (--robot-driver) or the KUKA RobotConfig (--robot) the options describe."""
    from stages.errors import ShapesilError
    from stages.robot.driver import make_driver, parse_driver_options
    from stages.robot.kuka_robot import DEFAULT_MODES, RobotConfig, parse_items

    if robot_driver:
        kuka_only = {"--opc-server": opc_server, "--robot-item": robot_items or None, "--allow-mode": allow_modes or None}
        used = [k for k, v in kuka_only.items() if v is not None]
        if used:
            raise click.UsageError(f"{', '.join(used)} apply to the KUKA driver, not --robot-driver")
        try:
            return make_driver(robot_driver, robot, parse_driver_options(driver_options), motion)
        except ShapesilError as exc:
            raise click.UsageError(str(exc)) from None
    if driver_options:
        raise click.UsageError("--driver-option applies to --robot-driver")
    protocol, host, port = _robot_address(robot)
    if opc_server and protocol != "opc":
        raise click.UsageError("--opc-server applies to an OpenOPC gateway (--robot opc://HOST), not KukaVarProxy")
    try:
        items = parse_items(robot_items)
    except ShapesilError as exc:
        raise click.BadParameter(str(exc).split(": ", 1)[-1], param_hint="--robot-item") from None
    return RobotConfig(host=host, port=port, protocol=protocol, opc_server=opc_server, items=items,
                       program=program or None, allowed_modes=tuple(allow_modes) or DEFAULT_MODES, motion=motion)
