"""What every command shares: the command class, stage options generated from their
declarations, the config file, logging and error handling.

Conventions: logs and progress go to stderr, results to stdout; an expected
error is a one-line message with exit code 1 (``ShapesilError`` -> ClickException),
bad usage exit code 2; outputs are never overwritten without ``--overwrite``.

Every command is a ``ShapesilCommand``. It adds ``-v/-q`` (also accepted before
the command name, on the group), ``--config FILE`` and ``--print-config``, and one
flag per option declared by the stage options classes it is given
(``stages/stage_options.py``), so ``carve``, ``reconstruct`` and ``batch`` offer
``--points`` with the same name, range, default and help. Values come from the
stage's defaults, then the config file, then the command line.

The config file is TOML: ``format = "shapesil.config/1"``, a table per stage
(``[segment]``, ``[carve]``, ``[fit]``, ``[refine]``) that every command running
that stage reads, and a table per command for its own options (``[batch]``,
``[export]``, ``[calibrate.intrinsics]``, ...). It is checked against the schema
shipped as ``shapesil_cli/config.schema.json`` (``make config-schema`` rebuilds it
from the declarations; a test keeps the two equal).

The modules by job: ``command`` (``ShapesilCommand``), ``stage_flags`` (declared
options as click options), ``config_file`` (reading the config file and
``--print-config``'s text), ``config_schema`` (its schema), ``logs`` (logging and
progress), ``plain_options`` (``-o``, ``--overwrite``, ``-j``, ``--support-plane``);
the commands import what they share from here.
"""


from __future__ import annotations

from .command import NOT_CONFIGURABLE, ShapesilCommand, config_callback, find_meta, shapesil_command
from .config_file import CONFIG_FORMAT, CONFIG_SCHEMA, config_defaults, config_text, read_config, toml_value
from .logs import is_quiet, log, message_printer, progress_printer, setup_logging, step_printer, verbosity, warn
from .plain_options import Numbers, default_jobs, jobs_option, output_option, overwrite_option, support_plane_option
from .stage_flags import SEP, click_option_for

__all__ = [
    "NOT_CONFIGURABLE", "ShapesilCommand", "config_callback", "find_meta", "shapesil_command", "CONFIG_FORMAT",
    "CONFIG_SCHEMA", "config_defaults", "config_text", "read_config", "toml_value", "is_quiet", "log",
    "message_printer", "progress_printer", "setup_logging", "step_printer", "verbosity", "warn", "Numbers",
    "default_jobs", "jobs_option", "output_option", "overwrite_option", "support_plane_option", "SEP",
    "click_option_for",
]
