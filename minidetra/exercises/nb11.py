"""Checks of the exercises of notebook 11, the ablations (paper Table 4).

`check_exercise_1` compares the learner's verdict rule with an independent one written here on hand-made cases
(every verdict, ranges that touch, ranges apart by less than a spread) and on every (variant, metric) of the shipped
table, where "beyond the noise" is `minidetra.ablations.resolved`. The other exercises train models (hours on a
CPU) and have no check. A failing check raises AssertionError with what was expected, what came, and a hint; it
never prints the answer.
"""
from __future__ import annotations

from typing import Callable, Sequence

from minidetra.ablations import TABLE_ORDER, resolved, summarize
from minidetra.exercises.nb00 import attempt, require

VERDICTS = ("n/a", "pending", "within noise", "no paper number", "no paper change", "reproduced", "contradicted")


def _verdict(ours: Sequence[float | None], full: Sequence[float | None], paper: float | None,
             paper_full: float | None) -> str:
    if not ours or not full or any(v is None for v in (*ours, *full)):
        return "n/a"
    if len(ours) < 2:
        return "pending"
    if len(full) < 2 or not (min(ours) > max(full) or min(full) > max(ours)):
        return "within noise"
    if paper is None or paper_full is None:
        return "no paper number"
    if paper == paper_full:
        return "no paper change"
    # the same way: both above or both below the full model (whether higher is better does not matter: it flips
    # both directions at once)
    ours_up = sum(ours) / len(ours) > sum(full) / len(full)
    return "reproduced" if ours_up == (paper > paper_full) else "contradicted"


HAND_MADE = [  # (what, ours, full, paper, paper_full)
    ("a variant value is n/a", [0.5, None], [0.6, 0.62, 0.61], 90.0, 92.0),
    ("one seed of the variant", [0.40], [0.6, 0.62, 0.61], 90.0, 92.0),
    ("overlapping ranges", [0.58, 0.61], [0.6, 0.62, 0.61], 90.0, 92.0),
    ("ranges that touch at 0.6", [0.55, 0.6], [0.6, 0.62, 0.61], 90.0, 92.0),
    ("ranges apart although the means differ by less than the full model's spread", [0.55, 0.58],
     [0.60, 0.61, 0.70], 90.0, 92.0),
    ("ranges that overlap although the means differ by more than the full model's spread", [0.50, 0.61],
     [0.60, 0.61, 0.62], 90.0, 92.0),
    ("apart, both lower AP (worse), paper lower too", [0.50, 0.52], [0.6, 0.62, 0.61], 90.0, 92.0),
    ("apart, lower AP, but the paper's higher", [0.50, 0.52], [0.6, 0.62, 0.61], 93.0, 92.0),
    ("apart, higher minADE (worse), paper higher too", [3.1, 3.3], [2.5, 2.6, 2.8], 0.69, 0.55),
    ("apart, lower minADE (better), paper higher (worse)", [2.0, 2.1], [2.5, 2.6, 2.8], 0.69, 0.55),
    ("apart, the paper has no number", [3.1, 3.3], [2.5, 2.6, 2.8], None, 0.55),
    ("apart, the paper shows no change", [3.1, 3.3], [2.5, 2.6, 2.8], 0.55, 0.55),
    ("one seed of the full model", [0.50, 0.52], [0.6], 90.0, 92.0),
]

HINTS = {
    "n/a": "any missing value (None) in either model makes the comparison n/a, before anything else",
    "pending": "a variant with a single seed says nothing about its own noise: 'pending', even when it lies far away",
    "within noise": "beyond the noise means the two ranges over seeds do not overlap; ranges that touch overlap",
    "no paper number": "only once the difference is beyond the noise does the paper matter; None there is 'no paper "
                       "number'",
    "no paper change": "equal paper values give no direction to agree with",
    "reproduced": "compare directions: is our mean above or below the full model's, and is the paper's?",
    "contradicted": "compare directions: is our mean above or below the full model's, and is the paper's?",
}


def check_exercise_1(verdict: Callable, table: dict, paper: dict) -> None:
    """Exercise 1: the verdict of one comparison of section 4, as a function.

    verdict(ours, full, paper_value, paper_full) -> one of VERDICTS. ours, full: a metric's values
    over the seeds of the variant and of the full model (None where recall never reached 80 %); paper_value,
    paper_full: the paper's numbers (None where it has none). In this order: "n/a" if any value of ours or full is
    None; "pending" if the variant has fewer than 2 seeds; "within noise" unless the two ranges over seeds are
    apart (they need 2 seeds each; touching ranges overlap); "no paper number" / "no paper change" if a paper value
    is None / the two are equal; else "reproduced" when our mean and the paper's move the same way from the full
    model's (both up or both down), "contradicted" when not. Checked on hand-made cases and on every (variant,
    metric) of `table` (e.g. the shipped JSON) with `paper` ({variant: values in TABLE_ORDER}).
    """
    for what, ours, full, p, pf in HAND_MADE:
        expected = _verdict(ours, full, p, pf)
        got = attempt(1, verdict, list(ours), list(full), p, pf)
        require(got in VERDICTS, 1, f"{what}: expected one of {VERDICTS}, got {got!r}", "return one of VERDICTS")
        require(got == expected, 1, f"{what} (ours {ours}, full model {full}, paper {p} vs {pf}): you say "
                f"{got!r}, which is not right", HINTS[expected])
    rows = table["variants"]
    values = {(r["name"], key): [] for r in rows for key in TABLE_ORDER}
    for r in rows:
        for key in TABLE_ORDER:
            values[r["name"], key].append(r["final"][key])
    summary, checked = summarize(rows), 0
    for name in dict.fromkeys(r["name"] for r in rows):
        if name == "full" or name not in paper:
            continue
        for i, key in enumerate(TABLE_ORDER):
            ours, full = values[name, key], values["full", key]
            got = attempt(1, verdict, list(ours), list(full), paper[name][i], paper["full"][i])
            expected = _verdict(ours, full, paper[name][i], paper["full"][i])
            if expected not in ("n/a", "pending"):
                assert (expected != "within noise") == resolved(summary[name][key], summary["full"][key])
            require(got == expected, 1, f"{name}, {key} of the table: you say {got!r}, which is not right",
                    HINTS[expected])
            checked += 1
    print(f"exercise 1 passes: {len(HAND_MADE)} hand-made comparisons and {checked} of the table")
