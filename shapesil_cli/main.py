"""The ``shapesil`` command group.

Subcommands live one per module and are imported only when used, so
``shapesil fit`` never imports the robot or camera stack.
"""

from __future__ import annotations

import importlib
import importlib.util

import click

from stages import __version__

from .options import config_callback

# name -> (module, attribute, one-line summary shown by `shapesil --help`)
COMMANDS = {
    "simulate": ("shapesil_cli.simulate", "simulate", "Render a scene with known truth into a capture folder."),
    "calibrate": ("shapesil_cli.calibrate", "calibrate", "Calibrate the camera (intrinsics) and the hand-eye transform."),
    "capture": ("shapesil_cli.capture", "capture", "Capture views with a robot and camera, or from recorded files."),
    "sim-hardware": ("shapesil_cli.sim_hardware", "sim_hardware", "Run a simulated KUKA controller and network camera."),
    "segment": ("shapesil_cli.segment", "segment", "Turn each view's image into a binary silhouette."),
    "carve": ("shapesil_cli.carve", "carve", "Carve a surface point cloud from the silhouettes."),
    "fit": ("shapesil_cli.fit", "fit", "Fit a superquadric to a point cloud (and refine it on the views)."),
    "reconstruct": ("shapesil_cli.reconstruct", "reconstruct", "Carve, fit and refine in one call."),
    "evaluate": ("shapesil_cli.evaluate", "evaluate", "Compare a superquadric with the ground truth."),
    "batch": ("shapesil_cli.batch", "batch", "Run the pipeline over every capture under a folder."),
    "report": ("shapesil_cli.report", "report", "Draw pictures and an HTML page of a result."),
    "export": ("shapesil_cli.export", "export", "Export a superquadric as a mesh or URDF."),
    "grasp": ("shapesil_cli.grasp", "grasp", "Plan parallel-jaw grasps on a superquadric."),
}


class LazyGroup(click.Group):
    def list_commands(self, ctx):
        return [name for name in COMMANDS if self._available(name)]

    @staticmethod
    def _available(name):
        return importlib.util.find_spec(COMMANDS[name][0]) is not None

    def get_command(self, ctx, name):
        if name not in COMMANDS or not self._available(name):
            return None
        module, attr, _ = COMMANDS[name]
        return getattr(importlib.import_module(module), attr)

    def format_commands(self, ctx, formatter):
        rows = [(name, COMMANDS[name][2]) for name in self.list_commands(ctx)]
        if rows:
            with formatter.section("Commands"):
                formatter.write_dl(rows)


@click.group(cls=LazyGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="shapesil")
@click.option("-v", "--verbose", count=True, help="More log output for any command (repeatable): what each stage "
              "decided and how long it took.")
@click.option("-q", "--quiet", is_flag=True, help="Only errors; no progress.")
@click.option("--config", type=click.Path(dir_okay=False), is_eager=True, expose_value=False, metavar="FILE",
              callback=config_callback, help="Options for every command from a TOML file (see any command's "
              "--print-config); flags override it.")
def cli(verbose, quiet):
    """Shape and pose of an unknown object from three or more eye-in-hand images.

    \b
    Example, on the bundled sample capture:
      shapesil reconstruct sample_data/box/views.json -o out/
      shapesil evaluate out/superquadric.json --truth sample_data/box/truth.json
      shapesil -v --config pipeline.toml reconstruct sample_data/box -o out/ --overwrite
    """


def main():
    """The ``shapesil`` program (the console script): the group, stopped cleanly by SIGTERM."""
    _terminate_cleanly()
    cli()


def _terminate_cleanly():
    """SIGTERM (a kill, a CI timeout, a scheduler) unwinds like Ctrl-C: the atomic writes remove their
    temporaries, so a run stopped before its outputs were complete leaves nothing behind."""
    import signal
    import threading

    if threading.current_thread() is threading.main_thread():
        def stop(signum, frame):
            raise SystemExit(128 + signum)

        signal.signal(signal.SIGTERM, stop)


if __name__ == "__main__":
    main()
