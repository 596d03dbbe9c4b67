"""Classroom assignments: marker parsing and its errors, the student version, grading, and isolation.

Fast checks use a small synthetic repository (a fake `minidetra` package with two assignments) made in a
temporary folder. The checks on the real repository share one student version of every assignment and three
pytest runs: the student version (every assignment fails, at its own stub), the audit (on the reference every
grading test passes and runs only its own assignment's regions) and one assignment restored (exactly it passes).
"""
import ast
import json
import os
import re
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

from minidetra.assignments import (ASSIGNMENTS, Assignment, GradeError, MarkerError, Part, audit, collect_regions,
                                   format_table, grade, make_student_version, parse_source, region_outputs,
                                   repository_files)
from minidetra.assignments.__main__ import main
from minidetra.assignments.notebooks import defined_functions, later_reads

REPO = Path(__file__).resolve().parents[1]
TOOLING = ("minidetra/assignments/", "tests/test_assignments.py", "docs/instructors.md")
B, E = "### BEGIN SOLUTION", "### END SOLUTION"       # spelled out here, so this file holds no marker line


# ------------------------------------------------------------------------------------------------ markers
def source(*lines: str) -> str:
    return "\n".join(lines) + "\n"


GOOD = source(
    '"""A toy module."""',
    "",
    "",
    "def area(w: float, h: float) -> float:",
    '    """Area of a w x h rectangle (m^2)."""',
    f"    {B} rect",
    "    return w * h",
    f"    {E}",
    "",
    "",
    "class Shape:",
    "    def perimeter(self, w: float, h: float) -> float:",
    '        """Perimeter of a w x h rectangle (m)."""',
    "        total = 0.0",
    f"        {B} rect",
    "        total = 2 * (w + h)",
    f"        {E} rect",
    "        return total",
    "",
    "",
    "def double(x: float) -> float:",
    '    """2 x."""',
    f"    {B} twice",
    "    if x:",
    "        return x + x",
    "",
    "    return 0.0",
    f"    {E}",
)


def test_parse_finds_regions_with_their_functions_and_lines():
    regions = parse_source(GOOD, "minidetra/toy.py", {"rect", "twice"})
    assert [(r.name, r.function, r.begin, r.end, r.indent) for r in regions] == [
        ("rect", "area", 6, 8, "    "), ("rect", "Shape.perimeter", 15, 17, "        "),
        ("twice", "double", 23, 28, "    ")]
    assert regions[2].code == ("    if x:", "        return x + x", "", "    return 0.0")
    assert regions[0].key == "minidetra/toy.py:6"


def _body(*lines: str) -> str:
    return source("def f(x):", '    """Doc."""', *lines)


@pytest.mark.parametrize("text, line, problem", [
    (_body(f"    {B} rect", "    return x"), 3, "has no END SOLUTION"),
    (_body("    y = x", f"    {E}", "    return y"), 4, "END SOLUTION without a BEGIN"),
    (_body(f"    {B} rect", f"    {B} twice", "    return x", f"    {E}", f"    {E}"), 4, "cannot nest"),
    (_body(f"    {B} nope", "    return x", f"    {E}"), 3, "unknown assignment 'nope'"),
    (_body(f"    {B} rect", "    return x", f"    {E} twice"), 5, "closes the region 'rect' opened at line 3"),
    (_body(f"    {B}", "    return x", f"    {E}"), 3, "needs an assignment name"),
    (_body(f"    {B} rect please", "    return x", f"    {E}"), 3, "malformed marker"),
    (_body("    ## BEGIN SOLUTION rect", "    return x"), 3, "malformed marker"),
    (_body(f"    {B} rect", "    # nothing here", f"    {E}"), 3, "holds no code"),
    (_body(f"    {B} rect", "    y = x", "  z = x", f"    {E}"), 5, "indented less"),
    (_body(f"{B} rect", "    return x", E), 4, "not indented like its BEGIN SOLUTION marker"),
    (source(f"{B} rect", "X = 1", E), 1, "not inside a function body"),
])
def test_marker_errors_name_file_and_line(text, line, problem):
    with pytest.raises(MarkerError) as err:
        parse_source(text, "minidetra/bad.py", {"rect", "twice"})
    message = str(err.value)
    assert message.startswith(f"minidetra/bad.py:{line}: ") and problem in message
    assert "\n" not in message


# ------------------------------------------------------------------------------------------------ region outputs
OUTPUTS = source(
    "def middle(a, b):",
    '    """Doc."""',
    f"    {B} rect",
    "    scratch = a + b",
    "    total, other = 2 * scratch, a",
    "    if a:",
    "        flag = True",
    f"    {E}",
    "    return total + flag + b",
    "",
    "",
    "def in_loop(xs):",
    '    """Doc."""',
    "    out, state = [], 0",
    "    for x in xs:",
    "        y = x + state",
    f"        {B} rect",
    "        out.append(y)",
    "        state = y",
    "        unused = 2 * y",
    f"        {E}",
    "    return out",
    "",
    "",
    "def returns(x):",
    '    """Doc."""',
    f"    {B} rect",
    "    with open(x) as f:",
    "        y = f.read()",
    "        return y",
    f"    {E}",
    "    y = 0",
    "    return y",
)


def test_region_outputs_are_the_variables_the_lines_after_it_read():
    """A region in the middle of a function must leave what the rest reads: bindings, in-place changes (also
    for the next turn of a loop); a region that ends in a return (here inside a with block) leaves nothing."""
    regions = parse_source(OUTPUTS, "minidetra/toy.py")
    assert [region_outputs(OUTPUTS, r) for r in regions] == [["total", "flag"], ["out", "state"], []]
    assert [region_outputs(GOOD, r) for r in parse_source(GOOD, "minidetra/toy.py")] == [[], ["total"], []]


# ------------------------------------------------------------------------------------------------ a toy repo
TOY_ASSIGNMENTS = (
    Assignment("rect", "Rectangles", (Part("minidetra/toy.py", "area", "the area"),
                                      Part("minidetra/toy.py", "Shape.perimeter", "the perimeter",
                                           defines="total, the perimeter (m)")),
               ("tests/test_rect.py",), "notebooks/01_toy.ipynb", "2. Rectangles", 10),
    Assignment("twice", "Doubling", (Part("minidetra/toy.py", "double", "doubling"),),
               ("tests/test_twice.py::test_double", "tests/test_twice.py::test_gone"),
               "notebooks/01_toy.ipynb", "3. Doubling", 5),
)


def make_toy_repo(root: Path) -> Path:
    """A repository with a fake `minidetra` package (so grading must import *this* one), tests and data."""
    files = {
        "pytest.ini": "[pytest]\n",
        "minidetra/__init__.py": '"""A toy package."""\n',
        "minidetra/toy.py": GOOD,
        "minidetra/assignments/notes.py": f'"""Tooling may mention {B} in text."""\n',
        "tests/test_rect.py": source("from minidetra.toy import Shape, area", "",
                                     "def test_area():", "    assert area(2, 3) == 6", "",
                                     "def test_area_zero():", "    assert area(0, 3) == 0", "",
                                     "def test_perimeter():", "    assert Shape().perimeter(2, 3) == 10"),
        "tests/test_twice.py": source("import pytest", "from minidetra.toy import double", "",
                                      '@pytest.mark.parametrize("x", [0.0, 1.5, -2.0])',
                                      "def test_double(x):", "    assert double(x) == 2 * x"),
        "data_tiny/scene.bin": "\x00\x01 data",
        "runs/old/log.txt": "a training run",
        "minidetra/__pycache__/toy.cpython-311.pyc": "",
        ".pytest_cache/v": "",
        "minidetra.egg-info/PKG-INFO": "",
    }
    for rel, text in files.items():
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_text(text)
    return root


def test_make_stubs_chosen_regions_and_keeps_the_rest(tmp_path):
    repo = make_toy_repo(tmp_path / "repo")
    manifest = make_student_version(repo, tmp_path / "student", only=["rect"], assignments=TOY_ASSIGNMENTS)
    out = tmp_path / "student"
    assert sorted(repository_files(out)) == sorted([".assignments.json", "data_tiny/scene.bin", "minidetra/__init__.py",
                                                    "minidetra/assignments/notes.py", "minidetra/toy.py",
                                                    "pytest.ini", "tests/test_rect.py", "tests/test_twice.py"])
    text = (out / "minidetra/toy.py").read_text()
    assert "SOLUTION" not in text and "w * h" not in text and "2 * (w + h)" not in text
    raised = [ast.literal_eval(n.exc.args[0]) for n in ast.walk(ast.parse(text)) if isinstance(n, ast.Raise)]
    assert raised == ["assignment rect: implement area (the area); see notebooks/01_toy.ipynb, section '2. Rectangles'",
                      "assignment rect: implement Shape.perimeter (the perimeter); the lines after it need total, "
                      "the perimeter (m); see notebooks/01_toy.ipynb, section '2. Rectangles'"]
    assert '        """Perimeter of a w x h rectangle (m)."""\n        total = 0.0\n        raise' in text
    assert "    if x:\n        return x + x\n\n    return 0.0\n" in text          # not chosen: plain code
    assert manifest["stubbed"] == ["rect"] and len(manifest["regions"]) == 3
    assert json.loads((out / ".assignments.json").read_text()) == manifest


def test_make_refuses_bad_outputs_and_registry_mismatches(tmp_path):
    repo = make_toy_repo(tmp_path / "repo")
    with pytest.raises(ValueError, match="inside the repository"):
        make_student_version(repo, repo / "build" / "student", assignments=TOY_ASSIGNMENTS)
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "keep.txt").write_text("not a student version")
    with pytest.raises(ValueError, match="not empty"):
        make_student_version(repo, tmp_path / "busy", force=True, assignments=TOY_ASSIGNMENTS)
    make_student_version(repo, tmp_path / "again", assignments=TOY_ASSIGNMENTS)
    make_student_version(repo, tmp_path / "again", force=True, assignments=TOY_ASSIGNMENTS)   # replaces it
    with pytest.raises(ValueError, match="unknown assignment"):
        make_student_version(repo, tmp_path / "x", only=["nope"], assignments=TOY_ASSIGNMENTS)
    missing = TOY_ASSIGNMENTS + (Assignment("extra", "Extra", (Part("minidetra/toy.py", "double", "x"),), (),
                                            "notebooks/01_toy.ipynb", "4.", 5),)
    with pytest.raises(MarkerError, match=r"^minidetra/toy.py:21: assignment 'extra' has no solution region in double"):
        collect_regions(repo, missing)
    unlisted = (TOY_ASSIGNMENTS[0], Assignment("twice", "Doubling", (Part("minidetra/toy.py", "area", "x"),), (),
                                                 "notebooks/01_toy.ipynb", "3.", 5))
    with pytest.raises(MarkerError, match=r"^minidetra/toy.py:23: the region 'twice' lies in double"):
        collect_regions(repo, unlisted)
    # a region that does not end in a return must have what the lines after it read named in `defines`
    def with_perimeter(**changes) -> tuple:
        rect = TOY_ASSIGNMENTS[0]
        parts = (rect.parts[0], Part("minidetra/toy.py", "Shape.perimeter", "the perimeter", **changes))
        return (Assignment(rect.name, rect.title, parts, rect.tests, rect.notebook, rect.section, rect.minutes),
                TOY_ASSIGNMENTS[1])
    with pytest.raises(MarkerError, match=r"^minidetra/toy.py:15: the region 'rect' in Shape.perimeter does not end "
                                          r"in a return and the lines after it read total: name them"):
        collect_regions(repo, with_perimeter())
    with pytest.raises(MarkerError, match=r"^minidetra/toy.py:15: .* read total: name them"):
        collect_regions(repo, with_perimeter(defines="totals (m)"))         # a word, not the variable
    stale = (Assignment("rect", "R", (TOY_ASSIGNMENTS[0].parts[1], Part("minidetra/toy.py", "area", "a",
                                                                         defines="the area")), (), "n", "s", 5),
             TOY_ASSIGNMENTS[1])
    with pytest.raises(MarkerError, match=r"^minidetra/toy.py:6: the registry Part area of 'rect' has `defines`, but "
                                          r"its region ends in a return"):
        collect_regions(repo, stale)
    with pytest.raises(MarkerError, match=r"^minidetra/toy.py:15: the registry Part Shape.perimeter of 'rect' needs "
                                          r"`public`: a public function of minidetra/toy.py .*got 'nope'"):
        collect_regions(repo, with_perimeter(defines="total", public="nope"))
    # the command line reports the same problems on one line, exit status 2
    (repo / "minidetra/toy.py").write_text(GOOD.replace(f"    {E}\n", "", 1))
    assert main(["make", "--root", str(repo), "--out", str(tmp_path / "y")]) == 2


def test_grade_scores_each_assignment_of_a_toy_student(tmp_path):
    repo = make_toy_repo(tmp_path / "repo")
    out = tmp_path / "student"
    make_student_version(repo, out, only=["rect"], assignments=TOY_ASSIGNMENTS)
    toy = out / "minidetra/toy.py"                      # the student's (half right) area, a broken module
    text = toy.read_text()
    stub = text[text.index("    raise NotImplementedError("):text.index("\n\n\nclass Shape")]
    toy.write_text(text.replace(stub, "    return w + h if w else 0.0", 1))
    (out / "minidetra/broken.py").write_text("def oops(:\n")      # not a student file: never graded
    report = grade(out, names=["rect", "twice"], assignments=TOY_ASSIGNMENTS, junit=tmp_path / "all.xml",
                   junit_dir=tmp_path / "junit", reference=repo)
    assert report["from_submission"] == ["minidetra/toy.py"] and report["import_errors"] == []
    rect, twice = report["assignments"]
    assert (rect["passed"], rect["total"], twice["passed"], twice["total"]) == (1, 3, 3, 4)
    assert (report["passed"], report["total"]) == (4, 7)
    outcomes = {t["nodeid"]: t["outcome"] for t in rect["tests"] + twice["tests"]}
    assert outcomes == {
        "tests/test_rect.py::test_area": "failed", "tests/test_rect.py::test_area_zero": "passed",
        "tests/test_rect.py::test_perimeter": "failed", "tests/test_twice.py::test_double[0.0]": "passed",
        "tests/test_twice.py::test_double[1.5]": "passed", "tests/test_twice.py::test_double[-2.0]": "passed",
        "tests/test_twice.py::test_gone": "missing"}
    failure = rect["first_failure"]
    assert failure["test"] == "tests/test_rect.py::test_area" and failure["where"] == "tests/test_rect.py:4"
    assert failure["message"].startswith("assert 5 == 6")
    perimeter = next(t for t in rect["tests"] if t["nodeid"].endswith("test_perimeter"))
    assert perimeter["message"].startswith("NotImplementedError: assignment rect: implement Shape.perimeter")
    assert re.fullmatch(r"minidetra/toy.py:\d+", perimeter["where"])
    assert twice["first_failure"]["message"] == "no such test"
    table = format_table(report)
    assert re.search(r"rect\s+1 / 3\s+tests/test_rect.py:4: assert 5 == 6", table)
    suites = ET.parse(tmp_path / "all.xml").getroot().findall("testsuite")
    assert [(s.get("name"), s.get("tests"), s.get("failures"), s.get("errors")) for s in suites] == [
        ("rect", "3", "2", "0"), ("twice", "4", "0", "1")]
    assert ET.parse(tmp_path / "junit" / "twice.xml").getroot().get("tests") == "4"
    assert json.loads(json.dumps(report)) == report                           # the JSON report is plain data


def test_grade_takes_the_package_from_the_reference_and_refuses_a_reference_without_it(tmp_path):
    """The package's __init__.py is not a student file: a submission without it is graded as usual. Without it in
    the reference, `minidetra` would be a namespace package that an editable install of another work tree could
    extend, so grading refuses, with a one-line error."""
    repo, out = make_toy_repo(tmp_path / "repo"), tmp_path / "student"
    make_student_version(repo, out, assignments=TOY_ASSIGNMENTS)
    (out / "minidetra/__init__.py").unlink()
    report = grade(out, assignments=TOY_ASSIGNMENTS, reference=repo)
    assert (report["passed"], report["total"], report["from_submission"]) == (0, 7, ["minidetra/toy.py"])
    (repo / "minidetra/__init__.py").unlink()
    with pytest.raises(GradeError, match=r"^\S+repo: not a reference repository \(it has no minidetra/__init__.py\)"):
        grade(out, assignments=TOY_ASSIGNMENTS, reference=repo)


# ------------------------------------------------------------------------------------------------ toy notebooks
def nb_cell(cell_id: str, kind: str, text: str, tags: tuple = (), assignment: str | None = None) -> dict:
    metadata = {"execution": {"iopub.status.idle": "2026-01-01T00:00:00Z"}} if kind == "code" else {}
    if tags:
        metadata["tags"] = list(tags)
    if assignment:
        metadata["assignment"] = assignment
    cell = {"cell_type": kind, "id": cell_id, "metadata": metadata, "source": text.splitlines(keepends=True)}
    if kind == "code":
        cell.update(execution_count=1, outputs=[{"name": "stdout", "output_type": "stream", "text": ["6.0\n"]}])
    return cell


def notebook(*cells: dict, indent: int = 1) -> str:
    content = {"cells": list(cells), "metadata": {"kernelspec": {"name": "python3", "display_name": "Python 3",
                                                                  "language": "python"}},
               "nbformat": 4, "nbformat_minor": 5}
    return json.dumps(content, indent=indent, sort_keys=True, ensure_ascii=False) + "\n"


TOY_CELLS = (
    nb_cell("a0", "markdown", "## 2. Rectangles\n\nThe area of a w x h rectangle."),
    nb_cell("a1", "code", "side = 2.0"),
    nb_cell("a2", "code", "import math\nfrom math import isclose as close\n%matplotlib inline\n\n\n"
                          "def area_inline(w, h):\n    return w * h\n\n\nunit = area_inline(1.0, 1.0)\n"
                          "print(area_inline(side, 3))", ("solution",), "rect"),
    nb_cell("a3", "code", "print(area_inline(side, 3), unit, close(math.pi, 3.14159, rel_tol=1e-5))"),
    nb_cell("a4", "markdown", "In one line: `return w * h`.", ("solution",), "rect"),
    nb_cell("a5", "code", "def double_inline(x):\n    return x + x", ("solution", "keep-me"), "twice"),
    nb_cell("a6", "code", "print(double_inline(side))"),
)


def make_toy_notebooks(repo: Path) -> dict[str, bytes]:
    """Three notebooks: one with solution cells of both toy assignments, one without (indented unlike Jupyter,
    its metadata mentions "solution"), and one to run under nbval. Returns every file of the repo, as bytes."""
    files = {
        "notebooks/01_toy.ipynb": notebook(*TOY_CELLS),
        "notebooks/02_plain.ipynb": notebook(nb_cell("b0", "code", "x = 1"), indent=2).replace(
            '"metadata": {', '"metadata": {"note": "solution",', 1),
        "notebooks/03_run.ipynb": notebook(
            nb_cell("c0", "markdown", "## 2. Rectangles"),
            nb_cell("c1", "code", "import math\n\n\ndef area_inline(w, h):\n    return w * h\n\n\n"
                                  "print(area_inline(2, 3))", ("solution",), "rect"),
            nb_cell("c2", "code", "assert math.isclose(math.sqrt(4.0), 2.0)\nprint('the cells below still run')")),
    }
    for rel, text in files.items():
        (repo / rel).parent.mkdir(parents=True, exist_ok=True)
        (repo / rel).write_text(text, encoding="utf-8")
    return {rel: (repo / rel).read_bytes() for rel in repository_files(repo)}


def test_make_replaces_the_solution_cells_of_the_chosen_assignments_by_stubs(tmp_path):
    repo = make_toy_repo(tmp_path / "repo")
    before = make_toy_notebooks(repo)
    out = tmp_path / "student"
    manifest = make_student_version(repo, out, only=["rect"], assignments=TOY_ASSIGNMENTS)
    assert {rel: (repo / rel).read_bytes() for rel in repository_files(repo)} == before     # the reference: untouched
    assert manifest["notebook_cells"] == [
        {"notebook": "notebooks/01_toy.ipynb", "cell": 2, "assignment": "rect", "stubbed": True},
        {"notebook": "notebooks/01_toy.ipynb", "cell": 4, "assignment": "rect", "stubbed": True},
        {"notebook": "notebooks/01_toy.ipynb", "cell": 5, "assignment": "twice", "stubbed": False},
        {"notebook": "notebooks/03_run.ipynb", "cell": 1, "assignment": "rect", "stubbed": True}]
    assert (out / "notebooks/02_plain.ipynb").read_bytes() == before["notebooks/02_plain.ipynb"]   # untagged
    text = (out / "notebooks/01_toy.ipynb").read_text(encoding="utf-8")
    assert "w * h" not in text and "area_inline(w" not in text
    cells = json.loads(text)["cells"]
    for index in (0, 1, 3, 5, 6):                  # other cells, and the cells of an assignment not handed out
        assert cells[index] == TOY_CELLS[index], index
    stub = cells[2]
    assert {k: v for k, v in stub.items() if k != "source"} == {
        "cell_type": "code", "id": "a2", "execution_count": None, "outputs": [],
        "metadata": {"tags": ["raises-exception"], "assignment": "rect"}}
    code_text = "".join(stub["source"])
    assert code_text.splitlines()[:4] == [
        "# Assignment rect: the student version leaves out the inline solution that stood here.",
        "# Write it in the library:", "#   minidetra/toy.py: area (the area)",
        "#   minidetra/toy.py: Shape.perimeter (the perimeter)"]
    for needed in ("section '2. Rectangles' above", "grade --only rect", "#   from minidetra.toy import area, Shape",
                   "# The cells below read `area_inline`, `unit`\n# from the removed cell: define them here"):
        assert needed in code_text, needed
    namespace: dict = {}
    with pytest.raises(NotImplementedError, match=r"^assignment rect: the inline solution of this cell is yours to "
                                                  r"write; implement area and Shape.perimeter in the library$"):
        exec(compile(code_text, "stub", "exec"), namespace)
    assert namespace["math"].pi and namespace["close"](1.0, 1.0)          # its imports stay for the cells below
    assert cells[4] == {"cell_type": "markdown", "id": "a4", "metadata": {"assignment": "rect"}, "source": [
        "*Removed in the student version: this cell showed the solution of assignment `rect` (`area`, "
        "`Shape.perimeter`).*"]}
    # handing out the other assignment stubs its cell and keeps rect's
    other = tmp_path / "other"
    make_student_version(repo, other, only=["twice"], assignments=TOY_ASSIGNMENTS)
    cells = json.loads((other / "notebooks/01_toy.ipynb").read_text(encoding="utf-8"))["cells"]
    assert [i for i, c in enumerate(cells) if c != TOY_CELLS[i]] == [5]
    assert cells[5]["metadata"] == {"tags": ["keep-me", "raises-exception"], "assignment": "twice"}
    assert "# The cells below read `double_inline`\n" in "".join(cells[5]["source"])
    assert (other / "notebooks/03_run.ipynb").read_bytes() == before["notebooks/03_run.ipynb"]


def test_the_instructor_copy_keeps_every_notebook_cell(tmp_path):
    """The audit's copy (mode "trace": the reference code, for the instructor) and a student version of no
    tagged assignment hold the notebooks byte for byte."""
    repo = make_toy_repo(tmp_path / "repo")
    before = make_toy_notebooks(repo)
    manifest = make_student_version(repo, tmp_path / "trace", mode="trace", assignments=TOY_ASSIGNMENTS)
    assert not any(c["stubbed"] for c in manifest["notebook_cells"]) and len(manifest["notebook_cells"]) == 4
    for rel in ("notebooks/01_toy.ipynb", "notebooks/02_plain.ipynb", "notebooks/03_run.ipynb"):
        assert (tmp_path / "trace" / rel).read_bytes() == before[rel], rel


@pytest.mark.parametrize("metadata, problem", [
    ({"tags": ["solution"]}, """cell 1: tagged 'solution' but its metadata names no assignment (add "assignment": \
"<name>")"""),
    ({"tags": ["solution"], "assignment": "nope"},
     "cell 1: unknown assignment 'nope' (the registry knows: rect, twice)"),
], ids=["no-assignment", "unknown-assignment"])
def test_make_refuses_a_solution_cell_without_a_known_assignment(tmp_path, metadata, problem):
    repo = make_toy_repo(tmp_path / "repo")
    bad = nb_cell("d1", "code", "y = 2")
    bad["metadata"] = metadata
    (repo / "notebooks").mkdir()
    (repo / "notebooks/bad.ipynb").write_text(notebook(nb_cell("d0", "code", "x = 1"), bad))
    with pytest.raises(MarkerError) as err:
        make_student_version(repo, tmp_path / "student", assignments=TOY_ASSIGNMENTS)
    assert str(err.value) == f"notebooks/bad.ipynb: {problem}"
    assert not (tmp_path / "student").exists()                             # checked before anything is written


@pytest.mark.slow
def test_a_student_notebook_runs_under_nbval(tmp_path):
    """The stub raises, tagged raises-exception; the cell after it uses the import the stub kept."""
    repo = make_toy_repo(tmp_path / "repo")
    make_toy_notebooks(repo)
    out = tmp_path / "student"
    make_student_version(repo, out, only=["rect"], assignments=TOY_ASSIGNMENTS)
    env = {k: v for k, v in os.environ.items() if not k.startswith("PYTEST_")}
    run = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "--nbval-lax",
                          "--nbval-current-env", "notebooks/03_run.ipynb"], cwd=out, env=env,
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 0 and "2 passed" in run.stdout, run.stdout + run.stderr


# ------------------------------------------------------------------------------------------------ the real repo
reference_only = pytest.mark.skipif((REPO / ".assignments.json").is_file(),
                                    reason="a student version has no solution regions")
ALL = [a.name for a in ASSIGNMENTS]


def data_read_below_solution_cells(notebook: Path) -> list[str]:
    """For each solution cell of `notebook`, the names other than its functions that the cells below it read
    from it, as "cell N: names"."""
    cells = json.loads(notebook.read_text(encoding="utf-8"))["cells"]
    tagged = {i for i, c in enumerate(cells) if "solution" in c.get("metadata", {}).get("tags", [])}
    code = [(i, "".join(c["source"])) for i, c in enumerate(cells) if c["cell_type"] == "code" and i not in tagged]
    problems = []
    for i in sorted(tagged):
        removed = "".join(cells[i]["source"])
        data = [n for n in later_reads(removed, [s for j, s in code if j > i]) if n not in defined_functions(removed)]
        if data:
            problems.append(f"cell {i}: {', '.join(data)}")
    return problems


@reference_only
@pytest.mark.parametrize("notebook", sorted(p.name for p in (REPO / "notebooks").glob("*.ipynb")))
def test_the_cells_below_a_solution_cell_read_only_its_functions(notebook):
    """A solution cell holds the learner's inline solution and its check. The demo data and minidetra's
    results that later cells use are made in a cell before it, so that a student version runs past the stub
    (the stub names only the inline functions the cells below call, for the student to write)."""
    assert data_read_below_solution_cells(REPO / "notebooks" / notebook) == []


@pytest.fixture(scope="module")
def student(tmp_path_factory):
    out = tmp_path_factory.mktemp("assignments") / "student"
    return out, make_student_version(REPO, out)


@reference_only
def test_registry_points_at_existing_notebook_sections_and_tests():
    for a in ASSIGNMENTS:
        cells = json.loads((REPO / a.notebook).read_text())["cells"]
        headings = {line.lstrip("#").strip() for c in cells if c["cell_type"] == "markdown"
                    for line in "".join(c["source"]).splitlines() if line.startswith("#")}
        assert a.section in headings, (a.name, a.notebook)
        assert all(p.section in headings for p in a.parts if p.section), (a.name, a.notebook)
        assert all((REPO / t.split("::")[0]).is_file() for t in (*a.tests, *a.marked_in)), a.name
        assert 10 <= a.minutes <= 90
    guide = (REPO / "docs/instructors.md").read_text()
    assert all(a.name in guide and a.notebook in guide for a in ASSIGNMENTS)
    # grading is keyed to markers, never to node-id strings (a renamed test is still graded); a test marked for
    # an assignment is graded only from the files its registry entry lists in `marked_in`, and each such file
    # marks some test (`grade` would report the file as missing)
    assert [a.name for a in ASSIGNMENTS if a.tests] == []
    marked_in = {a.name: set(a.marked_in) for a in ASSIGNMENTS}
    marked = set()
    for file in sorted((REPO / "tests").glob("test_*.py")):
        rel = file.relative_to(REPO).as_posix()
        for name in re.findall(r"pytest\.mark\.assignment\([\"']([^\"']*)[\"']\)", file.read_text()):
            if rel != "tests/test_grading.py":                     # its toy assignments are not the registry's
                assert rel in marked_in.get(name, ()), (rel, name)
                marked.add((name, rel))
    assert marked == {(a.name, f) for a in ASSIGNMENTS for f in a.marked_in}


def functions(text: str) -> dict:
    """Qualified name ("Class.method") -> ast node of every function in a source text."""
    found = {}

    def visit(node, prefix):
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.FunctionDef, ast.ClassDef)):
                if isinstance(child, ast.FunctionDef):
                    found[prefix + child.name] = child
                visit(child, prefix + child.name + ".")

    visit(ast.parse(text), "")
    return found


@reference_only
def test_student_version_holds_no_solution_text(student):
    out, manifest = student
    assert manifest["stubbed"] == ALL
    regions = collect_regions(REPO)
    for rel in repository_files(out):
        if rel.startswith(TOOLING) or rel == ".assignments.json":
            continue
        data = (out / rel).read_bytes()
        assert b"SOLUTION" not in data, rel
    for rel, (text, file_regions) in regions.items():
        inside = {i for r in file_regions for i in range(r.begin, r.end + 1)}
        outside = {line.strip() for i, line in enumerate(text.splitlines(), 1) if i not in inside}
        student_lines = {line.strip() for line in (out / rel).read_text().splitlines()}
        for r in file_regions:
            leaked = [c.strip() for c in r.code if len(c.strip()) > 15 and not c.strip().startswith("#")
                      and c.strip() not in outside and c.strip() in student_lines]
            assert not leaked, (r.key, leaked)
        # signatures and docstrings are kept
        ref_fns, new_fns = functions(text), functions((out / rel).read_text())
        for r in file_regions:
            assert ast.dump(new_fns[r.function].args) == ast.dump(ref_fns[r.function].args)
            assert ast.get_docstring(new_fns[r.function]) == ast.get_docstring(ref_fns[r.function])


@reference_only
def test_every_region_ends_in_a_return_or_its_stub_names_what_the_lines_after_it_need(student):
    out, _ = student
    left = {}
    for rel, (text, file_regions) in collect_regions(REPO).items():
        messages = [ast.literal_eval(n.exc.args[0]) for n in ast.walk(ast.parse((out / rel).read_text()))
                    if isinstance(n, ast.Raise) and isinstance(n.exc, ast.Call)
                    and getattr(n.exc.func, "id", "") == "NotImplementedError"]
        for r in file_regions:
            outputs = region_outputs(text, r)
            if outputs:
                left[r.function] = outputs
                stub = next(m for m in messages if f"implement {r.function} (" in m)
                assert all(re.search(rf"the lines after it need .*\b{n}\b", stub) for n in outputs), (stub, outputs)
    assert left == {"_overlaps": ["union", "iou"], "PoseUpdate.forward": ["mu"],
                    "HungarianMatcher.__call__": ["matches"]}


@pytest.fixture(scope="module")
def student_report(student):
    return grade(student[0])


@reference_only
@pytest.mark.slow
def test_student_version_imports_and_fails_each_assignment_at_its_own_stub(student, student_report):
    assert student_report["from_submission"] == sorted({p.path for a in ASSIGNMENTS for p in a.parts})
    assert student_report["import_errors"] == []
    assert [a["name"] for a in student_report["assignments"]] == ALL
    for a, spec in zip(student_report["assignments"], ASSIGNMENTS):
        assert a["total"] >= 4 and a["passed"] == 0, a["name"]
        for t in a["tests"]:                            # every test fails at this assignment's own stub
            assert t["outcome"] == "failed", t
            assert t["message"].startswith(f"NotImplementedError: assignment {a['name']}: implement "), t
            assert t["where"].split(":")[0] in {p.path for p in spec.parts}, t


@reference_only
@pytest.mark.slow
def test_audit_every_grading_test_passes_on_the_reference_and_runs_only_its_regions():
    result = audit(REPO)
    assert result["problems"] == []
    report = result["report"]
    assert report["passed"] == report["total"] >= 8 * 4
    assert sorted({n for names in result["regions"].values() for n in names}) == sorted(ALL)


@reference_only
@pytest.mark.slow
def test_restoring_one_assignment_makes_exactly_it_pass(tmp_path):
    restored = "forecasting_metrics"
    out = tmp_path / "student"
    make_student_version(REPO, out, only=[n for n in ALL if n != restored])
    assert main(["grade", str(out), "--only", *ALL, "--json", str(tmp_path / "report.json"),
                 "--junit", str(tmp_path / "report.xml")]) == 1
    report = json.loads((tmp_path / "report.json").read_text())
    scores = {a["name"]: (a["passed"], a["total"]) for a in report["assignments"]}
    assert scores[restored][0] == scores[restored][1] > 0
    assert all(passed == 0 for name, (passed, _) in scores.items() if name != restored), scores
    suites = {s.get("name"): s for s in ET.parse(tmp_path / "report.xml").getroot()}
    assert suites[restored].get("failures") == "0" and suites["rotated_iou"].get("failures") != "0"
