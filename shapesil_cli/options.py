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
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import sys
import tomllib
from pathlib import Path

import click
from click.core import ParameterSource

from stages.errors import ShapesilError
from stages.stage_options import check_value, declared, section_of, to_mapping

log = logging.getLogger("shapesil")

CONFIG_FORMAT = "shapesil.config/1"
CONFIG_SCHEMA = Path(__file__).with_name("config.schema.json")
# parameters that name this run's inputs and outputs, never read from a config file
NOT_CONFIGURABLE = {"output", "overwrite", "config", "print_config", "verbose", "quiet", "help", "resume", "camera_password"}  # a secret stays out of config files
_SEP = "__"  # click parameter name of a stage option: <section>__<field>


# --- shared plain options -------------------------------------------------------------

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


# --- logging ------------------------------------------------------------------------------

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


def _verbosity(ctx):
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


# --- stage options as click options -----------------------------------------------------

def _floats(d):
    def convert(ctx, param, value):
        if value is None or value == ():
            return value
        try:
            if d.spec.multiple:
                return tuple(check_value(dataclasses.replace(d, spec=dataclasses.replace(d.spec, multiple=False)),
                                         v, d.flag) for v in value)
            return check_value(d, value, d.flag)
        except ShapesilError as exc:
            raise click.BadParameter(str(exc).split(": ", 1)[-1]) from None
    return convert


class _FloatsText(click.ParamType):
    """A stage's "floats" option as given: the flag's text, or a config file's array (checked by the callback)."""

    name = "text"

    def convert(self, value, param, ctx):
        if isinstance(value, (str, list, tuple)):
            return value
        self.fail(f"expected comma-separated numbers, got {value!r}", param, ctx)


def _show(v):
    if isinstance(v, bool):
        return "on" if v else "off"
    if isinstance(v, tuple):
        return ",".join(f"{x:g}" for x in v) if v else "none"
    if isinstance(v, float):
        return f"{v:g}"
    return str(v)


def click_option_for(d, flag=None, name=None, hidden=False):
    """The click Option of one declared stage option (default None: 'not given here')."""
    s = d.spec
    flag = flag or d.flag
    name = name or d.section + _SEP + d.name
    shown = "" if d.default is None or (s.multiple and not d.default) else f"  [default: {_show(d.default)}]"
    kw = {"default": None, "help": s.help + shown, "metavar": s.metavar, "hidden": hidden}
    if s.kind == "bool":
        kw.pop("metavar")
        return click.Option([f"{flag}/--no-{flag[2:]}", name], **kw)
    if s.kind == "int":
        kw["type"] = click.IntRange(None if s.min is None else int(s.min), None if s.max is None else int(s.max))
    elif s.kind == "float":
        kw["type"] = click.FloatRange(s.min, s.max)
    elif s.kind == "path":
        kw["type"] = click.Path()
    elif s.kind == "str":
        kw["type"] = click.Choice(s.choices) if s.choices else click.STRING
    else:  # floats: "a,b,c" on the command line, a list from a config file
        kw["type"] = _FloatsText()
        kw["callback"] = _floats(d)
        kw["metavar"] = s.metavar or ",".join(["N"] * (s.count or 2))
    if s.multiple:
        kw["multiple"] = True
    return click.Option([flag, name], **kw)


def _alias_name(d, i):
    return f"{d.section}{_SEP}{d.name}{_SEP}alias{i}"


class ShapesilCommand(click.Command):
    """A command with the shared options (see the module docstring).

    ``stages``: the options classes of the stages it runs; the callback receives
    one instance per class as ``<section>_options``, built from the defaults, the
    config file and the flags. Stage options classes that hold another class's
    instance (ReconstructOptions holds CarveOptions ...) get the built instance.
    """

    def __init__(self, *args, stages=(), **kwargs):
        super().__init__(*args, **kwargs)
        self.stage_classes = tuple(stages)
        own = {p.name for p in self.params}
        extra = []
        for cls in self.stage_classes:
            for d in declared(cls):
                extra.append(click_option_for(d))
                extra += [click_option_for(d, alias, _alias_name(d, i), hidden=True)
                          for i, alias in enumerate(d.spec.aliases)]
        if "verbose" not in own:
            extra.append(click.Option(["-v", "--verbose"], count=True, help="More log output (repeatable)."))
            extra.append(click.Option(["-q", "--quiet"], is_flag=True, help="Only errors; no progress."))
        extra.append(click.Option(["--config"], type=click.Path(dir_okay=False), is_eager=True, expose_value=False,
                                  callback=config_callback, metavar="FILE",
                                  help="Options from a TOML file (see --print-config); flags override it."))
        extra.append(click.Option(["--print-config"], is_flag=True,
                                  help="Print the options in effect as a config file and exit."))
        self.params += extra

    # -- which parameter is what ---------------------------------------------------------
    def stage_params(self):
        return [p for p in self.params if _SEP in (p.name or "")]

    def configurable_params(self):
        """This command's own options a config file may set."""
        return [p for p in self.params if isinstance(p, click.Option) and _SEP not in p.name
                and p.name not in NOT_CONFIGURABLE and p.expose_value and not p.hidden]

    def config_path(self, ctx):
        names = []
        c = ctx
        while c is not None and c.parent is not None:
            names.append(c.info_name)
            c = c.parent
        return tuple(reversed(names)) or (self.name,)

    # -- parsing -----------------------------------------------------------------------------
    def parse_args(self, ctx, args):
        group_doc = _find_meta(ctx, "shapesil.config_doc")
        if group_doc is not None:
            ctx.default_map = {**(ctx.default_map or {}), **config_defaults(self, group_doc, self.config_path(ctx))}
        if "--print-config" in args:  # print the options without needing the inputs
            required = [(p, p.required) for p in self.params]
            try:
                for p, _ in required:
                    p.required = False
                return super().parse_args(ctx, args)
            finally:
                for p, r in required:
                    p.required = r
        return super().parse_args(ctx, args)

    def invoke(self, ctx):
        verbose, quiet = _verbosity(ctx)
        ctx.meta["shapesil.quiet_effective"] = quiet
        setup_logging(verbose, quiet)
        params = ctx.params
        print_config = params.pop("print_config", False)
        params.pop("verbose", None)
        params.pop("quiet", None)
        try:
            built = self.build_stage_options(ctx)
            if print_config:
                click.echo(config_text(self, ctx, built), nl=False)
                return None
            for p in self.stage_params():
                params.pop(p.name, None)
            for cls, obj in built.items():
                params[f"{section_of(cls)}_options"] = obj
            return super().invoke(ctx)
        except ShapesilError as exc:
            raise click.ClickException(str(exc)) from None
        except KeyboardInterrupt:
            click.echo("Interrupted.", err=True)
            sys.exit(130)

    def build_stage_options(self, ctx):
        """One instance per stage options class: defaults < config file < flags."""
        built = {}
        for cls in self.stage_classes:
            changes, given = {}, set()
            for d in declared(cls):
                name = d.section + _SEP + d.name
                value = ctx.params.get(name)
                for i, alias in enumerate(d.spec.aliases):
                    aval = ctx.params.get(_alias_name(d, i))
                    if aval is not None and aval != ():
                        warn(f"{alias} is deprecated; use {d.flag}")
                        if value is None or value == ():
                            value = aval
                            ctx.set_parameter_source(name, ParameterSource.COMMANDLINE)
                if value is None or (d.spec.multiple and value == ()):
                    continue
                changes[d.name] = tuple(value) if d.spec.multiple else value
                if ctx.get_parameter_source(name) in (ParameterSource.COMMANDLINE, ParameterSource.ENVIRONMENT):
                    given.add(d.name)
            obj = dataclasses.replace(cls(), **changes)
            check = getattr(obj, "check_given", None)
            if check is not None:
                for field, message in check(given):
                    d = next(x for x in declared(cls) if x.name == field)
                    raise click.BadParameter(message, param_hint=f"'{d.flag}'")
            built[cls] = obj
        for cls, obj in list(built.items()):  # nest: ReconstructOptions(carve=<the built CarveOptions>, ...)
            nested = {f.name: built[type(getattr(obj, f.name))] for f in dataclasses.fields(obj)
                      if "option" not in f.metadata and type(getattr(obj, f.name)) in built}
            if nested:
                built[cls] = dataclasses.replace(obj, **nested)
        return built

    # -- help ----------------------------------------------------------------------------------
    def format_options(self, ctx, formatter):
        groups = {"": [], "common": []}
        stage_of = {}
        for cls in self.stage_classes:
            for d in declared(cls):
                stage_of[d.section + _SEP + d.name] = section_of(cls)
        common = {"output", "overwrite", "config", "print_config", "verbose", "quiet", "help"}
        for p in self.get_params(ctx):
            rec = p.get_help_record(ctx) if isinstance(p, click.Option) else None
            if rec is None:
                continue
            key = stage_of.get(p.name, "common" if p.name in common else "")
            groups.setdefault(key, []).append(rec)
        groups["common"] = groups.pop("common")  # last
        for key, rows in groups.items():
            if not rows:
                continue
            title = {"": "Options", "common": "Common options"}.get(key, f"{key.capitalize()} options")
            with formatter.section(title):
                formatter.write_dl(rows)


def shapesil_command(name, stages=(), **kwargs):
    """``@click.command`` with the shared options (ShapesilCommand)."""
    return click.command(name=name, cls=ShapesilCommand, stages=stages, **kwargs)


def _find_meta(ctx, key):
    c = ctx
    while c is not None:
        if key in c.meta:
            return c.meta[key]
        c = c.parent
    return None


# --- the config file ------------------------------------------------------------------------

def read_config(path):
    """Parse and check a config file; returns its document (dict)."""
    path = Path(path)
    try:
        text = path.read_bytes().decode("utf-8")
    except FileNotFoundError:
        raise ShapesilError(f"{path}: no such config file") from None
    except IsADirectoryError:
        raise ShapesilError(f"{path}: is a folder, not a config file") from None
    except UnicodeDecodeError:
        raise ShapesilError(f"{path}: not a text (UTF-8) file") from None
    except OSError as exc:
        raise ShapesilError(f"{path}: cannot read ({exc.strerror or exc})") from None
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ShapesilError(f"{path}: not valid TOML ({exc})") from None
    fmt = doc.get("format", CONFIG_FORMAT)
    if fmt != CONFIG_FORMAT:
        kind, _, version = str(fmt).partition("/")
        if kind == CONFIG_FORMAT.split("/")[0] and version.isdigit() and int(version) > 1:
            raise ShapesilError(f"{path}: format {fmt} is newer than this shapesil reads ({CONFIG_FORMAT}); upgrade")
        raise ShapesilError(f"{path}: format is {fmt!r}, expected {CONFIG_FORMAT!r}")
    import jsonschema

    schema = json.loads(CONFIG_SCHEMA.read_text())
    errors = sorted(jsonschema.Draft202012Validator(schema).iter_errors(doc), key=lambda e: list(e.absolute_path))
    if errors:
        e = errors[0]
        where = ".".join(str(p) for p in e.absolute_path) or "(top level)"
        raise ShapesilError(f"{path}: {where}: {e.message}")
    return doc


def config_defaults(command, doc, path):
    """click default_map entries for ``command`` from a config document."""
    out = {}
    for cls in command.stage_classes:
        for k, v in (doc.get(section_of(cls)) or {}).items():
            out[section_of(cls) + _SEP + k] = v
    own = doc
    for name in path:
        own = own.get(name) or {} if isinstance(own, dict) else {}
    names = {p.name for p in command.configurable_params()}
    for k, v in own.items():
        if k in names:
            out[k] = v
    return out


def config_callback(ctx, param, value):
    if value is None:
        return
    try:
        doc = read_config(value)
    except ShapesilError as exc:  # a file's problem: exit 1, like any input file
        raise click.ClickException(str(exc)) from None
    cmd = ctx.command
    if isinstance(cmd, ShapesilCommand):
        ctx.default_map = {**(ctx.default_map or {}), **config_defaults(cmd, doc, cmd.config_path(ctx))}
    else:  # the group: every command below reads it
        ctx.meta["shapesil.config_doc"] = doc


def _toml_value(v):
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        if math.isnan(v):
            return "nan"
        return repr(v)
    if hasattr(v, "tolist"):  # a numpy array or scalar
        return _toml_value(v.tolist())
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return json.dumps(str(v), ensure_ascii=False)


def config_text(command, ctx, built):
    """The options in effect for this run, as a config file."""
    tables, flags = {}, {}
    for cls in built:
        for d in declared(cls):
            if d.flag[2:].replace("-", "_") != d.name:
                flags[((section_of(cls),), d.name)] = d.flag
    for cls, obj in built.items():
        tables.setdefault((section_of(cls),), {}).update(to_mapping(obj))
    own = {}
    for p in command.configurable_params():
        v = ctx.params.get(p.name)
        if isinstance(v, tuple) and not p.multiple:
            v = list(v)
        own[p.name] = list(v) if isinstance(v, tuple) else v
    if own:
        tables.setdefault(command.config_path(ctx), {}).update(own)
    lines = [f"# shapesil {' '.join(command.config_path(ctx))}: the options in effect "
             "(defaults, then --config, then flags)", f'format = "{CONFIG_FORMAT}"']
    for key, values in tables.items():
        lines += ["", f"[{'.'.join(key)}]"]
        for k, v in values.items():
            flag = flags.get((key, k))
            note = f"  # {flag}" if flag else ""
            if v is None or (isinstance(v, list) and not v):
                lines.append(f"# {k} =   (not set){note}")
            else:
                lines.append(f"{k} = {_toml_value(v)}{note}")
    return "\n".join(lines) + "\n"


# --- the config schema, built from the declarations ------------------------------------------

def _click_schema(p):
    t = p.type
    if isinstance(p, click.Option) and p.is_flag and not p.count:
        out = {"type": "boolean"}
    elif isinstance(t, click.IntRange) or t is click.INT or p.count:
        out = {"type": "integer"}
        if isinstance(t, click.IntRange):
            if t.min is not None:
                out["minimum"] = t.min
            if t.max is not None:
                out["maximum"] = t.max
    elif isinstance(t, click.FloatRange) or t is click.FLOAT:
        out = {"type": "number"}
        if isinstance(t, click.FloatRange):
            if t.min is not None:
                out["exclusiveMinimum" if t.min_open else "minimum"] = t.min
            if t.max is not None:
                out["exclusiveMaximum" if t.max_open else "maximum"] = t.max
    elif isinstance(t, click.Choice):
        out = {"type": "string", "enum": list(t.choices)}
    elif isinstance(t, Numbers):
        out = {"anyOf": [{"type": "array", "items": {"type": "number"}, "minItems": t.count, "maxItems": t.count},
                         {"type": "string"}]}
    elif isinstance(t, click.Tuple):
        out = {"type": "array", "minItems": len(t.types), "maxItems": len(t.types)}
    else:
        out = {"type": "string"}
    if p.multiple:
        out = {"type": "array", "items": out}
    if p.help:
        out["description"] = p.help
    return out


def config_schema(commands):
    """The config file's JSON Schema for ``commands``: {path tuple: ShapesilCommand}."""
    from stages.stage_options import json_schema

    props = {"format": {"const": CONFIG_FORMAT}}
    for path, cmd in sorted(commands.items()):
        for cls in cmd.stage_classes:
            sec = section_of(cls)
            have = props.setdefault(sec, {"type": "object", "additionalProperties": False, "properties": {}})
            have["properties"].update(json_schema(cls)["properties"])
        own = {p.name: _click_schema(p) for p in cmd.configurable_params()}
        if own:
            node = props
            for name in path[:-1]:
                node = node.setdefault(name, {"type": "object", "additionalProperties": False,
                                              "properties": {}})["properties"]
            table = node.setdefault(path[-1], {"type": "object", "additionalProperties": False, "properties": {}})
            table["properties"].update(own)
    return {"$schema": "https://json-schema.org/draft/2020-12/schema",
            "title": "shapesil config file (TOML), shapesil.config/1",
            "type": "object", "additionalProperties": False, "properties": props}
