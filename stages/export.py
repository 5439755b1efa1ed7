"""Export a superquadric as a triangle mesh (.ply .stl .obj .glb) or a URDF.

The mesh is ``stages.geometry.superquadric.mesh``: the signed-power parameterisation,
arc-length spaced per quadrant, single vertices at the poles and a shared seam, so
it is closed and watertight with outward faces. At the default resolution (64)
its volume is within 0.6 % of the closed form for every convex shape (it is
inscribed, so slightly smaller).

Moments of inertia (Jaklic, Leonardis, Solina, "Segmentation and Recovery of
Superquadrics", ch. 2). For the solid
``(|x/a1|^(2/e2) + |y/a2|^(2/e2))^(e2/e1) + |z/a3|^(2/e1) <= 1`` the second moments
of volume (unit density) about the centre, in the superquadric's own frame, are::

    Mx = int x^2 dV = 1/2 a1^3 a2 a3 e1 e2 B(3 e2/2, e2/2) B(e1/2, 2 e1 + 1)
    My = int y^2 dV = 1/2 a1 a2^3 a3 e1 e2 B(3 e2/2, e2/2) B(e1/2, 2 e1 + 1)
    Mz = int z^2 dV = 2 a1 a2 a3^3 e1 e2 B(e2/2, e2/2 + 1) B(3 e1/2, e1 + 1)

(slice at height z: a superellipse with half-axes a1 s, a2 s, s = (1 - |z/a3|^(2/e1))^(e1/2);
its area and second moment are Dirichlet integrals, and the integral over z is a
beta function). The products of inertia vanish by symmetry, and with density rho::

    Ixx = rho (My + Mz),  Iyy = rho (Mx + Mz),  Izz = rho (Mx + My).

Several parts (a superquadric.json of K > 1 parts): the mesh is the union's, one
closed watertight surface (the parts' meshes joined by ``trimesh.boolean.union``
with the manifold3d engine), its volume within about 1 % of the union's. The URDF
has one link: its visual geometry is that union mesh (``<stem>_mesh.stl``), its
collision geometry one closed mesh per part (``<stem>_part<k>.stl``; every part
with exponents up to 2 is convex, the shape collision checkers handle best), and
its inertial block the union's (uniform density), from ``union_moments``: each
part's closed form, minus the overlaps with earlier parts sampled (a seeded Sobol
sequence), so disjoint parts are exact. Frame "object" is the largest part's frame.

Units: .ply, .stl and .obj carry no unit, so they keep the superquadric's (or
``units=``); glTF (.glb) and URDF are defined in metres, so those are converted.
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
from scipy.special import betaln

from stages.errors import ShapesilError
from stages.formats.fileformats import MESH_MARK, atomic_path, check_output, metres_per, normalise_units
from stages.formats.superquadric_file import largest_part, read_superquadric_parts
from stages.geometry import superquadric as sq
from stages.geometry.poses import make_transform, matrix_to_abc

MESH_FORMATS = (".ply", ".stl", ".obj", ".glb")
FORMATS = MESH_FORMATS + (".urdf",)
DEFAULT_RESOLUTION = 64
MAX_RESOLUTION = 2048  # 2 million vertices: the biggest mesh a planner or viewer wants
DEFAULT_DENSITY = 1000.0  # kg/m^3 (water), used for a URDF when neither mass nor density is given

# metres per unit
def unit_scale(units, what):
    """Metres per ``units``; raises naming ``what`` for an unknown unit (one table: fileformats.LENGTH_UNITS)."""
    return metres_per("m" if units is None else units, what)


# --- closed-form moments ----------------------------------------------------------

def second_moments(a, e):
    """(3,) second moments of volume (int x^2, y^2, z^2 dV) about the centre, local frame."""
    a1, a2, a3 = (float(v) for v in a)
    e1, e2 = (float(v) for v in e)
    bxy = math.exp(betaln(1.5 * e2, 0.5 * e2) + betaln(0.5 * e1, 2.0 * e1 + 1.0))
    bz = math.exp(betaln(0.5 * e2, 0.5 * e2 + 1.0) + betaln(1.5 * e1, e1 + 1.0))
    base = a1 * a2 * a3 * e1 * e2
    return np.array([0.5 * base * a1 * a1 * bxy, 0.5 * base * a2 * a2 * bxy, 2.0 * base * a3 * a3 * bz])


def inertia_local(a, e, mass):
    """(3, 3) inertia tensor about the centre in the superquadric's frame, for ``mass``."""
    vol = sq.volume(*a, *e)
    rho = mass / vol
    Mx, My, Mz = second_moments(a, e)
    return np.diag([rho * (My + Mz), rho * (Mx + Mz), rho * (Mx + My)])


def inertia_world(x, mass):
    """(3, 3) inertia tensor about the centre, axes of the world frame: R I R^T."""
    R = sq.rotation(x)
    return R @ inertia_local(x[0:3], x[3:5], mass) @ R.T


def resolve_mass(volume_m3, mass=None, density=None, what="export"):
    """(mass kg, density kg/m^3) from one of them (default density: water)."""
    if mass is not None and density is not None:
        raise ShapesilError(f"{what}: give the mass or the density, not both")
    if mass is not None:
        if not (math.isfinite(mass) and mass > 0):
            raise ShapesilError(f"{what}: mass must be a positive number, got {mass}")
        return float(mass), float(mass) / volume_m3
    density = DEFAULT_DENSITY if density is None else density
    if not (math.isfinite(density) and density > 0):
        raise ShapesilError(f"{what}: density must be a positive number, got {density}")
    return float(density) * volume_m3, float(density)


def union_moments(X, samples_per_part=1 << 16, seed=0):
    """Volume (float), centroid (3,) and inertia about the centroid (3, 3, world axes, unit
    density) of the union of the (K, 11) parts ``X``.

    Each part's moments are closed-form; the union is the disjoint sum of each part less
    the parts before it, so what part k shares with earlier parts is subtracted, sampled
    in part k's world box with a scrambled Sobol sequence (seeded: the same file gives the
    same figures). Disjoint parts are therefore exact.
    """
    X = np.atleast_2d(np.asarray(X, dtype=float))
    ref = X[0, 8:11].copy()  # moments about a point near the object, not the world origin
    vol, first, second = 0.0, np.zeros(3), np.zeros((3, 3))
    m = int(math.ceil(math.log2(max(samples_per_part, 2))))
    for k, x in enumerate(X):
        v = float(sq.volume_of(x))
        R, c = sq.rotation(x), x[8:11] - ref
        vol += v
        first += v * c
        second += R @ np.diag(second_moments(x[0:3], x[3:5])) @ R.T + v * np.outer(c, c)
        if k:
            from scipy.stats import qmc

            lo, hi = sq.world_box(x)
            pts = lo + qmc.Sobol(3, scramble=True, seed=seed + k).random_base2(m) * (hi - lo)
            shared = sq.contains(x, pts)
            shared[shared] = sq.union_contains(X[:k], pts[shared])
            q = pts[shared] - ref
            w = float(np.prod(hi - lo)) / len(pts)
            vol -= w * len(q)
            first -= w * q.sum(axis=0)
            second -= w * q.T @ q
    centroid = first / vol
    S = second - vol * np.outer(centroid, centroid)   # int (p - c)(p - c)^T dV
    return vol, centroid + ref, np.trace(S) * np.eye(3) - S


def principal_frame(I):
    """(principal moments (3,), R (3, 3) right-handed): I = R diag(moments) R^T."""
    w, R = np.linalg.eigh((I + I.T) / 2)
    if np.linalg.det(R) < 0:
        R[:, 2] = -R[:, 2]
    return w, R


# --- mesh -------------------------------------------------------------------------------

def superquadric_mesh(x, resolution=DEFAULT_RESOLUTION, frame="world", scale=1.0):
    """A watertight ``trimesh.Trimesh`` of the superquadric, vertices times ``scale``.

    ``frame`` "world" puts it where the superquadric is; "object" in its own frame
    (centre at the origin, axes along a1, a2, a3).
    """
    import trimesh

    if frame not in ("world", "object"):
        raise ShapesilError(f"unknown frame {frame!r} (expected 'world' or 'object')")
    if int(resolution) < 8:
        raise ShapesilError(f"resolution must be at least 8, got {resolution}")
    V, F = sq.mesh(x, resolution=int(resolution), frame=frame)
    return trimesh.Trimesh(V * scale, F, process=False)


def union_mesh(X, resolution=DEFAULT_RESOLUTION, frame_from_world=None, scale=1.0):
    """One watertight ``trimesh.Trimesh`` of the union of the (K, 11) parts ``X`` (lengths
    times ``scale`` first), optionally moved by ``frame_from_world`` (4, 4)."""
    import trimesh

    parts = [superquadric_mesh(x, resolution, "world", scale) for x in np.atleast_2d(X)]
    if frame_from_world is not None:
        for p in parts:
            p.apply_transform(frame_from_world)
    if len(parts) == 1:
        return parts[0]
    if "manifold" not in trimesh.boolean.engines_available:
        raise ShapesilError("exporting several parts as one mesh needs the manifold3d package "
                            "(pip install manifold3d) for the boolean union")
    return trimesh.boolean.union(parts, engine="manifold")


def _write_mesh(mesh, ext, out_path, summary):
    """Write ``mesh`` (marked as shapesil's) to ``out_path`` atomically; returns the summary with its file."""
    data = _mesh_bytes(mesh, ext)
    with atomic_path(out_path) as tmp:
        tmp.write_bytes(data)
    summary["files"] = [str(out_path)]
    return summary


def _mesh_bytes(mesh, ext):
    """The mesh file's bytes, each marked as shapesil's (``MESH_MARK``: a PLY comment, the STL header,
    an OBJ comment, the glTF generator), so that ``--overwrite`` knows the file is an export's."""
    mark = MESH_MARK.encode()
    if ext == ".ply":
        data = mesh.export(file_type="ply", encoding="binary")
        first = data.index(b"\n", data.index(b"\nformat ") + 1) + 1
        return data[:first] + b"comment " + mark + b"\n" + data[first:]
    if ext == ".stl":
        data = mesh.export(file_type="stl")
        return mark.ljust(80, b" ") + data[80:]  # the binary STL's free 80-byte header
    if ext == ".obj":
        text = mesh.export(file_type="obj", include_normals=False, include_texture=False)
        return b"# " + mark + b"\n" + (text.encode() if isinstance(text, str) else text)
    if ext == ".glb":
        return mesh.export(file_type="glb", tree_postprocessor=lambda tree: tree["asset"].update(generator=MESH_MARK))
    raise ShapesilError(f"unsupported mesh format {ext!r}")


# --- URDF -------------------------------------------------------------------------------

def _num(v):
    return f"{float(v):.10g}"


def xml_comment_text(text):
    """``text`` safe inside an XML comment: no "--" anywhere and no trailing "-"."""
    while "--" in text:
        text = text.replace("--", "- -")
    return text + " " if text.endswith("-") else text


def check_exportable(x, source):
    """Refuse sizes whose volume or inertia is not a finite number (a1 = 1e300 ...)."""
    vol = float(sq.volume_of(x))
    second = second_moments(x[0:3], x[3:5])
    if not (math.isfinite(vol) and vol > 0 and np.all(np.isfinite(second))):
        raise ShapesilError(f"{source}: sizes a1, a2, a3 = {x[0]:g}, {x[1]:g}, {x[2]:g} give no finite volume and "
                            "inertia; not a superquadric that can be exported")


def _xml_attr(text):
    return (str(text).replace("&", "&amp;").replace('"', "&quot;").replace("<", "&lt;").replace(">", "&gt;"))


def urdf_rpy(R):
    """URDF roll, pitch, yaw (radians) of a rotation: R = Rz(yaw) Ry(pitch) Rx(roll)."""
    yaw, pitch, roll = matrix_to_abc(R)
    return math.radians(roll), math.radians(pitch), math.radians(yaw)


def urdf_document(x_m, mass, mesh_filename, name="object", frame="world", source=None, color=(0.8, 0.25, 0.2, 1.0)):
    """The URDF text of a one-link robot for superquadric ``x_m`` (in metres).

    The inertial frame sits at the superquadric's centre with its axes along the
    superquadric's (its principal axes), so the tensor written is diagonal, which
    every consumer (PyBullet, Gazebo, MoveIt) reads the same way. With ``frame``
    "world" the link frame is the world frame (load the URDF at the identity and
    the object is where it was seen); with "object" it is the superquadric's frame.
    """
    I = inertia_local(x_m[0:3], x_m[3:5], mass)
    if frame == "world":
        xyz = x_m[8:11]
        rpy = urdf_rpy(sq.rotation(x_m))
    else:
        xyz, rpy = (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)
    note = f"shapesil export{' of ' + Path(source).name if source else ''}: metres, kilograms; link frame = {frame} frame"
    return _urdf_text(name, note, xyz, rpy, mass, np.diag(I), mesh_filename, [(None, mesh_filename)], color)


def urdf_parts_document(X_m, mass, visual_filename, collision_filenames, name="object", frame="world",
                        source=None, color=(0.8, 0.25, 0.2, 1.0), link_from_world=None):
    """The URDF text of a one-link robot for the union of parts ``X_m`` (K, 11) in metres:
    the union mesh as its visual geometry, one mesh per part as its collision geometry, the
    union's inertia (uniform density) at its centroid along its principal axes (a diagonal
    tensor, read the same way by every consumer). Meshes are in the link frame."""
    T = np.eye(4) if link_from_world is None else np.asarray(link_from_world, float)
    vol, c, I1 = union_moments(X_m)
    moments, R = principal_frame(I1 * (mass / vol))
    xyz = T[:3, :3] @ c + T[:3, 3]
    rpy = urdf_rpy(T[:3, :3] @ R)
    link = re.sub(r"[^A-Za-z0-9_]+", "_", name) or "object"
    note = (f"shapesil export{' of ' + Path(source).name if source else ''}: metres, kilograms; link frame = "
            f"{frame} frame; the union of {len(X_m)} superquadric parts: visual = the union's mesh, "
            "collision = one mesh per part")
    return _urdf_text(name, note, xyz, rpy, mass, moments, visual_filename,
                      [(f"{link}_part{k}", f) for k, f in enumerate(collision_filenames)], color)


def _urdf_text(name, note, xyz, rpy, mass, moments, visual_filename, collisions, color):
    """A one-link URDF: its inertia diagonal ``moments`` at (xyz, rpy), one visual mesh, the
    collision meshes ``collisions`` [(name or None, filename)], and the export's note."""
    link = re.sub(r"[^A-Za-z0-9_]+", "_", name) or "object"
    comment = "  <!-- " + xml_comment_text(_xml_attr(note)) + " -->\n"
    blocks = "".join(
        (f'    <collision name="{_xml_attr(n)}">\n' if n else "    <collision>\n")
        + '      <origin xyz="0 0 0" rpy="0 0 0"/>\n'
        f'      <geometry><mesh filename="{_xml_attr(f)}"/></geometry>\n'
        "    </collision>\n" for n, f in collisions)
    return (
        '<?xml version="1.0"?>\n'
        f'<robot name="{_xml_attr(link)}">\n'
        + comment +
        f'  <link name="{_xml_attr(link)}">\n'
        "    <inertial>\n"
        f'      <origin xyz="{" ".join(_num(v) for v in xyz)}" rpy="{" ".join(_num(v) for v in rpy)}"/>\n'
        f'      <mass value="{_num(mass)}"/>\n'
        f'      <inertia ixx="{_num(moments[0])}" ixy="0" ixz="0" iyy="{_num(moments[1])}" iyz="0" '
        f'izz="{_num(moments[2])}"/>\n'
        "    </inertial>\n"
        "    <visual>\n"
        '      <origin xyz="0 0 0" rpy="0 0 0"/>\n'
        f'      <geometry><mesh filename="{_xml_attr(visual_filename)}"/></geometry>\n'
        f'      <material name="{_xml_attr(link)}_material"><color rgba="{" ".join(_num(v) for v in color)}"/></material>\n'
        "    </visual>\n"
        + blocks +
        "  </link>\n"
        "</robot>\n"
    )


def urdf_part_paths(urdf_path, count):
    """Where a several-part URDF's per-part collision meshes go: ``<stem>_part<k>.stl`` beside it."""
    urdf_path = Path(urdf_path)
    return [urdf_path.with_name(f"{urdf_path.stem}_part{k}.stl") for k in range(count)]


def urdf_mesh_path(urdf_path):
    """Where the URDF's mesh goes: ``<stem>_mesh.stl`` beside it."""
    urdf_path = Path(urdf_path)
    return urdf_path.with_name(f"{urdf_path.stem}_mesh.stl")


def scaled_params(x, scale):
    """Parameter vector with lengths (sizes, centre) times ``scale``."""
    y = np.array(x, dtype=float)
    y[0:3] *= scale
    y[8:11] *= scale
    return y


# --- file level -----------------------------------------------------------------------

def run_export(superquadric_path, out_path, resolution=DEFAULT_RESOLUTION, frame="world", mass=None,
               density=None, units=None, name=None, overwrite=False):
    """Read superquadric.json and write ``out_path`` (format by extension).

    Returns a summary dict: the files written, their units, the mesh's vertex and
    face counts, volumes (mesh and closed form, in the output's units) and, for a
    URDF, mass, density and the inertia tensor (link frame).
    """
    out_path = Path(out_path)
    ext = out_path.suffix.lower()
    if not 8 <= int(resolution) <= MAX_RESOLUTION:
        raise ShapesilError(f"resolution {resolution} is outside 8..{MAX_RESOLUTION} (segments around the z axis)")
    if ext not in FORMATS:
        raise ShapesilError(f"{out_path}: unknown output format {ext or '(no extension)'!r} "
                            f"(use one of {', '.join(FORMATS)})")
    if frame not in ("world", "object"):
        raise ShapesilError(f"unknown frame {frame!r} (expected 'world' or 'object')")
    X, doc = read_superquadric_parts(superquadric_path)
    src_units = doc.get("units", "m")
    src_scale = unit_scale(src_units, f"{superquadric_path}: units")
    if ext in (".glb", ".urdf"):
        if units not in (None, "m"):
            raise ShapesilError(f"{out_path}: {ext} files are in metres; --units does not apply")
        out_units = "m"
    else:
        out_units = normalise_units(units, "--units") if units else src_units
    scale = src_scale / unit_scale(out_units, "--units") if out_units != src_units else 1.0
    if ext != ".urdf" and (mass is not None or density is not None):
        raise ShapesilError(f"{out_path}: --mass and --density apply to .urdf only")
    targets = [out_path] + ([urdf_mesh_path(out_path)] if ext == ".urdf" else [])
    if ext == ".urdf" and len(X) > 1:
        targets += urdf_part_paths(out_path, len(X))
    for t in targets:
        kind = "urdf" if t.suffix.lower() == ".urdf" else "mesh"
        check_output(t, overwrite, inputs=[superquadric_path], command="export", writes=(kind, (t.suffix.lower(),)))
    for k, x in enumerate(X):
        check_exportable(x, superquadric_path if len(X) == 1 else f"{superquadric_path}: parts[{k}]")
    if len(X) > 1:
        return _export_parts(X, superquadric_path, out_path, ext, targets, resolution, frame, mass, density,
                             out_units, scale, name)
    x = X[0]

    y = scaled_params(x, scale)
    mesh = superquadric_mesh(y, resolution, frame)
    if not mesh.is_watertight:  # a guard: sq.mesh is closed by construction
        raise ShapesilError(f"{superquadric_path}: the mesh is not watertight at resolution {resolution}")
    summary = {
        "output": str(out_path), "format": ext[1:], "units": out_units, "frame": frame,
        "resolution": int(resolution), "vertices": int(len(mesh.vertices)), "faces": int(len(mesh.faces)),
        "volume": float(sq.volume_of(y)), "mesh_volume": float(mesh.volume),
    }
    summary["mesh_volume_error"] = summary["mesh_volume"] / summary["volume"] - 1.0
    if ext in MESH_FORMATS:
        return _write_mesh(mesh, ext, out_path, summary)

    m, rho = resolve_mass(sq.volume_of(y), mass, density, str(out_path))
    mesh_path = targets[1]
    text = urdf_document(y, m, mesh_path.name, name or out_path.stem, frame, superquadric_path)
    stl = _mesh_bytes(mesh, ".stl")
    with atomic_path(mesh_path) as tmp_mesh, atomic_path(out_path) as tmp_urdf:
        tmp_mesh.write_bytes(stl)
        tmp_urdf.write_text(text, encoding="utf-8")
    I_link = inertia_local(y[0:3], y[3:5], m)
    if frame == "world":
        I_link = sq.rotation(y) @ I_link @ sq.rotation(y).T
    summary.update({
        "files": [str(out_path), str(mesh_path)], "mass": m, "density": rho,
        "centre_of_mass": (y[8:11] if frame == "world" else np.zeros(3)).tolist(),
        "inertia": I_link.tolist(), "link_from_sq": (sq.world_from_sq(y) if frame == "world" else make_transform()).tolist(),
    })
    return summary


def _export_parts(X, superquadric_path, out_path, ext, targets, resolution, frame, mass, density, out_units, scale,
                  name):
    """run_export for several parts: the union's mesh; a URDF with per-part collision meshes."""
    Y = np.array([scaled_params(x, scale) for x in X])
    k0 = largest_part(Y)
    link_from_world = np.eye(4) if frame == "world" else np.linalg.inv(sq.world_from_sq(Y[k0]))
    mesh = union_mesh(Y, resolution, link_from_world)
    if not mesh.is_watertight:
        raise ShapesilError(f"{superquadric_path}: the union of its {len(Y)} parts did not give a watertight mesh "
                            f"at resolution {resolution}")
    vol, centroid, I1 = union_moments(Y)
    summary = {
        "output": str(out_path), "format": ext[1:], "units": out_units, "frame": frame,
        "resolution": int(resolution), "vertices": int(len(mesh.vertices)), "faces": int(len(mesh.faces)),
        "volume": float(vol), "mesh_volume": float(mesh.volume), "parts": int(len(Y)),
    }
    summary["mesh_volume_error"] = summary["mesh_volume"] / summary["volume"] - 1.0
    if frame == "object":
        summary["object_frame"] = f"parts[{k0}] (the largest part)"
    if ext in MESH_FORMATS:
        return _write_mesh(mesh, ext, out_path, summary)

    m, rho = resolve_mass(vol, mass, density, str(out_path))
    mesh_path, part_paths = targets[1], targets[2:]
    text = urdf_parts_document(Y, m, mesh_path.name, [p.name for p in part_paths], name or out_path.stem, frame,
                               superquadric_path, link_from_world=link_from_world)
    blobs = [_mesh_bytes(mesh, ".stl")] + [_mesh_bytes(union_mesh(y[None], resolution, link_from_world), ".stl")
                                           for y in Y]
    from contextlib import ExitStack

    with ExitStack() as stack:
        tmps = [stack.enter_context(atomic_path(t)) for t in [mesh_path, *part_paths, out_path]]
        for tmp, data in zip(tmps, blobs):
            tmp.write_bytes(data)
        tmps[-1].write_text(text, encoding="utf-8")
    Rl = link_from_world[:3, :3]
    summary.update({
        "files": [str(out_path), str(mesh_path), *map(str, part_paths)], "mass": m, "density": rho,
        "centre_of_mass": (Rl @ centroid + link_from_world[:3, 3]).tolist(),
        "inertia": (Rl @ (I1 * (m / vol)) @ Rl.T).tolist(), "link_from_world": link_from_world.tolist(),
    })
    return summary
