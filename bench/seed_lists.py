"""Seed lists on the benches' command lines: ``0-2``, ``100,105``, ``700-723,800``."""


def parse_seeds(text):
    """[int] of a comma-separated list of seeds and inclusive ranges; ValueError on anything else."""
    out = []
    for part in text.split(","):
        lo, _, hi = part.partition("-")
        out += list(range(int(lo), int(hi or lo) + 1))
    return out
