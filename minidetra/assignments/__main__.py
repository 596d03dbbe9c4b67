"""`python -m minidetra.assignments COMMAND ...`: list, make, grade and audit classroom assignments.

    list                                    the assignments, their notebooks and expected effort
    make --out DIR [--only NAMES] [--force] a student version of this repository in DIR
    grade [DIR] [--only NAMES] [--isolate] [--timeout S] [--reference REPO] [--json OUT] [--junit OUT.xml]
          [--junit-dir DIR]                 score table of the assignments' tests, run on the student files of
                                            DIR in a trusted copy of the reference
    audit [--restore-each]                  check that every grading test passes on the reference and runs
                                            only its own assignment's solution regions

NAMES: assignment names separated by commas or spaces. Exit status: 0 success (grade: every test passed),
1 grade: some test failed / audit: problems found, 2 a one-line error (`error: file:line: problem`).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from minidetra.assignments.grade import REPOSITORY, TIME_LIMIT_S, GradeError, audit, format_table, grade, restore_each
from minidetra.assignments.make import make_student_version
from minidetra.assignments.markers import MarkerError
from minidetra.assignments.registry import ASSIGNMENTS


def _names(values: list[str] | None) -> list[str] | None:
    if not values:
        return None
    return [n for v in values for n in v.replace(",", " ").split() if n]


def _list(args: argparse.Namespace) -> int:
    width = max(len(a.name) for a in ASSIGNMENTS)
    for a in ASSIGNMENTS:
        print(f"{a.name:<{width}}  ~{a.minutes:>3} min  {a.title}")
        print(f"{'':<{width}}  read: {a.notebook}, section '{a.section}'")
        for p in a.parts:
            reached = f"; called through {p.public}()" if p.public else ""
            print(f"{'':<{width}}  edit: {p.path}::{p.function} ({p.what}{reached})")
            if p.defines:
                print(f"{'':<{width}}        the lines after its region need {p.defines}")
    return 0


def _make(args: argparse.Namespace) -> int:
    manifest = make_student_version(args.root, args.out, only=_names(args.only), force=args.force)
    stubbed = [r for r in manifest["regions"] if r["stubbed"]]
    cells = [c for c in manifest["notebook_cells"] if c["stubbed"]]
    print(f"student version in {args.out}: {len(stubbed)} solution regions stubbed "
          f"({', '.join(manifest['stubbed']) or 'none'}), {len(manifest['regions']) - len(stubbed)} kept; "
          f"{len(cells)} notebook solution cells stubbed, {len(manifest['notebook_cells']) - len(cells)} kept")
    return 0


def _grade(args: argparse.Namespace) -> int:
    report = grade(args.dir, names=_names(args.only), timeout=args.timeout, junit=args.junit,
                   junit_dir=args.junit_dir, reference=args.reference, isolate=args.isolate)
    print(format_table(report))
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
    return 0 if report["passed"] == report["total"] and not report["import_errors"] else 1


def _audit(args: argparse.Namespace) -> int:
    result = audit(args.root)
    report = result["report"]
    print(f"grading tests on the reference: {report['passed']} / {report['total']} passed "
          f"({report['seconds']:.1f} s)")
    problems = list(result["problems"])
    if args.restore_each:
        problems += restore_each(args.root)
    for line in problems:
        print(f"problem: {line}")
    if not problems:
        print("ok: every grading test runs only its own assignment's solution regions"
              + (", and restoring each assignment alone makes exactly it pass" if args.restore_each else ""))
    return 1 if problems else 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m minidetra.assignments", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    sub.add_parser("list", help="list the assignments").set_defaults(run=_list)

    make = sub.add_parser("make", help="make a student version of the repository")
    make.add_argument("--out", type=Path, required=True, help="folder for the student version")
    make.add_argument("--only", nargs="+", help="assignments to stub (default: all)")
    make.add_argument("--force", action="store_true", help="replace an earlier student version in --out")
    make.add_argument("--root", type=Path, default=REPOSITORY, help="the reference repository (default: this one)")
    make.set_defaults(run=_make)

    grade_p = sub.add_parser("grade", help="run the assignments' tests on the code in DIR")
    grade_p.add_argument("dir", nargs="?", type=Path, default=Path("."), help="folder to grade (default: .)")
    grade_p.add_argument("--only", nargs="+", help="assignments to grade (default: those stubbed in DIR, or all)")
    grade_p.add_argument("--json", type=Path, help="write the report as JSON")
    grade_p.add_argument("--junit", type=Path, help="write JUnit XML, one <testsuite> per assignment")
    grade_p.add_argument("--junit-dir", type=Path, help="write one JUnit XML file per assignment into this folder")
    grade_p.add_argument("--timeout", type=float, default=TIME_LIMIT_S,
                         help=f"seconds for each assignment, and for collecting the tests (default {TIME_LIMIT_S:g})")
    grade_p.add_argument("--isolate", action="store_true",
                         help="grade each assignment alone, with the reference code for every other assignment")
    grade_p.add_argument("--reference", type=Path, default=REPOSITORY,
                         help="the reference repository whose tests grade DIR (default: this one)")
    grade_p.set_defaults(run=_grade)

    audit_p = sub.add_parser("audit", help="check that the grading tests isolate their assignments")
    audit_p.add_argument("--restore-each", action="store_true",
                         help="also grade one student version per assignment with only it restored (slow)")
    audit_p.add_argument("--root", type=Path, default=REPOSITORY, help="the reference repository (default: this one)")
    audit_p.set_defaults(run=_audit)

    args = parser.parse_args(argv)
    try:
        return args.run(args)
    except (MarkerError, GradeError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
