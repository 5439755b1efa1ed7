"""shapesil evaluate superquadric.json --truth truth.json"""

from __future__ import annotations

import time

import click

from stages.evaluate import find_truth, run_evaluate
from stages.formats.fileformats import check_output, dumps, write_json

from .options import log, overwrite_option, shapesil_command


@shapesil_command("evaluate")
@click.argument("superquadric", type=click.Path())
@click.option("--truth", type=click.Path(),
              help="truth.json of the simulated scene [default: the one the result was made from: superquadric.json's "
                   "fit.truth, or the truth its views name].")
@click.option("-o", "--output", type=click.Path(), default=None, help="Also write the evaluation to this file.")
@overwrite_option
def evaluate(superquadric, truth, output, overwrite):
    """Compare SUPERQUADRIC with the ground truth: v_f, volumetric IoU, centre and parameter errors.

    Prints the evaluation as JSON on stdout. With several parts (on either side)
    the IoU, v_f and centre are the union's, and the parameter errors are given
    per matched part (part_matches). The rotation error is modulo the
    truth's symmetries (a cylinder: its axis direction only; a sphere: none; a
    box: modulo its 90-degree symmetries). Without --truth, the truth the result
    was made from is used (reconstruct and segment carry it along).

    \b
    Examples:
      shapesil evaluate out/superquadric.json --truth sample_data/box/truth.json
      shapesil evaluate out/superquadric.json
    """
    if truth is None:
        truth = find_truth(superquadric)
        if truth is None:
            raise click.UsageError(f"{superquadric}: names no truth (no fit.truth, and its views have none): give --truth")
    if output:
        check_output(output, overwrite, inputs=[superquadric, truth], command="evaluate",
                     writes=("evaluation", (".json",)))
    t0 = time.perf_counter()
    doc = run_evaluate(superquadric, truth)
    log.info("evaluate: IoU %.4f, v_f %.4f, centre error %.3g (%.2f%% of the largest half-size)%s, %.0f ms",
             doc["iou"], doc["volume_fraction"], doc["centre_error"], 100 * doc["centre_error_relative"],
             "" if doc["parts"] == doc["truth_parts"] == 1 else
             f" of the union of {doc['parts']} part(s) against {doc['truth_parts']} true part(s); "
             "parameter errors: n/a for several parts (per part in part_matches)",
             1000 * (time.perf_counter() - t0))
    if output:
        write_json(output, doc)
    click.echo(dumps(doc), nl=False)
