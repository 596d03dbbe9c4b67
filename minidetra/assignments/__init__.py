"""Classroom assignments: student versions of minidetra, graded by the tests (see docs/instructors.md).

Solution regions in minidetra's source are boxed by nbgrader's markers (`### BEGIN SOLUTION <assignment>` /
`### END SOLUTION`); `registry.py` lists the assignments. The command line:

    python -m minidetra.assignments list
    python -m minidetra.assignments make --out DIR [--only NAMES] [--force]
    python -m minidetra.assignments grade [DIR] [--only NAMES] [--isolate] [--timeout S] [--json OUT] ...
    python -m minidetra.assignments audit [--restore-each]

Files: `markers.py` (parse and rewrite regions), `registry.py` (the assignments), `make.py` (the student copy),
`notebooks.py` (the notebooks' solution cells and their stubs),
`grade.py` (score a submission, score table, JSON / JUnit reports, the audit), `tree.py` (the trusted copy of
the reference a submission is graded in), `runner.py` (the test process, with a time limit per assignment),
`_pytest_driver.py` (the pytest process `runner` starts inside the trusted tree).
"""
from minidetra.assignments.grade import GradeError, audit, format_table, grade, restore_each, write_junit
from minidetra.assignments.make import collect_regions, make_student_version, read_manifest, repository_files
from minidetra.assignments.markers import MarkerError, Region, parse_source, region_outputs, rewrite_source
from minidetra.assignments.notebooks import NotebookError, solution_cells, student_notebook
from minidetra.assignments.registry import (ASSIGNMENTS, Assignment, Part, get_assignments, library_imports,
                                            stub_message)

__all__ = ["ASSIGNMENTS", "Assignment", "GradeError", "MarkerError", "NotebookError", "Part", "Region", "audit",
           "collect_regions", "format_table", "get_assignments", "grade", "library_imports", "make_student_version",
           "parse_source", "read_manifest", "region_outputs", "repository_files", "restore_each", "rewrite_source",
           "solution_cells", "student_notebook", "stub_message", "write_junit"]
