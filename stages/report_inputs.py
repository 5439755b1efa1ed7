"""Finding a run's inputs for the report: its views, truth, cloud and evaluation."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from stages.errors import ShapesilError
from stages.formats.fileformats import load_json, read_json, resolve

# --- finding a run's inputs ---------------------------------------------------------------

@dataclass
class RunInputs:
    run_dir: Path
    superquadric: Path
    cloud: Path | None
    views: Path | None
    truth: Path | None
    evaluation: Path | None
    notes: list = field(default_factory=list)


def _find_truth(run_dir, sq_path, views, notes):
    """The run's truth: RUN_DIR/truth.json; superquadric.json's ``fit.truth`` or the
    truth of its ``fit.views`` (``stages.evaluate.find_truth``); the truth of the
    views found (the one they name, or truth.json beside them); RUN_DIR/run.json's
    ``truth`` (batch). A truth that is named but missing is a note."""
    from stages.evaluate import find_truth
    from stages.formats.viewset import truth_reference

    candidates = [run_dir / "truth.json", find_truth(sq_path), truth_reference(views) if views else None]
    run_json = run_dir / "run.json"
    if run_json.is_file():
        rd = load_json(run_json)
        if isinstance(rd, dict) and isinstance(rd.get("truth"), str):
            candidates.append(resolve(run_json, rd["truth"]))
    candidates = [Path(c) for c in candidates if c is not None]
    found = next((c for c in candidates if c.is_file()), None)
    missing = [c for c in candidates[1:] if not c.is_file()]
    if found is None and missing:
        notes.append(f"{missing[0]}: the truth the run names is missing: the evaluation is left out")
    return found


def find_run_inputs(run_dir, views=None, truth=None):
    """Locate a run's files. ``views`` / ``truth`` override; otherwise views come
    from superquadric.json's ``fit.views`` (relative to it: the views the fit used,
    the segmented copy when reconstruct segmented), RUN_DIR/views.json or
    RUN_DIR/run.json's ``views``; the truth as ``_find_truth`` says."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise ShapesilError(f"{run_dir}: no such folder (expected a run folder with superquadric.json)")
    sq_path = run_dir / "superquadric.json"
    if not sq_path.is_file():
        raise ShapesilError(f"{run_dir}: has no superquadric.json (is it a `shapesil reconstruct` output folder?)")
    notes = []
    cloud = run_dir / "cloud.ply"
    if not cloud.is_file():
        notes.append("no cloud.ply in the run folder: the cloud picture is left out")
        cloud = None
    if views is not None:
        views = Path(views)
    else:
        doc = load_json(sq_path)
        ref = (doc.get("fit") or {}).get("views") if isinstance(doc, dict) else None
        candidates = []
        if isinstance(ref, str):
            candidates.append(resolve(sq_path, ref))
        candidates.append(run_dir / "views.json")
        run_json = run_dir / "run.json"
        if run_json.is_file():
            rd = load_json(run_json)
            if isinstance(rd, dict) and isinstance(rd.get("views"), str):
                candidates.append(resolve(run_json, rd["views"]))
        views = next((c for c in candidates if Path(c).is_file()), None)
        if views is None:
            notes.append("views not found (give --views): the per-view pictures are left out")
    if truth is not None:
        truth = Path(truth)
    else:
        truth = _find_truth(run_dir, sq_path, views, notes)
    evaluation = run_dir / "evaluation.json"
    return RunInputs(run_dir, sq_path, cloud, views, truth, evaluation if evaluation.is_file() else None, notes)


def evaluation_for(inputs):
    """The evaluation dict: RUN_DIR/evaluation.json, else stages.evaluate on the truth."""
    if inputs.evaluation is not None:
        return read_json(inputs.evaluation, "evaluation")
    if inputs.truth is None:
        return None
    try:
        from stages.evaluate import run_evaluate
    except ImportError:
        inputs.notes.append("stages.evaluate is not available: evaluation left out")
        return None
    return run_evaluate(inputs.superquadric, inputs.truth)


def truth_params(truth_path):
    """(equivalent superquadric (11,) or None for a mesh or union, the truth's volume)."""
    from stages.formats.solid_file import read_truth

    solid, doc = read_truth(truth_path)
    return solid.equivalent_superquadric(), float(solid.volume)
