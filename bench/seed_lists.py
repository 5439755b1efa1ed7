"""What the benches share: seed lists on their command lines (``0-2``, ``100,105``, ``700-723,800``)
and running one function over many scenes in worker processes."""

import sys


def parse_seeds(text):
    """[int] of a comma-separated list of seeds and inclusive ranges; ValueError on anything else."""
    out = []
    for part in text.split(","):
        lo, _, hi = part.partition("-")
        out += list(range(int(lo), int(hi or lo) + 1))
    return out


def _call(args):
    fn, a = args
    return fn(*a)


def each(fn, work, jobs, show):
    """Yield ``fn(*w)`` for each ``w`` of ``work`` in order, in ``jobs`` spawned workers, each result
    shown (``show``) as it arrives."""
    if jobs > 1:
        import multiprocessing as mp

        with mp.get_context("spawn").Pool(jobs) as pool:
            for r in pool.imap(_call, [(fn, w) for w in work]):
                show(r)
                sys.stdout.flush()
                yield r
    else:
        for w in work:
            r = fn(*w)
            show(r)
            sys.stdout.flush()
            yield r
