"""The colours of a result's superquadric parts, one per part, shared by every drawing of
it: the report's pictures (``stages.report``) and its 3D view (``stages.report_view3d``).

Part 1 is magenta, the colour the pictures have always drawn the superquadric in; the
others are chosen to stay apart from it, from the silhouette's green and from the
grasps' gold, azure and orange (``stages.grasp_drawing``). A result with more parts
than colours reuses them in order.
"""

from __future__ import annotations

PART_COLOURS_HEX = ("#ff00ff", "#7b3fe4", "#00a89d", "#d7263d", "#3f51b5", "#8d6e63", "#c2185b", "#607d8b")


def part_colour_hex(k):
    """The colour of part ``k`` (0-based) as ``"#rrggbb"``."""
    return PART_COLOURS_HEX[k % len(PART_COLOURS_HEX)]


def part_colour_rgb(k):
    """The colour of part ``k`` as an (r, g, b) tuple of ints 0..255."""
    h = part_colour_hex(k)
    return tuple(int(h[i:i + 2], 16) for i in (1, 3, 5))


def part_colour_bgr(k):
    """The colour of part ``k`` as a (b, g, r) tuple, OpenCV's order (the pictures')."""
    return part_colour_rgb(k)[::-1]
