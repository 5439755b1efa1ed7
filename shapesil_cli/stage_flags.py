"""A stage's declared options (``stages/stage_options.py``) as click options: one flag per declaration,
its type, range, default shown in the help, and deprecated aliases."""

from __future__ import annotations

import dataclasses

import click

from stages.errors import ShapesilError
from stages.stage_options import check_value

SEP = "__"  # click parameter name of a stage option: <section>__<field>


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
    name = name or d.section + SEP + d.name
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


def alias_name(d, i):
    return f"{d.section}{SEP}{d.name}{SEP}alias{i}"
