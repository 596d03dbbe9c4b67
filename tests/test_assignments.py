"""Classroom assignments: marker parsing and its errors, the student version, grading, and isolation.

Fast checks use a small synthetic repository (a fake `minidetra` package with two assignments) made in a
temporary folder. The checks on the real repository share one student version of every assignment and three
pytest runs: the student version (every assignment fails, at its own stub), the audit (on the reference every
grading test passes and runs only its own assignment's regions) and one assignment restored (exactly it passes).
"""
import ast
import json
import re
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

from minidetra.assignments import (ASSIGNMENTS, Assignment, GradeError, MarkerError, Part, audit, collect_regions,
                                   format_table, grade, make_student_version, parse_source, repository_files)
from minidetra.assignments.__main__ import main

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


# ------------------------------------------------------------------------------------------------ a toy repo
TOY_ASSIGNMENTS = (
    Assignment("rect", "Rectangles", (Part("minidetra/toy.py", "area", "the area"),
                                      Part("minidetra/toy.py", "Shape.perimeter", "the perimeter")),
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
                      "assignment rect: implement Shape.perimeter (the perimeter); see notebooks/01_toy.ipynb, "
                      "section '2. Rectangles'"]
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


# ------------------------------------------------------------------------------------------------ the real repo
reference_only = pytest.mark.skipif((REPO / ".assignments.json").is_file(),
                                    reason="a student version has no solution regions")
ALL = [a.name for a in ASSIGNMENTS]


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
    # a test marked for an assignment is graded only from the files its registry entry lists in `marked_in`
    marked_in = {a.name: set(a.marked_in) for a in ASSIGNMENTS}
    for file in sorted((REPO / "tests").glob("test_*.py")):
        rel = file.relative_to(REPO).as_posix()
        for name in re.findall(r"@pytest\.mark\.assignment\([\"']([^\"']*)[\"']\)", file.read_text()):
            if rel != "tests/test_grading.py":                     # its toy assignments are not the registry's
                assert rel in marked_in.get(name, ()), (rel, name)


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
