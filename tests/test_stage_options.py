"""The options model: one declaration per option, the same flag in every command that
runs the stage, config files that round-trip, and the shipped schema kept in step."""

from __future__ import annotations

import json
import re
from dataclasses import dataclass

import click
import pytest
from click.testing import CliRunner

from shapesil_cli.config_schema import all_commands, schema_text
from shapesil_cli.main import cli
from shapesil_cli.options import CONFIG_SCHEMA
from shapesil_cli.reconstruct import PIPELINE
from stages.batch import BatchOptions
from stages.carve import CarveOptions
from stages.errors import ShapesilError
from stages.fit import FitOptions
from stages.refine import RefineOptions
from stages.segment import SegmentOptions
from stages.stage_options import check_value, declared, from_mapping, option, to_mapping

STAGE_CLASSES = (SegmentOptions, CarveOptions, FitOptions, RefineOptions)


def run(*args):
    return CliRunner().invoke(cli, [str(a) for a in args])


def help_flags(text):
    return set(re.findall(r"(?<![\w-])(--[a-z][a-z0-9-]*)", text))


# --- declarations -----------------------------------------------------------------------------

def test_flags_are_unique_across_the_chained_stages_and_follow_the_naming_rule():
    seen = {}
    for cls in PIPELINE + (BatchOptions,):
        for d in declared(cls):
            for flag in (d.flag,) + d.spec.aliases:
                assert flag not in seen, f"{flag} is declared by {seen[flag]} and {d.section}"
                seen[flag] = d.section
            plain = "--" + d.name.replace("_", "-")
            prefixed = f"--{d.section}-" + d.name.replace("_", "-")
            if d.spec.flag is None:
                assert d.flag in (plain, prefixed)
    assert "--points" in seen and "--dilate" in seen and "--refine-e-min" in seen and "--fit-e-min" in seen


def test_every_option_has_help_a_default_and_a_range_or_choices():
    for cls in PIPELINE + (BatchOptions,):
        for d in declared(cls):
            assert d.spec.help and d.spec.help.endswith("."), (d.section, d.name)
            if d.spec.kind in ("int", "float"):
                assert d.spec.min is not None and d.spec.max is not None, (d.section, d.name)
                # None: "decided from the data" (say what in the help); otherwise within the range
                assert d.default is None or d.spec.min <= d.default <= d.spec.max, (d.section, d.name)
            check_value(d, d.default, "defaults")  # every default passes its own checks


def test_check_value_names_the_problem():
    d = {x.name: x for x in declared(CarveOptions)}
    assert check_value(d["points"], 3000, "f") == 3000
    assert check_value(d["points"], 3000.0, "f") == 3000
    for bad, msg in [(5, "points must be at least 20"), (2.5, "whole number"), (True, "must be a number"),
                     ("many", "must be a number"), (float("inf"), "must be finite"), (10**8, "must be at most 1e\\+07")]:
        with pytest.raises(ShapesilError, match=msg):
            check_value(d["points"], bad, "f")
    seg = {x.name: x for x in declared(SegmentOptions)}
    with pytest.raises(ShapesilError, match="method must be one of auto, color, nonblack"):
        check_value(seg["method"], "magic", "f")


def test_from_mapping_and_to_mapping_round_trip():
    opt = from_mapping(RefineOptions, {"points": 300, "poses": False, "loss": "huber"}, "cfg")
    assert (opt.points, opt.poses, opt.loss) == (300, False, "huber")
    assert from_mapping(RefineOptions, to_mapping(opt), "cfg") == opt
    with pytest.raises(ShapesilError, match="unknown option"):
        from_mapping(RefineOptions, {"pointz": 3}, "cfg")


def test_declarations_reject_mutable_defaults_and_unknown_kinds():
    with pytest.raises(ValueError, match="tuple"):
        @dataclass
        class Bad:
            SECTION = "bad"
            xs: list = option([1, 2], "Numbers.")
    with pytest.raises(ValueError, match="cannot infer"):
        option(None, "No kind.")


def test_floats_options_parse_comma_separated_and_repeat():
    @dataclass
    class Vp:
        SECTION = "vp"
        sigma: tuple = option((0.2, 0.002), "DEG,FRACTION.", count=2, min=0.0, max=10.0)
        viewpoint: tuple = option((), "X,Y,Z.", count=3, multiple=True, min=-1e6, max=1e6)

    d = {x.name: x for x in declared(Vp)}
    assert check_value(d["sigma"], "0.5,0.01", "f") == (0.5, 0.01)
    assert check_value(d["viewpoint"], [[1, 2, 3], "4,5,6"], "f") == ((1.0, 2.0, 3.0), (4.0, 5.0, 6.0))
    with pytest.raises(ShapesilError, match="needs 2 numbers"):
        check_value(d["sigma"], "1,2,3", "f")


# --- the command line --------------------------------------------------------------------------

@pytest.mark.parametrize("command", ["reconstruct", "batch"])
def test_reconstruct_and_batch_list_every_stage_option_and_config(command):
    r = run(command, "--help")
    assert r.exit_code == 0, r.output
    flags = help_flags(r.output)
    for cls in STAGE_CLASSES:
        for d in declared(cls):
            assert d.flag in flags, f"{command} --help lacks {d.flag} ({d.section})"
    assert {"--config", "--print-config", "--no-refine", "--verbose", "--quiet"} <= flags
    for title in ("Segment options", "Carve options", "Fit options", "Refine options", "Common options"):
        assert title in r.output


@pytest.mark.parametrize("command,classes", [("segment", (SegmentOptions,)), ("carve", (CarveOptions,)),
                                             ("fit", (FitOptions, RefineOptions))])
def test_each_stage_command_offers_the_same_flags_as_reconstruct(command, classes):
    own = help_flags(run(command, "--help").output)
    rec = help_flags(run("reconstruct", "--help").output)
    for cls in classes:
        for d in declared(cls):
            assert d.flag in own and d.flag in rec


def test_every_command_takes_config_and_print_config():
    for path, cmd in all_commands().items():
        r = run(*path, "--help")
        assert r.exit_code == 0, (path, r.output)
        assert "--config" in r.output and "--print-config" in r.output, path
        r = run(*path, "--print-config")  # no inputs needed to print the options
        assert r.exit_code == 0, (path, r.output)
        assert 'format = "shapesil.config/1"' in r.output


def test_print_config_round_trips_and_flags_override_the_file(tmp_path):
    r = run("reconstruct", "--print-config")
    assert r.exit_code == 0 and r.stderr == ""
    cfg = tmp_path / "cfg.toml"
    cfg.write_text(r.output.replace("points = 2000", "points = 3000").replace("dilate = 0", "dilate = 2"))
    again = run("reconstruct", "--config", cfg, "--print-config")
    assert again.exit_code == 0, again.output
    assert again.output == cfg.read_text()  # the file's values are what is in effect
    flag = run("reconstruct", "--config", cfg, "--points", "500", "--print-config")
    assert "points = 500" in flag.output and "dilate = 2" in flag.output
    group = run("--config", cfg, "reconstruct", "--print-config")  # also before the command name
    assert group.output == cfg.read_text()
    # the same [carve] table reaches every command that carves
    assert "points = 3000" in run("carve", "--config", cfg, "--print-config").output
    assert "points = 3000" in run("batch", "--config", cfg, "--print-config").output


def test_config_values_reach_the_run_and_are_recorded(tmp_path, sample_capture):
    cfg = tmp_path / "cfg.toml"
    cfg.write_text('format = "shapesil.config/1"\n[carve]\npoints = 700\n[refine]\nretries = 2\n')
    r = run("-q", "--config", cfg, "reconstruct", sample_capture, "-o", tmp_path / "out", "--retries", "1")
    assert r.exit_code == 0, r.output
    doc = json.loads((tmp_path / "out" / "superquadric.json").read_text())
    opts = doc["fit"]["options"]
    assert opts["carve"]["points"] == 700 and opts["refine"]["retries"] == 1
    assert doc["fit"]["carve"]["options"]["points"] == 700


@pytest.mark.parametrize("text,message", [
    ("[carve]\npointz = 3\n", "carve: Additional properties are not allowed ('pointz'"),
    ("[carve]\npoints = 5\n", "carve.points: 5 is less than the minimum of 20"),
    ("[carve\n", "not valid TOML"),
    ('format = "shapesil.config/9"\n', "newer than this shapesil reads"),
    ('format = "shapesil.views/1"\n', "expected 'shapesil.config/1'"),
    ("[nonsense]\nx = 1\n", "Additional properties are not allowed ('nonsense'"),
])
def test_a_bad_config_file_is_one_line_naming_the_file(tmp_path, text, message):
    cfg = tmp_path / "bad.toml"
    cfg.write_text(text)
    r = run("reconstruct", "--config", cfg, "--print-config")
    assert r.exit_code == 1 and message in r.output and str(cfg) in r.output, r.output
    assert "Traceback" not in r.output


def test_a_missing_config_file(tmp_path):
    r = run("carve", "--config", tmp_path / "none.toml", "--print-config")
    assert r.exit_code == 1 and "no such config file" in r.output


def test_the_shipped_config_schema_is_the_generated_one():
    assert CONFIG_SCHEMA.read_text() == schema_text(), "run `make config-schema`"


def test_group_level_verbosity_reaches_the_command(tmp_path, sample_capture):
    r = run("-v", "carve", sample_capture, "-o", tmp_path / "c.ply")
    assert r.exit_code == 0, r.output
    assert "carve" in r.stderr  # -v says what the stage did
    q = run("-q", "carve", sample_capture, "-o", tmp_path / "d.ply")
    assert q.exit_code == 0 and q.stderr == ""


# --- every option of every command: print -> read -> print, and the run sees the values ----------

def _non_default_value(p):
    """A command-line value for click option ``p`` that is not its default (one item if repeatable)."""
    from shapesil_cli.options import Numbers

    t = p.type
    stage = _declared_of(p)
    default = stage.default if stage is not None else p.default
    if p.opts[0] in EXAMPLES:
        return EXAMPLES[p.opts[0]]
    if p.is_flag and not p.count:
        return None  # given as the flag that is not the default (see _args_for)
    if p.count:
        return "2"
    if isinstance(t, Numbers):
        return ",".join(["0.5"] * (t.count - 1) + ["0.25"])
    if isinstance(t, click.Choice):
        return next(c for c in t.choices if c != default)
    if isinstance(t, click.IntRange):
        lo = t.min if t.min is not None else 0
        v = lo + 1 if default != lo + 1 else lo + 2
        return str(min(v, t.max) if t.max is not None else v)
    if isinstance(t, click.FloatRange):
        lo = t.min if t.min is not None else 0.0
        hi = t.max if t.max is not None else lo + 2.0
        v = lo + (hi - lo) * 0.375
        return repr(v if v != default else lo + (hi - lo) * 0.625)
    if stage is not None and stage.spec.kind == "floats":
        lo = stage.spec.min if stage.spec.min is not None else 0.0
        hi = stage.spec.max if stage.spec.max is not None else lo + 2.0
        vals = [lo + (hi - lo) * (0.25 + 0.125 * i) for i in range(stage.spec.count or 2)]
        return ",".join(repr(v) for v in vals)
    if stage is not None and stage.spec.kind == "str" and not stage.spec.choices:
        return STR_VALUES.get(stage.name, "text-value")
    return "some/path.json"


# options whose values have a form of their own
EXAMPLES = {"--board": "7x5", "--square": "20mm", "--marker": "15mm", "--tcp": "0,0,0.1", "--object": "nearest"}


def _declared_of(p):
    for cls in _ALL_STAGE_CLASSES:
        for d in declared(cls):
            if p.name == f"{d.section}__{d.name}":
                return d
    return None


def _all_stage_classes():
    out = []
    for cmd in all_commands().values():
        out += [c for c in cmd.stage_classes if c not in out]
    return tuple(out)


_ALL_STAGE_CLASSES = _all_stage_classes()


def _args_for(cmd):
    """{flag: [args]}: every stage option and configurable option of ``cmd`` set to a non-default value."""
    args = {}
    for p in cmd.stage_params() + cmd.configurable_params():
        if p.hidden:
            continue
        if p.is_flag and not p.count:
            d = _declared_of(p)
            default = d.default if d is not None else p.default
            on, off = (p.opts[0], p.secondary_opts[0]) if p.secondary_opts else (p.opts[0], None)
            args[p.opts[0]] = [off if default and off else on]
            continue
        args[p.opts[0]] = [p.opts[0], _non_default_value(p)]
    return args


def _flags_and_seed(path, cmd, tmp_path):
    """(flags, seed config) setting every option: an option the chosen values exclude on the command line
    (a colour threshold with another --segment-method) goes into the seed config, where it is allowed."""
    from shapesil_cli.options import toml_value as _toml_value

    args, seed = _args_for(cmd), {}
    cfg = tmp_path / "seed.toml"
    for _ in range(50):
        lines = ['format = "shapesil.config/1"']
        for section, values in seed.items():
            lines += [f"[{section}]"] + [f"{k} = {_toml_value(v)}" for k, v in values.items()]
        cfg.write_text("\n".join(lines) + "\n")
        flat = [a for v in args.values() for a in v]
        r = run(*path, "--config", cfg, *flat, "--print-config")
        m = re.search(r"Invalid value for '(--[a-z0-9-]+)': only applies", r.output)
        if r.exit_code == 0 or m is None:
            return flat, cfg, r
        p = next(q for q in cmd.stage_params() if m.group(1) in q.opts)
        d = _declared_of(p)
        text = args.pop(m.group(1))[-1]
        seed.setdefault(d.section, {})[d.name] = check_value(d, float(text) if d.spec.kind in ("int", "float")
                                                             else text, "seed")
    raise AssertionError("the options never settled")


def _required_arguments(cmd):
    return [f"arg{i}" for i, p in enumerate(cmd.params) if isinstance(p, click.Argument) and p.required]


# free-text options whose text has a grammar: a non-default value they accept
STR_VALUES = {"parts": "3", "dictionary": "DICT_4X4_50"}


@pytest.mark.parametrize("path", sorted(all_commands()), ids=" ".join)
def test_every_option_round_trips_through_a_config_file_and_reaches_the_run(path, tmp_path, monkeypatch):
    cmd = all_commands()[path]
    args, seed, first = _flags_and_seed(path, cmd, tmp_path)
    assert first.exit_code == 0, (args, first.output)
    defaults = run(*path, "--print-config").output
    changed = {line for line in first.output.splitlines() if "=" in line and not line.startswith("#")}
    unchanged = changed & set(defaults.splitlines())
    assert unchanged <= {'format = "shapesil.config/1"'}, f"options left at their defaults: {unchanged}"
    cfg = tmp_path / "rt.toml"
    cfg.write_text(first.output)
    again = run(*path, "--config", cfg, "--print-config")
    assert again.exit_code == 0, again.output
    assert again.output == first.output
    # the run gets the same values from the file as from the flags
    seen = []
    monkeypatch.setattr(cmd, "callback", lambda **kw: seen.append(kw))
    inputs = _required_arguments(cmd)
    out = ["-o", str(tmp_path / "out")] if any(p.name == "output" for p in cmd.params) else []
    by_flags = run(*path, "--config", seed, *inputs, *out, *args)
    by_file = run(*path, "--config", cfg, *inputs, *out)
    assert by_flags.exit_code == 0 and by_file.exit_code == 0, (by_flags.output, by_file.output)
    assert len(seen) == 2 and _plain(seen[0]) == _plain(seen[1])


def _plain(v):
    """Values a callback receives made comparable (numpy arrays as lists, options objects as dicts)."""
    import dataclasses

    if hasattr(v, "tolist"):
        return v.tolist()
    if dataclasses.is_dataclass(v):
        return {f.name: _plain(getattr(v, f.name)) for f in dataclasses.fields(v)}
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    return v
