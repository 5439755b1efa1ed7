"""Reading and writing shapesil's files: versioned JSON, PLY point clouds, PNG masks.

Every JSON file carries ``"format": "shapesil.<kind>/<version>"``; readers check the
kind, refuse newer versions, migrate older ones, and validate against the JSON
Schema shipped in ``stages/formats/schemas/<kind>.schema.json``. Paths inside a JSON file are
relative to that file. Every write is atomic (temporary file in the same folder,
then rename), so a failed stage leaves nothing half-written.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
import re
import shutil
import tempfile
from functools import lru_cache
from pathlib import Path

import numpy as np

from stages.errors import ShapesilError

# kind -> newest version this code writes and reads
FORMAT_VERSIONS = {
    "views": 1,
    "superquadric": 2,   # 2: a list of parts (1: one superquadric; migrated on read)
    "truth": 1,
    "scene": 1,
    "camera": 1,
    "handeye": 1,
    "evaluation": 1,
    "batch": 1,
    "batch_summary": 1,
    "batch_run": 1,
    "cloud": 1,    # the JSON comment in cloud.ply's header
    "output": 1,   # a folder output's manifest (MANIFEST_NAME)
    "gripper": 1,
    "grasps": 1,
}

_FORMAT_RE = re.compile(r"^shapesil\.([a-z_]+)/(\d+)$")
SCHEMA_DIR = Path(__file__).with_name("schemas")


def _umask():
    mask = os.umask(0)
    os.umask(mask)
    return mask


_UMASK = _umask()


def format_string(kind):
    return f"shapesil.{kind}/{FORMAT_VERSIONS[kind]}"


# --- outputs: checks, atomic writes, ownership -------------------------------

# A folder output carries this manifest: which command wrote which of its files, so
# ``--overwrite`` replaces exactly those and leaves everything else alone.
# --- length units --------------------------------------------------------------

# Metres per unit, under the one name every file and output uses.
LENGTH_UNITS = {"m": 1.0, "dm": 0.1, "cm": 0.01, "mm": 0.001, "um": 1e-6, "in": 0.0254, "ft": 0.3048}
_UNIT_NAMES = {
    "meter": "m", "meters": "m", "metre": "m", "metres": "m",
    "decimeter": "dm", "decimeters": "dm", "decimetre": "dm", "decimetres": "dm",
    "centimeter": "cm", "centimeters": "cm", "centimetre": "cm", "centimetres": "cm",
    "millimeter": "mm", "millimeters": "mm", "millimetre": "mm", "millimetres": "mm",
    "micrometer": "um", "micrometers": "um", "micrometre": "um", "micrometres": "um", "µm": "um", "micron": "um",
    "microns": "um", "inch": "in", "inches": "in", "foot": "ft", "feet": "ft",
}


def normalise_units(units, what="units"):
    """The one name of a length unit (``"meter"`` -> ``"m"``, ``"Millimetres"`` -> ``"mm"``), or
    ShapesilError naming ``what``: every reader normalises a file's ``units`` so that files
    saying the same unit in other words agree."""
    key = str(units).strip().lower() if isinstance(units, str) else None
    key = _UNIT_NAMES.get(key, key)
    if key not in LENGTH_UNITS:
        raise ShapesilError(f"{what}: unknown length unit {units!r} (known: {', '.join(LENGTH_UNITS)}, or their "
                            "names: metre, millimetre, ...)")
    return key


def metres_per(units, what="units"):
    """Metres per one ``units`` (any name ``normalise_units`` knows)."""
    return LENGTH_UNITS[normalise_units(units, what)]


MANIFEST_NAME = ".shapesil-output.json"
_TMP_TAG = ".tmp-"  # temporaries: .<name>.tmp-<pid>-<random>


def pid_alive(pid):
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def clean_stale_temporaries(folder, name=None):
    """Remove temporaries a killed shapesil process left in ``folder`` (its pid is gone)."""
    folder = Path(folder)
    prefix = f".{name}{_TMP_TAG}" if name else "."
    try:
        entries = list(folder.iterdir())
    except OSError:
        return
    for e in entries:
        if not e.name.startswith(prefix) or _TMP_TAG not in e.name:
            continue
        pid = e.name.rsplit(_TMP_TAG, 1)[1].split("-", 1)[0]
        if pid.isdigit() and int(pid) != os.getpid() and not pid_alive(int(pid)):
            if e.is_dir() and not e.is_symlink():
                shutil.rmtree(e, ignore_errors=True)
            else:
                with contextlib.suppress(OSError):
                    e.unlink()


def _os_error(path, exc, doing="write"):
    reason = exc.strerror or str(exc)
    if isinstance(exc, PermissionError):
        reason = "permission denied"
    return ShapesilError(f"{path}: cannot {doing} ({reason})")


@contextlib.contextmanager
def atomic_path(path):
    """Yield a temporary path beside ``path``; rename it onto ``path`` on success.

    On an exception the temporary file is removed and ``path`` is untouched. A
    folder that cannot be written is a ShapesilError naming the path.
    """
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}{_TMP_TAG}{os.getpid()}-", suffix=".tmp", dir=path.parent)
        os.close(fd)
    except FileExistsError:
        raise ShapesilError(f"{path}: cannot write here: {_file_ancestor(path)} is a file, not a folder") from None
    except NotADirectoryError:
        raise ShapesilError(f"{path}: cannot write here: {_file_ancestor(path)} is a file, not a folder") from None
    except OSError as exc:
        raise _os_error(path, exc) from None
    try:
        yield Path(tmp)
        os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp makes 0600; outputs get ordinary permissions
        if path.is_dir():
            raise ShapesilError(f"{path}: is a folder; give a file name")
        os.replace(tmp, path)
    except OSError as exc:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise _os_error(path, exc) from None
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def _file_ancestor(path):
    for a in [Path(path)] + list(Path(path).parents):
        if a.exists() and not a.is_dir():
            return a
    return Path(path).parent


def _existing_ancestor(path):
    for a in Path(os.path.abspath(path)).parents:
        if a.exists():
            return a
    return Path("/")


def _within(inner, outer):
    try:
        Path(inner).resolve().relative_to(Path(outer).resolve())
        return True
    except ValueError:
        return False


# What a shapesil mesh carries so that it can be told apart (export writes it; written_kind reads it).
MESH_MARK = "shapesil mesh"


def written_kind(path):
    """What shapesil wrote at ``path``, from the file itself: a JSON format's kind (``"superquadric"``,
    ``"views"``, ...), ``"cloud"`` (a PLY with shapesil's header comment), ``"mesh"`` (an export's
    PLY/STL/OBJ/GLB), ``"urdf"``, ``"moveit"`` (grasp's MoveIt file); None for a file shapesil did
    not write (or cannot read)."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            head = f.read(4096)
    except OSError:
        return None
    mark = MESH_MARK.encode()
    if head.startswith(b"ply"):
        if b"\ncomment " + mark in head:
            return "mesh"
        return "cloud" if b"\ncomment shapesil" in head else None
    if head.startswith(mark) or head.startswith(b"# " + mark):  # STL header, OBJ comment
        return "mesh"
    if head.startswith(b"glTF"):
        return "mesh" if mark in head else None
    if b"<!-- shapesil export" in head[:400]:
        return "urdf"
    if head.startswith(b"# moveit_msgs/Grasp messages from shapesil grasp") or \
            re.match(rb'\{\s*"grasps"\s*:\s*\[\s*\{\s*"id"\s*:\s*"shapesil_', head):
        return "moveit"
    m = re.search(rb'"format"\s*:\s*"shapesil\.([a-z_]+)/', head)
    return m.group(1).decode() if m else None


def is_shapesil_file(path):
    """Did shapesil write this file? (its content says so: see ``written_kind``)"""
    return written_kind(path) is not None


def manifest_owner(path):
    """The command the manifest of ``path``'s folder says wrote ``path`` (None if no manifest names it)."""
    path = Path(path)
    for folder in [path.parent] + list(path.parent.parents)[:3]:
        written = read_manifest(folder)
        try:
            name = path.resolve().relative_to(folder.resolve()).as_posix()
        except ValueError:
            continue
        for command, files in written.items():
            if name in files:
                return command
        if written:
            return None
    return None


def read_manifest(folder):
    """{command: [relative file paths]} a folder output's manifest records ({} if none)."""
    try:
        doc = json.loads((Path(folder) / MANIFEST_NAME).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}
    written = doc.get("written_by") if isinstance(doc, dict) else None
    if not isinstance(written, dict):
        return {}
    return {str(k): [str(f) for f in v if isinstance(f, str)] for k, v in written.items() if isinstance(v, list)}


def is_shapesil_output(folder):
    """A folder shapesil wrote into: it has a manifest, a top-level file shapesil wrote, or only
    shapesil output folders in it (``out/`` after ``make demo`` wrote ``out/demo/``)."""
    folder = Path(folder)
    if (folder / MANIFEST_NAME).is_file():
        return True
    try:
        entries = [e for e in folder.iterdir() if _TMP_TAG not in e.name]
        if any(e.is_file() and is_shapesil_file(e) for e in entries):
            return True
        return bool(entries) and all(e.is_dir() and (e / MANIFEST_NAME).is_file() for e in entries)
    except OSError:
        return False


def check_not_input(path, inputs=(), input_folders=(), folder=False):
    """Refuse an output that is or holds one of ``inputs``, or lies inside one of ``input_folders``."""
    path = Path(path)
    what = "folder" if folder else "file"
    for i in inputs:
        if i is None:
            continue
        if _within(i, path):
            same = Path(i).resolve() == path.resolve()
            raise ShapesilError(f"{path}: {'is' if same else 'holds'} an input of this command ({i}); "
                                f"choose another output {what}")
    for d in input_folders:
        if d is not None and _within(path, d):
            raise ShapesilError(f"{path}: lies inside the input folder {d}; choose an output {what} outside it")


def check_output(path, overwrite=False, folder=False, inputs=(), input_folders=(), command=None, writes=None,
                 replaces=()):
    """Refuse an unsafe output before any work is done (nothing is touched here).

    path : the output (a file, or a folder when ``folder``)
    inputs : files and folders the command reads; the output may not be one of
        them nor hold one of them
    input_folders : folders the command reads as a whole; the output may not lie
        inside one either
    command : the command writing (a folder's manifest, or a file's, names who wrote what)
    replaces : other commands whose folder output this one may replace (batch runs reconstruct in
        each dataset's folder, then writes its own files beside)
    writes : for a file output, (kind, suffixes): what the command writes there (``written_kind``'s
        names) and the file name endings that fit it
    One overwrite rule: an existing output needs ``overwrite``, and even then is replaced only when
    shapesil wrote it, as this command's own: a file whose content is of the kind the command
    writes (and that the folder's manifest does not give to another command); a folder that is a
    shapesil output (``is_shapesil_output``) and, when it has a manifest, one this command wrote
    into. A file name whose suffix does not fit what is written is refused. Every refusal says
    what would work, and never suggests --overwrite where --overwrite would be refused too.
    Returns ``Path(path)``.
    """
    path = Path(path)
    check_not_input(path, inputs, input_folders, folder)
    anc = _existing_ancestor(path) if not path.exists() else None
    if anc is not None and not anc.is_dir():
        raise ShapesilError(f"{path}: cannot write here: {anc} is a file, not a folder")
    if folder:
        if path.exists() and not path.is_dir():
            raise ShapesilError(f"{path}: exists and is a file; this command writes a folder there")
        if path.is_dir():
            try:
                entries = [e for e in path.iterdir() if _TMP_TAG not in e.name]
            except OSError as exc:
                raise _os_error(path, exc, "read") from None
            if entries:
                if not is_shapesil_output(path):
                    names = ", ".join(sorted(e.name + ("/" if e.is_dir() else "") for e in entries)[:3])
                    raise ShapesilError(f"{path}: holds files shapesil did not write ({names}); choose a new or "
                                        "empty folder")
                owners = sorted(read_manifest(path))
                if command is not None and owners and not set(owners) & {command, *replaces}:
                    raise ShapesilError(f"{path}: holds the output of shapesil {', '.join(owners)}, which this "
                                        f"command ({command}) does not replace; choose a new or empty folder")
                if not overwrite:
                    raise ShapesilError(f"{path}: already exists and is not empty (use --overwrite to replace "
                                        "the files this command writes there; nothing else is touched)")
            if not os.access(path, os.W_OK | os.X_OK):
                raise ShapesilError(f"{path}: cannot write (permission denied)")
    else:
        if path.is_dir():
            raise ShapesilError(f"{path}: is a folder; give a file name")
        kind, suffixes = writes if writes is not None else (None, ())
        if suffixes and path.suffix.lower() not in suffixes:
            raise ShapesilError(f"{path}: this command writes a {kind} file ({' or '.join(suffixes)}); a name "
                                f"ending in {path.suffix or '(no suffix)'!r} would say otherwise: choose a "
                                f"{suffixes[0]} name")
        if path.exists():
            found = written_kind(path)
            owner = manifest_owner(path)
            if found is None:
                raise ShapesilError(f"{path}: already exists and shapesil did not write it; --overwrite replaces "
                                    "only files shapesil wrote: move it away or choose another name")
            if kind is not None and found != kind:
                raise ShapesilError(f"{path}: already exists and is a shapesil {found} file, not the {kind} file "
                                    "this command writes: choose another name")
            if owner is not None and command is not None and owner != command:
                raise ShapesilError(f"{path}: shapesil {owner} wrote it (its folder's manifest says so), not this "
                                    f"command ({command}): choose another name")
            if not overwrite:
                raise ShapesilError(f"{path}: already exists (use --overwrite to replace it)")
    target = path if path.is_dir() else (path.parent if path.parent.exists() else anc)
    if target is not None and target.is_dir() and not os.access(target, os.W_OK | os.X_OK):
        raise ShapesilError(f"{path}: cannot write there ({target}: permission denied)")
    return path


def _files_under(folder):
    out = []
    for dirpath, _, files in os.walk(folder):
        for f in files:
            out.append((Path(dirpath) / f).relative_to(folder).as_posix())
    return sorted(out)


@contextlib.contextmanager
def atomic_dir(path, overwrite=False, command="shapesil", prune="command", replaces=()):
    """Yield a temporary folder; on success put its files into ``path``.

    A new (or empty) ``path`` appears complete or not at all. An existing one
    (``overwrite``, and a shapesil output: see ``check_output``) keeps every file
    this command did not write: the new files replace their namesakes, files this
    ``command`` wrote last time and no longer writes are removed (with
    ``prune="shapesil"``: every file any shapesil command wrote there), and the
    manifest records who wrote what. Nothing is moved until the new files are
    complete, and a namesake that shapesil did not write is never replaced.
    """
    path = Path(path)
    check_output(path, overwrite, folder=True, command=command, replaces=replaces)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        clean_stale_temporaries(path.parent, path.name)
        tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}{_TMP_TAG}{os.getpid()}-", suffix=".tmp", dir=path.parent))
    except OSError as exc:
        raise _os_error(path, exc) from None
    try:
        yield tmp
        _commit_dir(tmp, path, command, prune)
    except OSError as exc:
        raise _os_error(path, exc) from None
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _write_manifest(folder, written):
    text = dumps({"format": "shapesil.output/1", "written_by": written})
    (Path(folder) / MANIFEST_NAME).write_text(text, encoding="utf-8")


def _commit_dir(tmp, path, command, prune):
    new_files = [f for f in _files_under(tmp) if f != MANIFEST_NAME]
    fresh = not path.exists() or not any(e for e in path.iterdir() if _TMP_TAG not in e.name)
    if fresh:
        _write_manifest(tmp, {command: new_files})
        os.chmod(tmp, 0o777 & ~_UMASK)
        if path.exists():
            path.rmdir()
        os.replace(tmp, path)
        return
    written = read_manifest(path)
    known = {f for files in written.values() for f in files}
    conflicts = []
    for f in new_files:
        dst = path / f
        if dst.is_dir() and not dst.is_symlink():
            conflicts.append(f"{f} (a folder)")
        elif dst.exists() and f not in known and not is_shapesil_file(dst):
            conflicts.append(f)
    if conflicts:
        raise ShapesilError(f"{path}: would replace {', '.join(conflicts[:3])}, which shapesil did not write; "
                            "nothing was changed (move it away or choose another folder)")
    for f in new_files:
        dst = path / f
        dst.parent.mkdir(parents=True, exist_ok=True)
        os.replace(tmp / f, dst)
    stale = set(written.get(command, []))
    if prune == "shapesil":
        stale |= known
        stale |= {e.name for e in path.iterdir() if e.is_file() and is_shapesil_file(e)}
    for f in sorted(stale - set(new_files)):
        with contextlib.suppress(OSError):
            (path / f).unlink()
        parent = (path / f).parent
        while parent != path and parent.is_dir() and not any(parent.iterdir()):
            parent.rmdir()
            parent = parent.parent
    new_set = set(new_files)
    written = {k: [f for f in v if f not in new_set and f not in stale] for k, v in written.items()}
    written[command] = new_files
    written = {k: v for k, v in written.items() if v}
    with atomic_path(path / MANIFEST_NAME) as tmpm:
        tmpm.write_text(dumps({"format": "shapesil.output/1", "written_by": written}), encoding="utf-8")


_UNSAFE_NAME = re.compile(r"[^A-Za-z0-9._-]+")


def safe_file_names(names, suffix, empty="view"):
    """One distinct, filesystem-safe file name per name (``../../x`` becomes ``x``), with
    ``suffix``; names that clean to the same text, ignoring case, get _2, _3 ..."""
    out, used = [], set()
    for name in names:
        base = _UNSAFE_NAME.sub("_", str(name)).strip("._") or empty
        cand, k = base, 1
        while cand.lower() in used:
            k += 1
            cand = f"{base}_{k}"
        used.add(cand.lower())
        out.append(cand + suffix)
    return out


def write_bytes(path, data):
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


# --- JSON ----------------------------------------------------------------------

def _jsonable(obj):
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, (np.floating,)):
        return float(obj)
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (np.bool_,)):
        return bool(obj)
    if isinstance(obj, Path):
        return str(obj)
    return obj


_NUMBER_LIST = re.compile(r"\[\s+((?:[-+0-9.eE]+,\s+)*[-+0-9.eE]+)\s+\]")


def dumps(obj):
    """Indented JSON with innermost lists of numbers on one line (matrices stay readable)."""
    text = json.dumps(_jsonable(obj), indent=2, allow_nan=False)
    return _NUMBER_LIST.sub(lambda m: "[" + ", ".join(x.strip() for x in m.group(1).split(",")) + "]", text) + "\n"


def write_json(path, obj):
    """Write ``obj`` as JSON atomically (numpy arrays and scalars converted).

    Parameters
    ----------
    path : str or Path
        The file to write; a temporary file beside it is renamed over it.
    obj : dict
        A document (shapesil documents carry ``"format": "shapesil.<kind>/<version>"``).

    Returns
    -------
    None
    """
    try:
        text = dumps(obj)
    except ValueError as exc:  # NaN or infinity
        raise ShapesilError(f"{path}: refusing to write non-finite numbers ({exc})") from None
    write_bytes(path, text.encode())


def read_text(path, what="a file"):
    """A text file's contents (UTF-8, a BOM tolerated); errors name the file and say what was expected."""
    path = Path(path)
    try:
        return path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise ShapesilError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise ShapesilError(f"{path}: is a folder, expected {what}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ShapesilError(f"{path}: cannot read {what} ({exc})") from None


def load_json(path):
    """Parse a JSON file; errors name the file and the problem."""
    path = Path(path)
    text = read_text(path, "a JSON file")
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ShapesilError(f"{path}: malformed JSON ({exc.msg} at line {exc.lineno}, column {exc.colno})") from None
    except RecursionError:
        raise ShapesilError(f"{path}: nested too deeply to be a shapesil file") from None
    where = _non_finite(doc)
    if where is not None:
        loc, value = where
        raise ShapesilError(f"{path}: {loc or '(top level)'} is {value}, not a finite number") from None
    return doc


def _non_finite(doc, limit=100_000):
    """(JSON path, value) of the first NaN or infinity in a parsed document, or None."""
    stack = [("", doc)]
    seen = 0
    while stack and seen < 10 * limit:
        loc, v = stack.pop()
        seen += 1
        if isinstance(v, float) and not math.isfinite(v):
            return loc, ("NaN" if v != v else ("Infinity" if v > 0 else "-Infinity"))
        if isinstance(v, dict):
            stack += [(f"{loc}/{k}" if loc else str(k), x) for k, x in reversed(list(v.items()))]
        elif isinstance(v, list):
            stack += [(f"{loc}/{i}" if loc else str(i), x) for i, x in reversed(list(enumerate(v)))]
    return None


@lru_cache(maxsize=None)
def _schemas():
    return {p.name.split(".")[0]: json.loads(p.read_text()) for p in SCHEMA_DIR.glob("*.schema.json")}


@lru_cache(maxsize=None)
def _validator(kind):
    import jsonschema
    from referencing import Registry, Resource

    schemas = _schemas()
    registry = Registry().with_resources((s["$id"], Resource.from_contents(s)) for s in schemas.values())
    return jsonschema.Draft202012Validator(schemas[kind], registry=registry)


def validate(doc, kind, source, schema=None):
    """Validate a parsed document against the kind's JSON Schema (or the named older ``schema``)."""
    errors = sorted(_validator(schema or kind).iter_errors(doc), key=lambda e: list(e.absolute_path))
    if errors:
        err = errors[0]
        loc = "/".join(str(p) for p in err.absolute_path) or "(top level)"
        raise ShapesilError(f"{source}: invalid {kind} file at {loc}: {err.message}")


def check_format(doc, kind, source):
    """Check the ``format`` stamp; returns the version found."""
    if not isinstance(doc, dict):
        raise ShapesilError(f"{source}: expected a JSON object")
    fmt = doc.get("format")
    if fmt is None:
        raise ShapesilError(f"{source}: missing \"format\" (expected \"{format_string(kind)}\")")
    m = _FORMAT_RE.match(str(fmt))
    if not m:
        raise ShapesilError(f"{source}: unknown format {fmt!r} (expected \"{format_string(kind)}\")")
    found_kind, version = m.group(1), int(m.group(2))
    if found_kind != kind:
        raise ShapesilError(f"{source}: is a {found_kind!r} file, expected {kind!r} (\"{format_string(kind)}\")")
    if version > FORMAT_VERSIONS[kind]:
        raise ShapesilError(
            f"{source}: format {fmt!r} is newer than this shapesil reads "
            f"(up to version {FORMAT_VERSIONS[kind]}); upgrade shapesil"
        )
    if version < 1:
        raise ShapesilError(f"{source}: unknown version in format {fmt!r}")
    return version


# Migrations from older versions: kind -> {old_version: function(doc) -> doc of old_version + 1}.
# A kind's module registers its steps here (superquadric_file.py: superquadric 1 -> 2), so a
# reader keeps reading every older file; the mechanism is also tested with a made-up kind in
# tests/test_fileformats.py.
MIGRATIONS: dict[str, dict] = {}


def read_json(path, kind):
    """Read, version-check, migrate and validate a shapesil JSON file of ``kind``."""
    doc = load_json(path)
    version = check_format(doc, kind, path)
    while version < FORMAT_VERSIONS[kind]:
        if f"{kind}_v{version}" in _schemas():  # an older file's errors are told in its own layout
            validate(doc, kind, path, schema=f"{kind}_v{version}")
        step = MIGRATIONS.get(kind, {}).get(version)
        if step is None:
            raise ShapesilError(f"{path}: {kind} version {version} can no longer be read (no migration to "
                                f"version {version + 1})")
        doc = step(doc)
        version += 1
    doc["format"] = format_string(kind)
    validate(doc, kind, path)
    if "units" in doc:
        doc["units"] = normalise_units(doc["units"], f"{path}: units")
    return doc


def finite_array(value, shape, what):
    """Convert to a float array of ``shape`` (None entries allowed for any size) or raise."""
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ShapesilError(f"{what}: expected numbers") from None
    if len(arr.shape) != len(shape) or any(s is not None and s != a for s, a in zip(shape, arr.shape)):
        want = "x".join("N" if s is None else str(s) for s in shape)
        raise ShapesilError(f"{what}: expected shape {want}, got {'x'.join(map(str, arr.shape)) or 'a scalar'}")
    if not np.all(np.isfinite(arr)):
        raise ShapesilError(f"{what}: contains non-finite numbers")
    return arr


# --- PLY point clouds -------------------------------------------------------

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}


def write_ply(path, points, comments=()):
    """Write (N, 3) points as a binary little-endian PLY (x, y, z float32), atomically.

    Parameters
    ----------
    path : str or Path
        The file to write.
    points : (N, 3) float array
    comments : sequence of str, optional
        Written as PLY ``comment`` lines (no newlines inside).

    Returns
    -------
    None

    ``comments`` are written as PLY ``comment`` lines (no newlines inside).
    Coordinates are stored relative to nothing: float32 keeps ~7 digits, i.e.
    0.1 mm at metre-scale robot coordinates in mm, which is below what the
    carve stage resolves.
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    header = ["ply", "format binary_little_endian 1.0"]
    header += [f"comment {c}" for c in comments]
    header += [f"element vertex {len(points)}", "property float x", "property float y", "property float z", "end_header"]
    data = ("\n".join(header) + "\n").encode("ascii") + points.astype("<f4").tobytes()
    write_bytes(path, data)


VIEWPOINT_COMMENT = "shapesil viewpoint"


def viewpoint_comment(origin):
    """The PLY header comment recording a sensor's origin: ``shapesil viewpoint X Y Z`` (the cloud's frame, units)."""
    x, y, z = (float(v) for v in origin)
    return f"{VIEWPOINT_COMMENT} {x:.9g} {y:.9g} {z:.9g}"


def ply_viewpoints(comments, path):
    """Split PLY comments into ((K, 3) sensor origins from ``shapesil viewpoint`` lines, the other comments)."""
    views, rest = [], []
    for c in comments:
        parts = c.split()
        if parts[:2] != VIEWPOINT_COMMENT.split():
            rest.append(c)
            continue
        try:
            v = [float(t) for t in parts[2:]]
        except ValueError:
            v = []
        if len(v) != 3 or not all(math.isfinite(t) for t in v):
            raise ShapesilError(f"{path}: malformed viewpoint comment {c!r} (want 'shapesil viewpoint X Y Z')")
        views.append(v)
    return np.array(views, dtype=float).reshape(-1, 3), rest


def read_cloud(path, min_points=20):
    """A point cloud for the fit.

    Parameters
    ----------
    path : str or Path
        A PLY file (ASCII or binary, vertices with x, y, z).
    min_points : int, optional
        Fewer points than this is an error (default 20, what the fit needs).

    Returns
    -------
    points : (N, 3) float64 array
    metadata : dict
        The ``comment shapesil {...}`` record a carve writes (``shapesil.cloud/1``:
        units and the carve's options and diagnostics), version-checked and
        validated, or {} for a cloud from elsewhere.
    viewpoints : (K, 3) float array
        Sensor positions from ``comment shapesil viewpoint X Y Z`` lines (K may be 0).
    """
    pts, comments = read_ply(path, min_points=min_points)
    viewpoints, comments = ply_viewpoints(comments, path)
    meta = {}
    for c in comments:
        if c.startswith("shapesil "):
            try:
                meta = json.loads(c[len("shapesil "):])
            except json.JSONDecodeError:
                raise ShapesilError(f"{path}: malformed shapesil metadata comment in the PLY header") from None
            if not isinstance(meta, dict):
                raise ShapesilError(f"{path}: the shapesil metadata comment in the PLY header is not a JSON object")
            check_format(meta, "cloud", f"{path} (PLY header)")
            validate(meta, "cloud", f"{path} (PLY header)")
            if "units" in meta:
                meta["units"] = normalise_units(meta["units"], f"{path} (PLY header): units")
    return pts, meta, viewpoints


def _ply_header(raw, path):
    """A PLY file's header: (format, [[element name, count, properties]], comments, the data after the header)."""
    end = raw.find(b"end_header")
    if not raw.startswith(b"ply") or end < 0:
        raise ShapesilError(f"{path}: not a PLY file (no 'ply' magic or no end_header)")
    nl = raw.find(b"\n", end)
    body = raw[nl + 1:] if nl >= 0 else b""
    lines = raw[:end].decode("ascii", errors="replace").splitlines()
    fmt = None
    elements = []  # [name, count, [(prop, dtype) or ('list', ...)]]
    comments = []
    for line in lines[1:]:
        parts = line.split()
        if not parts:
            continue
        if parts[0] == "format":
            fmt = parts[1] if len(parts) > 1 else None
        elif parts[0] == "comment":
            comments.append(line[len("comment "):])
        elif parts[0] == "element":
            try:
                elements.append([parts[1], int(parts[2]), []])
            except (IndexError, ValueError):
                raise ShapesilError(f"{path}: malformed PLY element line {line!r}") from None
            if elements[-1][1] < 0:
                raise ShapesilError(f"{path}: PLY element {parts[1]!r} has a negative count ({parts[2]})")
        elif parts[0] == "property" and elements:
            if len(parts) < 3 or (parts[1] == "list" and len(parts) < 5):
                raise ShapesilError(f"{path}: PLY property without a name ({line.strip()!r})")
            if parts[1] == "list":
                prop = ("list", parts[2], parts[3], parts[4])
                pname = parts[4]
            elif parts[1] in _PLY_TYPES:
                prop, pname = (parts[2], _PLY_TYPES[parts[1]]), parts[2]
            else:
                raise ShapesilError(f"{path}: unknown PLY property type {parts[1]!r}")
            taken = [p[0] if p[0] != "list" else p[3] for p in elements[-1][2]]
            if pname in taken:
                raise ShapesilError(f"{path}: PLY element {elements[-1][0]!r} declares property {pname!r} twice")
            elements[-1][2].append(prop)
    return fmt, elements, comments, body


def _ply_vertices(fmt, elements, body, path):
    """The (N, 3) float64 x, y, z of the first element (``vertex``) from the data ``body``."""
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise ShapesilError(f"{path}: unknown PLY format {fmt!r}")
    if not elements or elements[0][0] != "vertex":
        raise ShapesilError(f"{path}: PLY has no vertex element first")
    _, count, props = elements[0]
    names = [p[0] for p in props]
    if any(p[0] == "list" for p in props):
        raise ShapesilError(f"{path}: list properties in the vertex element are not supported")
    for axis in "xyz":
        if axis not in names:
            raise ShapesilError(f"{path}: PLY vertices have no {axis!r} property")
    if count > len(body):  # every vertex takes at least a byte: the header lies about the data
        raise ShapesilError(f"{path}: PLY header announces {count} vertices but the file holds {len(body)} bytes of data")
    if fmt == "ascii":
        try:
            values = np.array(body.split()[: count * len(props)], dtype=float)
            values = values.reshape(count, len(props))
        except ValueError:
            raise ShapesilError(f"{path}: truncated or malformed ASCII PLY data") from None
        pts = values[:, [names.index(a) for a in "xyz"]]
    else:
        endian = "<" if fmt == "binary_little_endian" else ">"
        dtype = np.dtype([(n, endian + t) for n, t in props])
        if len(body) < dtype.itemsize * count:
            raise ShapesilError(f"{path}: truncated PLY ({len(body)} bytes of vertex data, need {dtype.itemsize * count})")
        rec = np.frombuffer(body, dtype=dtype, count=count)
        pts = np.column_stack([rec[a].astype(np.float64) for a in "xyz"])
    return pts


def read_ply(path, min_points=1):
    """Read the vertices of a PLY file (ascii or binary): returns ((N, 3) float64, comments).

    Raises ShapesilError naming the file for a missing/unreadable file, a malformed
    header, missing x/y/z, fewer than ``min_points`` vertices, or non-finite values.
    """
    path = Path(path)
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise ShapesilError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise ShapesilError(f"{path}: is a folder, expected a PLY file") from None
    except OSError as exc:
        raise _os_error(path, exc, "read") from None
    fmt, elements, comments, body = _ply_header(raw, path)
    pts = _ply_vertices(fmt, elements, body, path)
    finite = np.isfinite(pts).all(axis=1)
    if not finite.all():  # a depth camera writes NaN where it measured no depth: those points say nothing
        bad = int((~finite).sum())
        pts = pts[finite]
        logging.getLogger("shapesil").warning(
            f"warning: {path}: dropped {bad} of {len(finite)} point(s) with NaN or infinite coordinates "
            "(no measurement there)")
    if len(pts) < min_points:
        dropped = f" after dropping {int((~finite).sum())} with NaN or infinite coordinates" if not finite.all() else ""
        raise ShapesilError(f"{path}: has {len(pts)} points{dropped}, need at least {min_points}")
    return pts, comments


# --- images ---------------------------------------------------------------------

def read_image(path, what=None, flags=None):
    """Read an image with OpenCV (colour BGR by default); raise naming the file."""
    import cv2

    path = Path(path)
    label = f"{what}: {path}" if what else str(path)
    if not path.is_file():
        raise ShapesilError(f"{label}: no such file")
    data = np.fromfile(str(path), dtype=np.uint8)
    img = cv2.imdecode(data, cv2.IMREAD_COLOR if flags is None else flags)
    if img is None:
        raise ShapesilError(f"{label}: not a readable image")
    return img


def read_mask(path, what=None):
    """Read a silhouette PNG as a bool (H, W) array: non-zero = object."""
    import cv2

    img = read_image(path, what, cv2.IMREAD_UNCHANGED)
    if img.ndim == 3:
        img = img.max(axis=2)
    return img > 0


def encode_png(img):
    import cv2

    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise ShapesilError("cannot encode PNG")
    return buf.tobytes()


def write_mask(path, mask):
    """Write a bool mask as an 8-bit single-channel PNG (0 / 255), atomically."""
    write_bytes(path, encode_png(np.where(mask, 255, 0).astype(np.uint8)))


def write_image(path, img, jpeg_quality=95):
    """Write an image atomically; the format follows the extension (.png, .jpg)."""
    import cv2

    ext = Path(path).suffix.lower() or ".png"
    params = [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)] if ext in (".jpg", ".jpeg") else []
    ok, buf = cv2.imencode(ext, img, params)
    if not ok:
        raise ShapesilError(f"{path}: cannot encode image as {ext}")
    write_bytes(path, buf.tobytes())


def rel(path, start):
    """``path`` relative to folder ``start`` with forward slashes (for JSON)."""
    return Path(os.path.relpath(path, start)).as_posix()


def resolve(base_file, ref):
    """Resolve a path written inside JSON file ``base_file``."""
    p = Path(ref)
    return p if p.is_absolute() else Path(base_file).parent / p


def clean_float(x, digits=12):
    """Round for readable JSON without losing meaningful precision."""
    x = float(x)
    if x == 0 or not math.isfinite(x):
        return x
    return float(f"{x:.{digits}g}")
