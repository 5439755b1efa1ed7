"""Build ``shapesil_cli/config.schema.json`` from the option declarations.

    python -m shapesil_cli.config_schema      # or: make config-schema

The schema ships with the package and ``--config`` validates against it; a test
checks that the shipped file equals what this module builds, so a new option
cannot be missing from it.
"""

from __future__ import annotations

import importlib
import json

import click

from stages.stage_options import json_schema, section_of

from .command import ShapesilCommand
from .config_file import CONFIG_FORMAT, CONFIG_SCHEMA
from .main import COMMANDS
from .plain_options import Numbers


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


def all_commands():
    """{command path tuple: ShapesilCommand} for every command, subcommands included."""
    out = {}
    for name, (module, attr, _) in COMMANDS.items():
        cmd = getattr(importlib.import_module(module), attr)
        stack = [((name,), cmd)]
        while stack:
            path, c = stack.pop()
            if isinstance(c, click.Group):
                stack += [(path + (n,), sub) for n, sub in c.commands.items()]
            elif isinstance(c, ShapesilCommand):
                out[path] = c
    return out


def schema_text():
    return json.dumps(config_schema(all_commands()), indent=2, sort_keys=False) + "\n"


def main():
    CONFIG_SCHEMA.write_text(schema_text())
    print(CONFIG_SCHEMA)


if __name__ == "__main__":
    main()
