"""``ShapesilCommand``, the class every command is: the shared options, the stage options built
from defaults < config file < flags, ``--config`` and ``--print-config``, the grouped help."""

from __future__ import annotations

import dataclasses
import sys

import click
from click.core import ParameterSource

from stages.errors import ShapesilError
from stages.stage_options import declared, section_of

from .config_file import config_defaults, config_text, read_config
from .logs import setup_logging, verbosity, warn
from .stage_flags import SEP, alias_name, click_option_for

# parameters that name this run's inputs and outputs, never read from a config file
NOT_CONFIGURABLE = {"output", "overwrite", "config", "print_config", "verbose", "quiet", "help", "resume", "camera_password"}  # a secret stays out of config files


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
                extra += [click_option_for(d, alias, alias_name(d, i), hidden=True)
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
        return [p for p in self.params if SEP in (p.name or "")]

    def configurable_params(self):
        """This command's own options a config file may set."""
        return [p for p in self.params if isinstance(p, click.Option) and SEP not in p.name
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
        group_doc = find_meta(ctx, "shapesil.config_doc")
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
        verbose, quiet = verbosity(ctx)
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
                name = d.section + SEP + d.name
                value = ctx.params.get(name)
                for i, alias in enumerate(d.spec.aliases):
                    aval = ctx.params.get(alias_name(d, i))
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
                stage_of[d.section + SEP + d.name] = section_of(cls)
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


def find_meta(ctx, key):
    c = ctx
    while c is not None:
        if key in c.meta:
            return c.meta[key]
        c = c.parent
    return None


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
