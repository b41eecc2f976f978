"""Seed-to-seed spread in a study (``rtecl reproduce --seeds K``): each record is then the mean
of K exact frames with seeds 0 .. K - 1 (rtecl.engine.replicates), with every figure's values per
seed. A comparison the study draws (a verdict, a speed-up) is taken seed by seed: a verdict
*exceeds the spread* when every seed gives it, a ratio when its distance from 1 is more than
twice its seed-to-seed standard deviation."""

from __future__ import annotations

import statistics


def seeds_of(rec: dict) -> int:
    """The seeds a record is the mean of (1 for a single frame)."""
    return len((rec.get("seeds") or {}).get("seeds", [None]))


def per_seed(rec: dict) -> list[dict]:
    """The record as each of its seeds gave it: every figure with values per seed at that seed's
    value, the rest as recorded (one record for a single frame)."""
    figures = (rec.get("seeds") or {}).get("figures")
    if not figures:
        return [rec]
    return [{**rec, **{k: f["values"][i] for k, f in figures.items()}} for i in range(seeds_of(rec))]


def verdict_agreement(check, by: dict) -> list[str] | None:
    """Per verdict of ``check(by)``, how many seeds give it (None for single frames): each seed's
    verdicts from its own figures."""
    k = min(seeds_of(r) for r in by.values())
    if k < 2:
        return None
    seeds = {key: per_seed(r) for key, r in by.items()}
    runs = [check({key: s[i] for key, s in seeds.items()}) for i in range(k)]
    means = check(by)
    out = []
    for j, v in enumerate(means):
        same = sum(r[j].holds == v.holds for r in runs)
        out.append(f"exceeds the spread: the same in all {k} seeds" if same == k else
                   f"within the spread: the same in {same} of {k} seeds")
    return out


def ratio_spread(a: dict, b: dict, key: str) -> str:
    """``a[key] / b[key]`` seed by seed, as a suffix for a table cell: its standard deviation and
    ``~`` where the ratio is within twice of it from 1 (empty for single frames)."""
    sa, sb = per_seed(a), per_seed(b)
    if len(sa) < 2 or len(sa) != len(sb):
        return ""
    ratios = [x[key] / y[key] for x, y in zip(sa, sb) if x.get(key) and y.get(key)]
    if len(ratios) < 2:
        return ""
    sd = statistics.stdev(ratios)
    return f" ±{sd:.2f}" + (" ~" if abs(statistics.mean(ratios) - 1) <= 2 * sd else "")


def figure_spread(rec: dict, key: str, fmt: str, scale: float = 1.0) -> str:
    """A figure's seed-to-seed standard deviation, as a suffix for a table cell (empty for
    single frames)."""
    f = ((rec.get("seeds") or {}).get("figures") or {}).get(key)
    if not f or f["sd"] is None:
        return ""
    return f" ±{fmt.format(f['sd'] * scale)}"
