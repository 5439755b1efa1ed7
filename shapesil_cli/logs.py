"""Logging and progress on stderr (``-v``/``-q``): the shapesil logger, warnings, progress printers."""

from __future__ import annotations

import logging
import sys

import click

log = logging.getLogger("shapesil")


def setup_logging(verbose=0, quiet=False):
    level = logging.ERROR if quiet else (logging.DEBUG if verbose > 1 else logging.INFO if verbose else logging.WARNING)
    logger = logging.getLogger("shapesil")
    logger.handlers[:] = []
    handler = logging.StreamHandler(sys.stderr)  # looked up now, so CliRunner captures it
    handler.setFormatter(logging.Formatter("%(levelname)s: %(message)s" if verbose else "%(message)s"))
    logger.addHandler(handler)
    logger.setLevel(level)
    logger.propagate = False
    return logger


def verbosity(ctx):
    """(verbose count, quiet) from this command's and the group's -v/-q."""
    v, q = 0, False
    c = ctx
    while c is not None:
        v = max(v, c.params.get("verbose") or 0)
        q = q or bool(c.params.get("quiet"))
        c = c.parent
    return v, q


def is_quiet():
    ctx = click.get_current_context(silent=True)
    return bool(ctx and ctx.meta.get("shapesil.quiet_effective"))


def warn(message):
    """A warning on stderr (through the shapesil logger so -q silences it)."""
    log.warning("warning: %s", message)


def progress_printer(label, quiet=None):
    """A callback(i, n, name) printing one progress line per item on stderr (None under -q)."""
    if is_quiet() if quiet is None else quiet:
        return None

    def cb(i, n, name):
        click.echo(f"{label} {i}/{n}: {name}", err=True)

    return cb


def step_printer():
    """progress(step, i, n, label) printing one line per event on stderr (None under -q)."""
    if is_quiet():
        return None

    def cb(step, i, n, label):
        click.echo(f"{step} {i}/{n}: {label}", err=True)

    return cb


def message_printer():
    """progress(message) printing one line on stderr (None under -q)."""
    if is_quiet():
        return None
    return lambda message: click.echo(message, err=True)
