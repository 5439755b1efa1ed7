"""shapesil capture (--robot [opc://|kvp://]HOST[:PORT] | --robot-driver SPEC | --from-dir DIR) -o FOLDER"""

from __future__ import annotations

import math

import click

from stages.formats.recorded import RECORDED_KINDS

from .options import is_quiet, output_option, overwrite_option, shapesil_command, support_plane_option, warn


def _xyz(ctx, param, value):
    if value is None:
        return None
    try:
        parts = [float(p) for p in value.replace(" ", "").split(",")]
    except ValueError:
        raise click.BadParameter(f"{value!r}: expected X,Y,Z (three numbers separated by commas)") from None
    if len(parts) != 3 or not all(math.isfinite(p) for p in parts):
        raise click.BadParameter(f"{value!r}: expected X,Y,Z (three finite numbers)")
    return tuple(parts)


def _robot_address(value):
    from stages.errors import ShapesilError
    from stages.robot.kuka_robot import parse_robot_address

    try:
        return parse_robot_address(value)
    except ShapesilError as exc:
        raise click.BadParameter(str(exc).split(": ", 1)[-1], param_hint="--robot") from None


@shapesil_command("capture")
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
# camera
@click.option("--camera-url", metavar="URL", help="HTTP snapshot camera, e.g. http://192.168.0.90 (Axis VAPIX path added).")
@click.option("--camera", "camera_spec", metavar="usb:N", help="A camera on this machine, through OpenCV.")
@click.option("--camera-user", metavar="USER", help="Camera user name (Basic or Digest, as the camera asks).")
@click.option("--camera-password", envvar="SHAPESIL_CAMERA_PASSWORD", metavar="PASSWORD",
              help="Camera password (or the SHAPESIL_CAMERA_PASSWORD environment variable).")
@click.option("--camera-timeout", type=click.FloatRange(min=0.1), default=10.0, show_default=True,
              help="Seconds to wait for an image.")
@click.option("--camera-retries", type=click.IntRange(min=0), default=2, show_default=True,
              help="Extra attempts after a 5xx, timeout or truncated image.")
@click.option("--settle", type=click.FloatRange(min=0), default=0.5, show_default=True,
              help="Seconds to wait after arrival before the image.")
# views
@click.option("--target", callback=_xyz, metavar="X,Y,Z",
              help="Object centre, world frame, in the calibration's unit (default: from an overview image).")
@click.option("--distance", type=click.FloatRange(min=0, min_open=True),
              help="Camera-to-target distance, in the calibration's unit.")
@click.option("--view-count", "n_views", type=click.IntRange(min=3), default=3, show_default=True,
              help="Number of views on the ring (3: mutually orthogonal).")
@click.option("--views", "n_views_deprecated", type=click.IntRange(min=3), default=None, hidden=True)
@click.option("--azimuth", "azimuth0", type=float, help="Azimuth of the first view, deg (default: towards the robot).")
@click.option("--elevation", type=click.FloatRange(-89, 89), default=None,
              help="Elevation of the ring, deg (default 35.26: orthogonal views from above).")
@click.option("--poses", "poses_file", type=click.Path(dir_okay=False),
              help="Explicit flange poses (4x4 per line, E6POS per line, or a views.json).")
@click.option("--pose-units", type=click.Choice(["m", "mm"]), help="Unit of a 4x4-per-line poses file (default m).")
@click.option("--table-z", type=float, default=0.0, show_default=True,
              help="Height of the table in the world frame (overview estimate).")
@click.option("--retries", type=click.IntRange(min=0), default=4, show_default=True,
              help="Rotated azimuths tried for a view the robot cannot reach.")
@click.option("--retry-step", type=click.FloatRange(min=0, min_open=True), default=15.0, show_default=True,
              help="Azimuth step of those retries, deg.")
# workspace (robot base frame, mm)
@click.option("--max-reach", type=float, help="Largest flange distance from the shoulder, mm.")
@click.option("--min-reach", type=float, help="Smallest flange distance from the shoulder, mm.")
@click.option("--min-height", type=float, help="Lowest flange z in the base frame, mm.")
@click.option("--max-height", type=float, help="Highest flange z in the base frame, mm.")
@click.option("--shoulder", callback=_xyz, metavar="X,Y,Z", help="Shoulder (axis 2) position in the base frame, mm (default 0,0,0).")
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
@click.option("--speed", type=click.FloatRange(1, 100), default=20.0, show_default=True,
              help="PTP speed, percent of the axes' maximum.")
@click.option("--move-timeout", type=click.FloatRange(min=0.1), default=60.0, show_default=True,
              help="Seconds a move may take.")
@click.option("--position-tol", type=click.FloatRange(min=0, min_open=True), default=1.0, show_default=True,
              help="Arrival tolerance, mm.")
@click.option("--angle-tol", type=click.FloatRange(min=0, min_open=True), default=0.5, show_default=True,
              help="Arrival tolerance, deg.")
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
def capture(robot, robot_driver, driver_options, from_dir, output, intrinsics, handeye, camera_url, camera_spec, camera_user, camera_password,
            camera_timeout, camera_retries, settle, target, distance, n_views, n_views_deprecated, azimuth0, elevation, poses_file,
            pose_units, table_z, retries, retry_step, max_reach, min_reach, min_height, max_height, shoulder,
            robot_model, model_base, model_tip, opc_server, robot_items, program, allow_modes, speed, move_timeout, position_tol, angle_tol, kind,
            select, units, images_dir, resume, support_plane, overwrite):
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

    from stages.formats.recorded import RecordedCapture
    from stages.robot.capture import PlanOptions, RobotCapture, run_capture

    if n_views_deprecated is not None:  # --views is a views.json path everywhere else
        warn("capture --views N is deprecated; use --view-count N")
        n_views = n_views_deprecated

    if bool(robot or robot_driver) == bool(from_dir):
        raise click.UsageError("give either --robot HOST (capture with the robot), --robot-driver SPEC (another arm) "
                               "or --from-dir DIR (recorded files)")
    if from_dir:
        robot_only = {"--camera-url": camera_url, "--camera": camera_spec, "--target": target, "--distance": distance,
                      "--resume": resume or None, "--driver-option": driver_options or None}
        used = [k for k, v in robot_only.items() if v is not None]
        if used:
            raise click.UsageError(f"{', '.join(used)} apply to --robot captures, not --from-dir")
        rec = RecordedCapture(from_dir, kind, select, units, poses_file, pose_units, intrinsics, handeye, images_dir)
        path = run_capture(output, recorded=rec, overwrite=overwrite, report=report, support_plane=support_plane)
        click.echo(str(path))
        return

    if bool(camera_url) == bool(camera_spec):
        raise click.UsageError("a robot capture needs one camera: --camera-url URL or --camera usb:N")
    if poses_file and (target or distance):
        raise click.UsageError("--poses gives the views explicitly; drop --target/--distance")
    if target and distance is None and not resume:
        raise click.UsageError("--target needs --distance (how far the camera stays from the object)")
    from stages.errors import ShapesilError
    from stages.robot.driver import MotionSettings, make_driver, parse_driver_options
    from stages.robot.kuka_robot import DEFAULT_MODES, RobotConfig, parse_items
    from stages.robot.view_planning import ORTHO_ELEVATION_DEG, Workspace

    if robot_driver:
        kuka_only = {"--opc-server": opc_server, "--robot-item": robot_items or None, "--allow-mode": allow_modes or None}
        used = [k for k, v in kuka_only.items() if v is not None]
        if used:
            raise click.UsageError(f"{', '.join(used)} apply to the KUKA driver, not --robot-driver")
        settings = MotionSettings(speed, move_timeout, position_tol, angle_tol)
        try:
            cfg = make_driver(robot_driver, robot, parse_driver_options(driver_options), settings)
        except ShapesilError as exc:
            raise click.UsageError(str(exc)) from None
    else:
        if driver_options:
            raise click.UsageError("--driver-option applies to --robot-driver")
        protocol, host, port = _robot_address(robot)
        if opc_server and protocol != "opc":
            raise click.UsageError("--opc-server applies to an OpenOPC gateway (--robot opc://HOST), not KukaVarProxy")
        try:
            items = parse_items(robot_items)
        except ShapesilError as exc:
            raise click.BadParameter(str(exc).split(": ", 1)[-1], param_hint="--robot-item") from None
        cfg = RobotConfig(host=host, port=port, protocol=protocol, opc_server=opc_server, items=items,
                          program=program or None, allowed_modes=tuple(allow_modes) or DEFAULT_MODES,
                          speed_percent=speed, move_timeout_s=move_timeout, position_tol_mm=position_tol,
                          angle_tol_deg=angle_tol)
    plan = PlanOptions(target, distance, n_views, azimuth0,
                       ORTHO_ELEVATION_DEG if elevation is None else elevation, poses_file, pose_units,
                       retry_step, retries, table_z)
    ws = Workspace(max_reach, min_reach, min_height, max_height, shoulder or (0.0, 0.0, 0.0))
    rc = RobotCapture(cfg, intrinsics, handeye, camera_url, camera_spec, camera_user, camera_password,
                      camera_timeout, camera_retries, plan, ws, settle, robot_model=robot_model,
                      model_base=model_base, model_tip=model_tip)
    path = run_capture(output, robot=rc, overwrite=overwrite, resume=resume, report=report,
                       support_plane=support_plane)
    click.echo(str(path))
