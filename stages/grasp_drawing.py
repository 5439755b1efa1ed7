"""The top grasps drawn for ``report``: over each view and in the three-view picture.

``report`` finds ``grasps.json`` (``shapesil grasp``'s output) in the run folder and
hands it here: each of the best ``TOP`` grasps is drawn as its gripper's wireframe
(both fingers closed to the contact width, the palm), the closing line between the
two contacts, and the approach from the pre-grasp pose, in a colour per rank with
its quality in the legend.
"""

from __future__ import annotations

import html
from pathlib import Path

import numpy as np

from stages.errors import ShapesilError
from stages.formats.grasps_file import read_grasps
from stages.formats.gripper_file import gripper_from_dict
from stages.geometry.poses import apply, invert

TOP = 3
COLORS_BGR = [(0, 215, 255), (255, 170, 0), (0, 110, 255)]    # gold, azure, orange
COLORS_HEX = ["#e6b800", "#00a0ff", "#ff6e00"]
_BOX_EDGES = [(0, 1), (2, 3), (4, 5), (6, 7), (0, 2), (1, 3), (4, 6), (5, 7), (0, 4), (1, 5), (2, 6), (3, 7)]


def grasps_for_run(run_dir, notes, top=TOP):
    """The run folder's grasps.json as drawable grasps (a list, maybe empty); problems become notes."""
    path = Path(run_dir) / "grasps.json"
    if not path.is_file():
        return []
    try:
        doc = read_grasps(path)
        g = gripper_from_dict(doc["gripper"], f"{path}: gripper")
    except ShapesilError as exc:
        notes.append(f"grasps.json not drawn: {exc}")
        return []
    if not doc["grasps"]:
        notes.append(f"grasps.json: {doc.get('message', 'no grasps')}")
    return [{"rank": gr["rank"], "quality": gr["quality"], "kind": gr.get("kind", ""), "T": gr["_T"],
             "width": gr["width"], "opening": gr["opening"], "approach_distance": gr["approach_distance"],
             "contacts": np.asarray(gr["contacts"], float), "gripper": g, "units": doc["units"]}
            for gr in doc["grasps"][:top]]


def _box(lo, hi):
    return np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])


def gripper_parts(grasp):
    """The gripper of ``grasp`` in the world frame, as arrays: ``fingers`` (2, 8, 3) the
    corners of both finger boxes, closed to the contact width (corner ``4 i + 2 j + k``
    is at the i-th x, j-th y, k-th z bound of the finger in the gripper frame); ``palm``
    (4, 3) the palm's front face, a loop; ``closing`` (2, 3) the closing line between the
    contacts; ``approach`` (2, 3) from the pre-grasp pose to the palm's face."""
    g, w = grasp["gripper"], grasp["width"]
    tip, root = g.pad_length / 2, g.pad_length / 2 - g.finger_length
    boxes = [_box([-g.finger_width / 2, s * w / 2 + min(0, s) * g.finger_thickness, root],
                  [g.finger_width / 2, s * w / 2 + max(0, s) * g.finger_thickness, tip]) for s in (1, -1)]
    px, py = g.palm[0] / 2, g.palm[1] / 2
    T = grasp["T"]
    return {
        "fingers": apply(T, np.concatenate(boxes)).reshape(2, 8, 3),
        "palm": apply(T, np.array([[-px, -py, root], [px, -py, root], [px, py, root], [-px, py, root]])),
        "closing": apply(T, np.array([[0.0, -w / 2, 0.0], [0.0, w / 2, 0.0]])),
        "approach": apply(T, np.array([[0.0, 0.0, root - grasp["approach_distance"]], [0.0, 0.0, root]])),
    }


def segments(grasp):
    """(M, 2, 3) world line segments: the finger boxes (closed to the contact width), the palm's front face,
    the closing line between the contacts and the approach from the pre-grasp pose."""
    p = gripper_parts(grasp)
    segs = [(box[i], box[j]) for box in p["fingers"] for i, j in _BOX_EDGES]
    segs += [(p["palm"][i], p["palm"][(i + 1) % 4]) for i in range(4)]
    segs += [tuple(p["closing"]), tuple(p["approach"])]
    return np.array(segs)


def view_overlays(grasps, camera, world_from_camera):
    """``report.draw_view`` overlays for ``grasps`` in one view: per grasp (polylines in
    image pixels, BGR colour, legend text): each finger's outline (closed to the
    contact width), the closing line between the contacts, a diamond on each contact,
    and the last stretch of the approach. (The palm is drawn in the three-view picture.)"""
    from scipy.spatial import ConvexHull

    out = []
    cam_from_world = invert(world_from_camera)
    for k, gr in enumerate(grasps or []):
        polys = []
        for box in gripper_parts(gr)["fingers"]:
            c = apply(cam_from_world, box)
            if (c[:, 2] > 1e-9).all():
                uv = camera.project(c)
                polys.append(uv[ConvexHull(uv).vertices])
        g = gr["gripper"]
        root = g.pad_length / 2 - g.finger_length
        local = np.array([[0.0, -gr["width"] / 2, 0.0], [0.0, gr["width"] / 2, 0.0],
                          [0.0, 0.0, root - 0.5 * g.finger_length], [0.0, 0.0, root]])
        pts = apply(cam_from_world, apply(gr["T"], local))
        contacts = apply(cam_from_world, gr["contacts"])
        if (pts[:, 2] > 1e-9).all():
            uv = camera.project(pts)
            polys += [uv[0:2], uv[2:4]]
        if (contacts[:, 2] > 0).all():
            r = 0.004 * camera.width
            polys += [p + r * np.array([[1, 0], [0, 1], [-1, 0], [0, -1]]) for p in camera.project(contacts)]
        out.append((polys, COLORS_BGR[k % len(COLORS_BGR)], f"grasp {gr['rank']} ({gr['quality']:.2f})"))
    return out


def axes_painter(grasps):
    """A function (ax, (i, j)) drawing ``grasps`` on a matplotlib axes showing world axes i and j (or None)."""
    if not grasps:
        return None

    def paint(ax, axes):
        i, j = axes
        for k, gr in enumerate(grasps):
            color = COLORS_HEX[k % len(COLORS_HEX)]
            for n, (a, b) in enumerate(segments(gr)):
                ax.plot([a[i], b[i]], [a[j], b[j]], color=color, lw=0.9,
                        label=f"grasp {gr['rank']} (q {gr['quality']:.2f})" if n == 0 else None)
            c = gr["contacts"]
            ax.plot(c[:, i], c[:, j], "o", color=color, ms=3)

    return paint


def html_section(grasps):
    """An HTML table of the drawn grasps ('' when there are none)."""
    if not grasps:
        return ""
    rows = "".join(
        f'<tr><td style="color:{COLORS_HEX[k % len(COLORS_HEX)]}">&#9632; {gr["rank"]}</td><td>{gr["quality"]:.3f}</td>'
        f'<td class="l">{html.escape(gr["kind"])}</td><td>{gr["width"]:.4g}</td><td>{gr["opening"]:.4g}</td>'
        f'<td class="l"><code>{html.escape(np.array2string(gr["T"][:3, 3], precision=4))}</code></td></tr>'
        for k, gr in enumerate(grasps))
    return ("<h2>Grasps</h2><table><tr><th>rank</th><th>quality</th><th class=\"l\">kind</th>"
            f"<th>width ({html.escape(grasps[0]['units'])})</th><th>opening</th><th class=\"l\">origin</th></tr>"
            f"{rows}</table><p class=\"muted\">From grasps.json; quality is the estimated success probability. "
            "Drawn in the views and the three-view picture: fingers closed to the width, the palm's front face, "
            "the closing line between the contacts (dots), the approach.</p>")
