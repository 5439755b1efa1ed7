"""``superquadric.json`` (``shapesil.superquadric/1``): the document for a parameter
vector, and its reader."""

from __future__ import annotations

from stages.formats.fileformats import format_string, read_json
from stages.geometry import superquadric as sq


def superquadric_document(x, units="m", fit=None, quality=None, extra=None):
    """The ``superquadric.json`` document of a superquadric.

    Parameters
    ----------
    x : (11,) float array
        ``[a1, a2, a3, e1, e2, phi, theta, psi, px, py, pz]``.
    units : str, optional
        The length unit of ``x`` (default "m").
    fit : dict, optional
        How it was made (``fit_info``, the options, the views it came from).
    quality : dict, optional
        The quality block (``ReconstructResult.quality``).
    extra : dict, optional
        Other top-level keys.

    Returns
    -------
    dict
        Ready for ``write_json``; read it back with ``read_superquadric``.
    """
    doc = {
        "format": format_string("superquadric"),
        "units": units,
        "params": sq.vector_to_params(x),
        "world_from_sq": sq.world_from_sq(x).tolist(),
        "volume": float(sq.volume_of(x)),
    }
    if fit is not None:
        doc["fit"] = fit
    if quality is not None:
        doc["quality"] = quality
    if extra:
        doc.update(extra)
    return doc


def read_superquadric(path):
    """Read a superquadric.json.

    Parameters
    ----------
    path : str or Path

    Returns
    -------
    x : (11,) float array
        The parameter vector.
    doc : dict
        The validated document (``units``, ``volume``, ``fit``, ``quality`` ...).
    """
    doc = read_json(path, "superquadric")
    return sq.params_to_vector(doc["params"], str(path)), doc
