"""The config file (TOML, ``shapesil.config/1``): reading and checking it against the shipped schema,
the click defaults it gives a command, and ``--print-config``'s text."""

from __future__ import annotations

import json
import math
import tomllib
from pathlib import Path

from stages.errors import ShapesilError
from stages.stage_options import declared, section_of, to_mapping

from .stage_flags import SEP

CONFIG_FORMAT = "shapesil.config/1"
CONFIG_SCHEMA = Path(__file__).with_name("config.schema.json")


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
            out[section_of(cls) + SEP + k] = v
    own = doc
    for name in path:
        own = own.get(name) or {} if isinstance(own, dict) else {}
    names = {p.name for p in command.configurable_params()}
    for k, v in own.items():
        if k in names:
            out[k] = v
    return out


def toml_value(v):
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
        return toml_value(v.tolist())
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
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
                lines.append(f"{k} = {toml_value(v)}{note}")
    return "\n".join(lines) + "\n"
