"""Markdown tables made from shipped evaluation JSON, kept inside README files between markers.

A README that reports results holds, for each table, a marker line naming the table's kind and its JSON files
(paths relative to the README), the table, and an end marker:

    <!-- table: blocks eval_test256.json -->
    | block | AP@0.5 | ... |
    <!-- end table -->

`python -m minidetra.report README.md [...]` rewrites every marked table from its JSON; `--check` only reports
(exit 1) the tables that no longer match. `tests/test_results.py` runs the check on the shipped READMEs, so a
number in a README cannot drift from the evaluation it quotes. Kinds:

* ``blocks FILE``: one row per refinement block, then the baselines -- every metric as "value [lo, hi]" with
  the 95 % bootstrap interval when the JSON has one;
* ``dynamic FILE``: forecasting metrics on moving objects only, for the baselines and every block, then the
  moving cars heading along / across the ego's x axis;
* ``rotations FILE FILE ...``: AP@0.5, AP@0.7, minADE@6 and MR@6 of the final block for each file (the same
  split rotated about the ego by the file's "rotation_deg"), with the change from the first file;
* ``targets FILE [ROTATED ...]``: the results issue's targets (`target_checks`), each with its figure and
  "met" / "missed";
* ``runs DIR DIR ...``: one row per training run, from the folders that hold its evaluation
  (``eval_test256.json`` and ``eval_test256_rot{30,45,90,180}.json``, the layout of `checkpoints/tiny/` and of
  the records in `results/`): the final block's AP@0.5, AP@0.7, minADE@6 and MR@6, AP@0.5 turned by 45°, the
  moving cars' minADE@6 across the ego's axis over along it, and how many targets the run meets.
"""
from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

from minidetra.atomic import write_text_atomic
from minidetra.errors import MinidetraError
from minidetra.metrics.evaluate import PERCENT_KEYS

MARKER = re.compile(r"<!-- table: (?P<spec>[^>]*?) -->\n(?P<body>.*?)<!-- end table -->", re.S)
BLOCK_COLUMNS = (("occ_ap", "OccAP"), ("traj_ap", "TrajAP"), ("ap@0.3", "AP@0.3"), ("ap@0.5", "AP@0.5"),
                 ("ap@0.7", "AP@0.7"), ("mr@1", "MR K=1"), ("mr@6", "MR K=6"), ("ade@1", "ADE K=1"),
                 ("ade@6", "ADE K=6"), ("fde@1", "FDE K=1"), ("fde@6", "FDE K=6"), ("bfde@6", "bFDE K=6"))
DYNAMIC_COLUMNS = (("mr@1", "MR K=1"), ("mr@6", "MR K=6"), ("ade@1", "ADE K=1"), ("ade@6", "ADE K=6"),
                   ("fde@1", "FDE K=1"), ("fde@6", "FDE K=6"))
ROTATION_COLUMNS = (("ap@0.5", "AP@0.5"), ("ap@0.7", "AP@0.7"), ("ade@6", "minADE K=6"), ("mr@6", "MR K=6"))


def cell(row: dict, key: str) -> str:
    """'value [lo, hi]' (AP and MR in %, distances in m); 'n/a' where the metric is undefined."""
    value = row.get(key)
    if value is None:
        return "n/a"
    scale, digits = (100.0, 1) if key in PERCENT_KEYS else (1.0, 2)
    text = f"{scale * value:.{digits}f}"
    interval = (row.get("ci") or {}).get(key)
    if interval is not None:
        text += f" [{scale * interval[0]:.{digits}f}, {scale * interval[1]:.{digits}f}]"
    return text


def _markdown(head: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def blocks_table(results: dict) -> str:
    """Every block's row, then the header + stationary and header + constant-velocity baselines."""
    rows = [[f"i={r['block']}"] + [cell(r, k) for k, _ in BLOCK_COLUMNS] for r in results["blocks"]]
    base = results.get("baselines") or {}
    for name, label in (("header_static", "header + stationary"), ("cv_cascade", "header + const. velocity")):
        if name in base:
            rows.append([label] + [cell(base[name], k) for k, _ in BLOCK_COLUMNS])
    return _markdown(["block"] + [h for _, h in BLOCK_COLUMNS], rows)


def dynamic_table(results: dict) -> str:
    """Forecasting on moving objects: baselines, every block, and the final block along / across ego x."""
    dyn = results["baselines"]["dynamic_objects"]
    rows = [["header + stationary", str(dyn["header_static"]["num_objects"])]
            + [cell(dyn["header_static"], k) for k, _ in DYNAMIC_COLUMNS],
            ["header + const. velocity", str(dyn["cv_cascade"]["num_objects"])]
            + [cell(dyn["cv_cascade"], k) for k, _ in DYNAMIC_COLUMNS]]
    rows += [[f"DeTra i={r['block']}", str(r["num_objects"])] + [cell(r, k) for k, _ in DYNAMIC_COLUMNS]
             for r in dyn["blocks"]]
    for group, both in results["baselines"].get("dynamic_by_heading", {}).items():
        for name, row in (("header + const. velocity", both["cv_cascade"]), ("DeTra final", both["final"])):
            rows.append([f"{name}, {group} ego x", str(row["num_objects"])] + [cell(row, k) for k, _ in DYNAMIC_COLUMNS])
    return _markdown(["moving objects", "n"] + [h for _, h in DYNAMIC_COLUMNS], rows)


def rotations_table(results: list[dict]) -> str:
    """The final block on the same split rotated by each file's angle; the change is against the first file."""
    first = results[0]["final"]
    rows = []
    for res in results:
        row = res["final"]
        cells = [f"{res.get('rotation_deg', 0.0):g}°"]
        for key, _ in ROTATION_COLUMNS:
            change = ""
            if row.get(key) is not None and first.get(key) is not None:
                delta = row[key] - first[key]
                change = (f" ({100 * delta:+.1f})" if key in PERCENT_KEYS
                          else f" ({100 * delta / first[key]:+.0f} %)")
            cells.append(cell(row, key) + change)
        rows.append(cells)
    return _markdown(["rotation"] + [h for _, h in ROTATION_COLUMNS], rows)


def _fmt(value: float | None, key: str) -> str:
    return "n/a" if value is None else (f"{100 * value:.1f} %" if key in PERCENT_KEYS else f"{value:.2f} m")


def target_checks(results: dict, rotated: list[dict] = ()) -> list[tuple[str, str, bool | None]]:
    """The results issue's targets for a shipped model: (target, measured figure, met?) with met = None where a
    figure is undefined. `results` is the evaluation with baselines; `rotated` the same split rotated."""
    blocks, final = results["blocks"], results["final"]
    base = results.get("baselines") or {}
    out: list[tuple[str, str, bool | None]] = []

    def check(name: str, figure: str, ok) -> None:
        out.append((name, figure, None if ok is None else bool(ok)))

    ap5, ap7 = final["ap@0.5"], [b["ap@0.7"] for b in blocks]
    check("AP@0.5 >= 95 % (final block)", cell(final, "ap@0.5"), ap5 >= 0.95)
    check("AP@0.7 final >= block 0 + 3 points", f"{100 * ap7[0]:.1f} -> {100 * ap7[-1]:.1f} %",
          ap7[-1] - ap7[0] >= 0.03)
    check("AP@0.7 never below the block before", " -> ".join(f"{100 * a:.1f}" for a in ap7),
          all(b >= a for a, b in zip(ap7, ap7[1:])))
    ade6 = [b["ade@6"] for b in blocks]
    check("minADE@6 better at each block than the one before", " -> ".join(_fmt(a, "ade@6") for a in ade6),
          None if None in ade6 else all(b < a for a, b in zip(ade6, ade6[1:])))
    check("minADE@6 <= 1.0 m", cell(final, "ade@6"), None if final["ade@6"] is None else final["ade@6"] <= 1.0)
    check("MR@6 <= 20 %", cell(final, "mr@6"), None if final["mr@6"] is None else final["mr@6"] <= 0.20)
    dyn = base.get("dynamic_objects", {})
    for label, ours, cascade in (("all objects", final, base.get("cv_cascade")),
                                 ("moving objects", (dyn.get("blocks") or [{}])[-1], dyn.get("cv_cascade"))):
        for key in ("ade@1", "fde@1", "mr@1"):
            a, c = ours.get(key), (cascade or {}).get(key)
            check(f"{key.upper()} below the constant-velocity cascade ({label})",
                  f"{_fmt(a, key)} vs {_fmt(c, key)}", None if a is None or c is None else a < c)
    heading = base.get("dynamic_by_heading")
    if heading:
        along, across = heading["along"]["final"]["ade@6"], heading["across"]["final"]["ade@6"]
        check("moving cars across ego x: minADE@6 <= 1.5 x those along it",
              f"{_fmt(across, 'ade@6')} vs {_fmt(along, 'ade@6')}",
              None if along is None or across is None else across <= 1.5 * along)
    for rot in rotated:
        r = rot["final"]
        angle = rot.get("rotation_deg", 0.0)
        check(f"rotated {angle:g}°: AP@0.5 within 3 points", f"{_fmt(r['ap@0.5'], 'ap@0.5')} vs {_fmt(ap5, 'ap@0.5')}",
              abs(r["ap@0.5"] - ap5) <= 0.03)
        a, b = r["ade@6"], final["ade@6"]
        check(f"rotated {angle:g}°: minADE@6 within 10 %", f"{_fmt(a, 'ade@6')} vs {_fmt(b, 'ade@6')}",
              None if a is None or b is None else abs(a - b) <= 0.1 * b)
    return out


def targets_table(results: list[dict]) -> str:
    """`target_checks` of the first file (the rest: its rotated copies) as a markdown table."""
    rows = [[name, figure, {True: "met", False: "**missed**", None: "n/a"}[ok]]
            for name, figure, ok in target_checks(results[0], results[1:])]
    return _markdown(["target", "measured", ""], rows)


RUN_ANGLES = (30, 45, 90, 180)                    # the rotated copies of the split that every run folder holds


def runs_table(folders: list[Path], labels: list[str]) -> str:
    """One row per run folder (see the module docstring); `labels` name the rows."""
    rows = []
    for folder, label in zip(folders, labels):
        res = json.loads((folder / "eval_test256.json").read_text())
        rotated = [json.loads((folder / f"eval_test256_rot{deg}.json").read_text()) for deg in RUN_ANGLES]
        final, at45 = res["final"], rotated[RUN_ANGLES.index(45)]["final"]
        heading = res["baselines"]["dynamic_by_heading"]
        across, along = heading["across"]["final"]["ade@6"], heading["along"]["final"]["ade@6"]
        checks = target_checks(res, rotated)
        rows.append([label] + [cell(final, k) for k in ("ap@0.5", "ap@0.7", "ade@6", "mr@6")]
                    + [cell(at45, "ap@0.5"), "n/a" if None in (across, along) else f"{across / along:.2f}x",
                       f"{sum(ok is True for _, _, ok in checks)} of {len(checks)}"])
    return _markdown(["run", "AP@0.5", "AP@0.7", "minADE K=6", "MR K=6", "AP@0.5 at 45°",
                      "moving cars' minADE K=6, across / along ego x", "targets met"], rows)


KINDS = {"blocks": blocks_table, "dynamic": dynamic_table}


def render(spec: str, folder: Path) -> str:
    """The table a marker `spec` ("KIND FILE [FILE ...]") asks for, from JSON files relative to `folder`."""
    kind, *files = spec.split()
    if not files:
        raise ValueError(f"table marker {spec!r}: name a kind and at least one JSON file")
    if kind == "runs":                              # folders, labelled by their path without the leading ../
        return runs_table([folder / f for f in files], [re.sub(r"^(\.\./|\./)+", "", f) for f in files])
    results = [json.loads((folder / f).read_text()) for f in files]
    if kind == "rotations":
        return rotations_table(results)
    if kind == "targets":
        return targets_table(results)
    if kind not in KINDS or len(files) != 1:
        kinds = sorted(KINDS) + ["rotations", "runs", "targets"]
        raise ValueError(f"table marker {spec!r}: kind must be one of {kinds} "
                         f"({'one file' if kind in KINDS else 'files'} after it)")
    return KINDS[kind](results[0])


def refresh(text: str, folder: Path) -> str:
    """`text` with every marked table regenerated."""
    return MARKER.sub(lambda m: f"<!-- table: {m['spec']} -->\n{render(m['spec'], folder)}<!-- end table -->", text)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m minidetra.report", description=__doc__.splitlines()[0])
    p.add_argument("files", nargs="+", type=Path, help="markdown files with table markers")
    p.add_argument("--check", action="store_true", help="only report tables that differ from their JSON (exit 1)")
    args = p.parse_args(argv)
    stale = []
    for path in args.files:
        try:
            text = path.read_text(encoding="utf-8")
            new = refresh(text, path.parent)
        except (OSError, ValueError, KeyError) as err:     # a missing or broken JSON file: one line, no change
            reason = f"missing key {err}" if isinstance(err, KeyError) else str(err)
            print(f"error: {path}: {reason}", file=sys.stderr)
            return 1
        if new != text:
            stale.append(path)
            if not args.check:
                try:
                    write_text_atomic(path, new)           # never a half-written README
                except MinidetraError as err:              # e.g. a full disk: one line, the README as it was
                    print(f"error: {err}", file=sys.stderr)
                    return 1
    for path in stale:
        print(f"{path}: {'tables differ from their JSON' if args.check else 'tables refreshed'}")
    return 1 if (args.check and stale) else 0


if __name__ == "__main__":
    sys.exit(main())
