"""shapesil calibrate intrinsics | handeye"""

from __future__ import annotations

import click

from stages.calibrate import BoardOptions, HandeyeOptions, IntrinsicsOptions

from .options import (
    ShapesilCommand,
    default_jobs,
    is_quiet,
    jobs_option,
    output_option,
    overwrite_option,
    progress_printer,
)


def _board(board_options, required):
    """The Board of the --board options (checked by BoardOptions.check_given), or None; ``required``:
    a missing --board / --square is a usage error."""
    if required and board_options.board_size is None:
        raise click.MissingParameter(param_hint="'--board'", param_type="option")
    if required and board_options.square is None:
        raise click.MissingParameter(param_hint="'--square'", param_type="option")
    from stages.errors import ShapesilError

    try:
        return board_options.board()
    except ShapesilError as exc:  # what check_given leaves to the run: half a board
        raise click.BadParameter(str(exc), param_hint=f"'--{getattr(exc, 'field', 'board').replace('_size', '')}'")


@click.group(name="calibrate")
def calibrate():
    """Calibrate the camera (intrinsics) and the hand-eye transform.

    \b
    Example, a chessboard of 9x6 inner corners and 25 mm squares:
      shapesil calibrate intrinsics calib/*.png --board 9x6 --square 25mm -o camera.json
      shapesil calibrate handeye --camera camera.json --poses poses.txt calib/*.png -o handeye.json
    """


@calibrate.command(name="intrinsics", cls=ShapesilCommand, stages=(BoardOptions, IntrinsicsOptions),
                   short_help="Camera K and distortion from board images.")
@click.argument("images", nargs=-1, required=True, type=click.Path())
@jobs_option("Images searched for the board in parallel")
@output_option("Camera file to write (shapesil.camera/1).")
@overwrite_option
def intrinsics(images, jobs, output, overwrite, board_options, intrinsics_options):
    """Calibrate K and distortion from IMAGES of a chessboard or ChArUco board.

    IMAGES are files or folders (all images in a folder, sorted by name).
    Writes camera.json with width, height, K, dist [k1, k2, p1, p2, k3], the RMS
    reprojection error and which images were used or rejected and why. Prints the
    path of the file written.

    \b
    Examples:
      shapesil calibrate intrinsics ../shared/data/rwhe_kuka_1 --board 28x17 --square 20mm -o camera.json
      shapesil calibrate intrinsics shots/ --board 11x8 --square 15mm --charuco --marker 11mm \\
          --dictionary DICT_5X5_100 -o camera.json
    """
    from stages.calibrate import expand_images, run_calibrate_intrinsics

    o = intrinsics_options
    board = _board(board_options, required=True)
    doc = run_calibrate_intrinsics(expand_images(images), output, board, dist_model=o.dist_model,
                                   min_images=o.min_images, max_view_error=o.max_view_error, jobs=default_jobs(jobs),
                                   overwrite=overwrite, progress=progress_printer("searched image"))
    if not is_quiet():
        K = doc["K"]
        click.echo(f"calibrated from {doc['images_used']} of {len(doc['images'])} images: RMS {doc['rms']:.3f} px, "
                   f"fx {K[0][0]:.2f}, fy {K[1][1]:.2f}, cx {K[0][2]:.2f}, cy {K[1][2]:.2f}, "
                   f"dist [{', '.join(f'{v:.4g}' for v in doc['dist'])}]", err=True)
    click.echo(output)


@calibrate.command(name="handeye", cls=ShapesilCommand, stages=(BoardOptions, HandeyeOptions),
                   short_help="Eye-in-hand flange_from_camera from board images and robot poses.")
@click.argument("images", nargs=-1, type=click.Path())
@click.option("--camera", "camera_path", required=True, type=click.Path(dir_okay=False),
              help="The camera's intrinsics (shapesil.camera/1, from `calibrate intrinsics`).")
@click.option("--poses", "poses_path", required=True, type=click.Path(dir_okay=False),
              help="base_from_flange per image: a 4x4 per line (metres), KUKA E6POS lines, or a capture's views.json.")
@jobs_option("Images searched for the board in parallel")
@output_option("Hand-eye file to write (shapesil.handeye/1).")
@overwrite_option
def handeye(images, camera_path, poses_path, jobs, output, overwrite, board_options, handeye_options):
    """Solve the eye-in-hand transform flange_from_camera from board IMAGES and robot poses.

    The i-th image pairs with the i-th pose; an image without a board drops its
    pose. IMAGES may be left out when --poses is a views.json that records its
    images. Writes handeye.json with flange_from_camera, base_from_target (also as
    translation + quaternion), the method, and the residuals: spread of
    base_from_target over the samples (mm, deg), mean AX = XB error, reprojection
    error. Prints the path of the file written.

    \b
    Examples:
      shapesil calibrate handeye --camera camera.json --poses ../shared/data/rwhe_kuka_1/RobotPosesVec.txt \\
          ../shared/data/rwhe_kuka_1 -o handeye.json
      shapesil calibrate handeye --camera camera.json --poses e6pos.txt --board 9x6 --square 25mm shots/*.png \\
          --units m -o handeye.json --board-plane
    """
    from stages.calibrate import expand_images, run_calibrate_handeye

    o = handeye_options
    doc = run_calibrate_handeye(camera_path, poses_path, expand_images(images) if images else [], output,
                                board=_board(board_options, required=False), method=o.method, refine=o.refine,
                                pose_units=o.pose_units, units=o.units, jobs=default_jobs(jobs), overwrite=overwrite,
                                progress=progress_printer("searched image"), record_plane=o.record_plane,
                                board_thickness=o.board_thickness)
    if not is_quiet():
        s, a = doc["residuals"]["spread"], doc["residuals"]["axxb"]
        t = doc["flange_from_camera_pose"]["translation"]
        mm = 1000.0 if doc["units"] == "m" else 1.0
        click.echo(f"hand-eye from {doc['samples_used']} of {len(doc['samples'])} views, method {doc['method']}, "
                   f"refine {doc['refine']}: flange_from_camera t = [{', '.join(f'{v * mm:.2f}' for v in t)}] mm; "
                   f"base_from_target spread {s['translation_rms_mm']:.2f} mm / {s['rotation_rms_deg']:.3f} deg (rms), "
                   f"AX=XB {a['translation_mean_mm']:.2f} mm / {a['rotation_mean_deg']:.3f} deg (mean), "
                   f"reprojection {doc['residuals']['reprojection_rms_px']:.3f} px", err=True)
        if doc.get("support_plane"):
            click.echo("support plane (the board's, base frame): --support-plane "
                       + ",".join(f"{v:.6g}" for v in doc["support_plane"]), err=True)
    click.echo(output)
