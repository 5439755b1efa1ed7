"""``superquadric.json`` (``shapesil.superquadric/2``): the document for one or several
superquadric parts, its reader, and the migration from version 1.

Version 2 describes the object as a union of parts: ``parts`` is a list (a one-part
result is a list of one), each part with the 11 ``params``, its own ``world_from_sq``
and ``volume``; the top-level ``volume`` is the union's. Version 1 (one top-level
``params``) still reads: it migrates to a list of one part.
"""

from __future__ import annotations

import numpy as np

from stages.errors import ShapesilError
from stages.formats.fileformats import MIGRATIONS, format_string, read_json
from stages.geometry import superquadric as sq


def as_parts(x):
    """A parameter vector (11,) or a stack of parts (K, 11) as a (K, 11) float64 array."""
    X = np.asarray(x, dtype=float)
    if X.ndim == 1:
        X = X[None, :]
    if X.ndim != 2 or X.shape[1] != 11 or len(X) == 0:
        raise ValueError(f"superquadric parts must be (11,) or (K, 11), got shape {np.shape(x)}")
    return X


def part_document(x, label=None):
    """One entry of ``parts``: the 11 params, ``world_from_sq`` and the part's volume."""
    part = {"params": sq.vector_to_params(x), "world_from_sq": sq.world_from_sq(x).tolist(),
            "volume": float(sq.volume_of(x))}
    if label is not None:
        part["label"] = str(label)
    return part


def superquadric_document(x, units="m", fit=None, quality=None, extra=None, labels=None):
    """The ``shapesil.superquadric/2`` document of one or several superquadric parts.

    The top-level ``volume`` is the union's (exact for one part, sampled for several:
    see ``superquadric.union_volume``).

    Parameters
    ----------
    x : (11,) or (K, 11) float array
        ``[a1, a2, a3, e1, e2, phi, theta, psi, px, py, pz]``, or one such row per part.
    units : str, optional
        The length unit of ``x`` (default "m").
    fit : dict, optional
        How it was made (``fit_info``, the options, the views it came from).
    quality : dict, optional
        The quality block (``ReconstructResult.quality``).
    extra : dict, optional
        Other top-level keys.
    labels : list of str, optional
        A label per part (``parts[k].label``).

    Returns
    -------
    dict
        Ready for ``write_json``; read it back with ``read_superquadric_parts``.
    """
    X = as_parts(x)
    labels = list(labels) if labels is not None else [None] * len(X)
    doc = {
        "format": format_string("superquadric"),
        "units": units,
        "parts": [part_document(xk, lk) for xk, lk in zip(X, labels)],
        "volume": float(sq.union_volume(X)),
    }
    if fit is not None:
        doc["fit"] = fit
    if quality is not None:
        doc["quality"] = quality
    if extra:
        doc.update(extra)
    return doc


def _migrate_v1(doc):
    """shapesil.superquadric/1 -> /2: the one top-level superquadric becomes a list of one part."""
    doc = dict(doc)
    part = {"params": doc.pop("params")}
    if "world_from_sq" in doc:
        part["world_from_sq"] = doc.pop("world_from_sq")
    if "volume" in doc:
        part["volume"] = doc["volume"]
    doc["parts"] = [part]
    return doc


MIGRATIONS.setdefault("superquadric", {})[1] = _migrate_v1


def read_superquadric_parts(path):
    """Read a superquadric.json (version 1 or 2): every part.

    Parameters
    ----------
    path : str or Path

    Returns
    -------
    parts : (K, 11) float array
        The parameter vectors of the K parts (K >= 1), in the file's order.
    doc : dict
        The validated document, migrated to the current version (``units``, ``volume``,
        ``parts``, ``fit``, ``quality`` ...).
    """
    doc = read_json(path, "superquadric")
    X = np.array([sq.params_to_vector(p["params"], f"{path}: parts[{k}]") for k, p in enumerate(doc["parts"])])
    return X, doc


def read_superquadric(path):
    """Read a one-part superquadric.json.

    Parameters
    ----------
    path : str or Path

    Returns
    -------
    x : (11,) float array
        The parameter vector.
    doc : dict
        The validated document (``units``, ``volume``, ``fit``, ``quality`` ...).

    A file with several parts is a ShapesilError naming the count; read those with
    ``read_superquadric_parts``.
    """
    X, doc = read_superquadric_parts(path)
    if len(X) != 1:
        raise ShapesilError(f"{path}: describes {len(X)} superquadric parts; expected one "
                            "(read it with read_superquadric_parts)")
    return X[0], doc


def largest_part(X):
    """Index of the part with the largest volume."""
    return int(np.argmax([sq.volume_of(x) for x in as_parts(X)]))
