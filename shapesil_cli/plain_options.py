"""The plain options several commands share: -o/--output, --overwrite, -j/--jobs, --support-plane,
and the Numbers type (a fixed number of numbers: "a,b,c" or a TOML array)."""

from __future__ import annotations

import math
import os

import click

from stages.errors import ShapesilError


def output_option(help_text="Output path.", required=True):
    return click.option("-o", "--output", "output", required=required, type=click.Path(), help=help_text)


overwrite_option = click.option("--overwrite", is_flag=True,
                                help="Replace the outputs this command wrote before (nothing else).")


def jobs_option(help_text="Worker processes"):
    """``-j/--jobs``, the same in every command that runs work in parallel."""
    return click.option("-j", "--jobs", type=click.IntRange(min=1), default=None,
                        help=f"{help_text} [default: the number of cores].")


class Numbers(click.ParamType):
    """A fixed number of finite numbers: "a,b,c" on the command line, a TOML array in a config file.

    Converts to a tuple of floats, so ``--print-config`` writes a TOML array that
    ``--config`` reads back (the config schema takes an array or the flag's text).
    """

    name = "numbers"

    def __init__(self, count, metavar):
        self.count = count
        self.metavar_text = metavar

    def get_metavar(self, param, *args, **kwargs):
        return self.metavar_text

    def convert(self, value, param, ctx):
        if isinstance(value, tuple) and len(value) == self.count and all(type(v) is float for v in value):
            return value
        if isinstance(value, str):
            parts = [p for p in value.replace(" ", "").split(",") if p != ""]
        elif isinstance(value, (list, tuple)) or hasattr(value, "tolist"):
            parts = list(value.tolist() if hasattr(value, "tolist") else value)
        else:
            self.fail(f"expected {self.metavar_text} ({self.count} numbers), got {value!r}", param, ctx)
        try:
            out = tuple(float(p) for p in parts if not isinstance(p, bool))
        except (TypeError, ValueError):
            self.fail(f"expected {self.metavar_text} ({self.count} numbers), got {value!r}", param, ctx)
        if len(out) != self.count or len(out) != len(parts) or not all(math.isfinite(v) for v in out):
            self.fail(f"expected {self.metavar_text} ({self.count} finite numbers), got {value!r}", param, ctx)
        return out


def _plane(ctx, param, value):
    if value is None:
        return None
    from stages.geometry.plane import parse_plane

    try:
        return parse_plane(value, "--support-plane")  # (4,) float64, as the stages take it
    except ShapesilError as exc:
        raise click.BadParameter(str(exc).split(": ", 1)[-1]) from None


def support_plane_option(help_text="The plane the object stands on, world frame: n.x + d = 0 with the object on "
                         "the +n side (overrides views.json's support_plane)."):
    """``--support-plane nx,ny,nz,d``, the same in every command that takes one."""
    return click.option("--support-plane", "support_plane", type=Numbers(4, "NX,NY,NZ,D"), callback=_plane,
                        default=None, help=help_text)


def default_jobs(jobs):
    return jobs or os.cpu_count() or 1
