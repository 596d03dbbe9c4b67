"""Solution regions: find them in the source and rewrite them (stub, plain code, or traced code).

A solution region is a block of lines inside a function body, boxed by nbgrader's markers:

    def f(x):
        \"\"\"... the full specification ...\"\"\"
        ### BEGIN SOLUTION assignment_name
        ...reference code...
        ### END SOLUTION

The BEGIN marker names the assignment (a name from `registry.py`); the END marker may repeat the name. The
marker's indentation is the region's indentation: every code line of the region must be indented at least
that much, and the stub that replaces the region is written at it.

`parse_source` checks one file and returns its regions; every problem is a `MarkerError` whose message is one
line that starts with `file:line:`. `rewrite_source` produces a file's student text:

* a chosen region becomes `raise NotImplementedError("assignment <name>: implement ...; see <notebook>,
  section '...'")`;
* a region that is not chosen keeps its reference code;
* every marker line disappears, so the student version holds no "SOLUTION" text.

A third mode, "trace", keeps the reference code and puts a call that records "this region ran" in place of the
BEGIN marker; `python -m minidetra.assignments audit` uses it to check that every grading test runs the regions
of its own assignment and of no other.
"""
from __future__ import annotations

import ast
import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable

BEGIN, END = "### BEGIN SOLUTION", "### END SOLUTION"
_MARKER = re.compile(r"^(?P<indent>[ \t]*)### (?P<kind>BEGIN|END) SOLUTION(?P<rest>.*)$")
_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
TRACE_MODULE = "_minidetra_trace"   # the module the traced code calls; the grading driver provides it


class MarkerError(ValueError):
    """A malformed solution region or a mismatch with the registry; str(error) is `file:line: problem`."""

    def __init__(self, path: str | Path, line: int, problem: str) -> None:
        self.path, self.line, self.problem = str(path), line, problem
        super().__init__(f"{path}:{line}: {problem}")


@dataclass(frozen=True)
class Region:
    """One solution region of one file.

    path: the file, relative to the repository root (posix). name: the assignment. function: the qualified
    name of the enclosing function (e.g. "ObjectSelfAttention.key_valid"). begin, end: 1-based line numbers
    of the two markers. indent: the BEGIN marker's indentation. code: the reference lines between the markers.
    """

    path: str
    name: str
    function: str
    begin: int
    end: int
    indent: str
    code: tuple[str, ...]

    @property
    def key(self) -> str:
        """The region's id, `path:begin` (the line of its BEGIN marker in the reference source)."""
        return f"{self.path}:{self.begin}"


def _functions(tree: ast.AST) -> list[tuple[str, int, int]]:
    """(qualified name, first line, last line) of every function, outermost first."""
    out: list[tuple[str, int, int]] = []

    def visit(node: ast.AST, prefix: str) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                qual = f"{prefix}{child.name}"
                if not isinstance(child, ast.ClassDef):
                    out.append((qual, child.lineno, child.end_lineno or child.lineno))
                visit(child, qual + ".")
            else:
                visit(child, prefix)

    visit(tree, "")
    return out


def parse_source(text: str, path: str, known: Iterable[str] | None = None) -> list[Region]:
    """The solution regions of one Python file, checked.

    Args:
        text: the file's source. path: its path for messages (relative to the repository root).
        known: the assignment names a region may use (None: any valid identifier).
    Raises:
        MarkerError (`path:line: ...`) for a BEGIN without END, an END without BEGIN, a BEGIN inside another
        region, an unknown or missing assignment name, an END naming another assignment, a malformed marker,
        an empty region, a region outside a function body, code indented less than its BEGIN marker or a first
        statement indented otherwise.
    """
    known = None if known is None else set(known)
    lines = text.splitlines()
    regions: list[Region] = []
    open_at: tuple[int, str, str] | None = None                      # (line, name, indent) of an open BEGIN
    for number, line in enumerate(lines, start=1):
        match = _MARKER.match(line)
        if match is None:
            stripped = line.strip()
            if stripped.startswith("#") and ("BEGIN SOLUTION" in stripped or "END SOLUTION" in stripped):
                raise MarkerError(path, number, f"malformed marker {stripped!r}: write '{BEGIN} <name>' or "
                                                f"'{END}' on a line of its own")
            continue
        kind, rest = match["kind"], match["rest"].strip()
        if rest and not _NAME.match(rest):
            raise MarkerError(path, number, f"malformed marker {line.strip()!r}: expected one assignment name "
                                            f"after {kind} SOLUTION")
        if kind == "BEGIN":
            if open_at is not None:
                raise MarkerError(path, number, f"BEGIN SOLUTION inside the region '{open_at[1]}' opened at line "
                                                f"{open_at[0]} (regions cannot nest)")
            if not rest:
                raise MarkerError(path, number, "BEGIN SOLUTION needs an assignment name")
            if known is not None and rest not in known:
                raise MarkerError(path, number, f"unknown assignment '{rest}' (the registry knows: "
                                                f"{', '.join(sorted(known))})")
            open_at = (number, rest, match["indent"])
            continue
        if open_at is None:
            raise MarkerError(path, number, "END SOLUTION without a BEGIN SOLUTION")
        begin, name, indent = open_at
        if rest and rest != name:
            raise MarkerError(path, number, f"END SOLUTION '{rest}' closes the region '{name}' opened at line {begin}")
        code = tuple(lines[begin:number - 1])
        if not any(c.strip() and not c.strip().startswith("#") for c in code):
            raise MarkerError(path, begin, f"the region '{name}' holds no code")
        for offset, c in enumerate(code, start=begin + 1):
            if c.strip() and not c.startswith(indent):
                raise MarkerError(path, offset, f"this line of the region '{name}' is indented less than its "
                                                f"BEGIN SOLUTION marker (line {begin})")
        first = next(i for i, c in enumerate(code) if c.strip() and not c.strip().startswith("#"))
        if len(code[first]) - len(code[first].lstrip()) != len(indent):
            raise MarkerError(path, begin + 1 + first, f"the first statement of the region '{name}' is not indented "
                                                       f"like its BEGIN SOLUTION marker (line {begin})")
        regions.append(Region(path, name, "", begin, number, indent, code))
        open_at = None
    if open_at is not None:
        raise MarkerError(path, open_at[0], f"BEGIN SOLUTION '{open_at[1]}' has no END SOLUTION")
    if not regions:
        return regions
    try:
        functions = _functions(ast.parse(text, filename=path))
    except SyntaxError as err:
        raise MarkerError(path, err.lineno or 1, f"the file does not parse: {err.msg}") from None
    located = []
    for region in regions:
        inside = [(q, a, b) for q, a, b in functions if a < region.begin <= b]
        if not inside:
            raise MarkerError(path, region.begin, f"the region '{region.name}' is not inside a function body")
        qual = max(inside, key=lambda f: f[1])[0]                     # the innermost function
        located.append(Region(region.path, region.name, qual, region.begin, region.end, region.indent,
                              region.code))
    return located


_MUTATORS = {"append", "extend", "insert", "update", "add", "setdefault", "pop", "clear", "remove", "discard"}


def _ends_in_return(statement: ast.stmt) -> bool:
    """Whether control never falls through `statement`: a return or raise (also at the end of a with block or
    of both branches of an if)."""
    if isinstance(statement, (ast.Return, ast.Raise)):
        return True
    if isinstance(statement, (ast.With, ast.AsyncWith)):
        return _ends_in_return(statement.body[-1])
    if isinstance(statement, ast.If):
        return bool(statement.orelse) and _ends_in_return(statement.body[-1]) \
            and _ends_in_return(statement.orelse[-1])
    return False


def _function_node(tree: ast.AST, qualified: str) -> ast.AST | None:
    nodes = [tree]
    for name in qualified.split("."):
        nodes = [n for parent in nodes for n in ast.iter_child_nodes(parent)
                 if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)) and n.name == name]
        if not nodes:
            return None
    return nodes[0]


def region_outputs(text: str, region: Region) -> list[str]:
    """The variables a region must leave for the lines after it; [] when it ends in a return or raise.

    A variable counts when the region binds it (an assignment, a `for` or `with ... as` target) or changes it in
    place (`x.append(...)`, `x.mul_(...)`, `x[i] = ...`, `x.attr = ...`) and its function reads it after the
    region, or, for a region inside a loop, anywhere else in that loop (the next iteration). In the order the
    region first mentions them.
    """
    function = _function_node(ast.parse(text), region.function)
    if function is None:
        return []
    inside = lambda line: region.begin < line < region.end                        # noqa: E731
    lines = lambda node: (getattr(node, "lineno", 0), getattr(node, "end_lineno", 0))   # noqa: E731
    top = [s for s in ast.walk(function) if isinstance(s, ast.stmt) and inside(s.lineno)
           and s.col_offset == len(region.indent)]
    if top and _ends_in_return(max(top, key=lambda s: s.lineno)):
        return []
    loops = [n for n in ast.walk(function) if isinstance(n, (ast.For, ast.AsyncFor, ast.While))
             and n.lineno < region.begin < n.end_lineno]
    written: dict[str, int] = {}
    read_after: set[str] = set()
    for node in ast.walk(function):
        line, _ = lines(node)
        if inside(line):
            target = None
            if isinstance(node, ast.Name) and isinstance(node.ctx, ast.Store):
                target = node
            elif isinstance(node, (ast.Subscript, ast.Attribute)) and isinstance(node.ctx, ast.Store):
                target = node.value
            elif isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) \
                    and (node.func.attr in _MUTATORS or node.func.attr.endswith("_")
                         and not node.func.attr.startswith("_")):
                target = node.func.value
            while isinstance(target, (ast.Subscript, ast.Attribute)):
                target = target.value
            if isinstance(target, ast.Name):
                written[target.id] = min(written.get(target.id, line), line)
        elif isinstance(node, ast.Name) and isinstance(node.ctx, ast.Load) \
                and (line > region.end or any(loop.lineno <= line <= loop.end_lineno for loop in loops)):
            read_after.add(node.id)
    return sorted((n for n in written if n in read_after), key=lambda n: (written[n], n))


StubFor = Callable[[Region], str]


def _stub(indent: str, message: str, newline: str) -> str:
    """`raise NotImplementedError(message)` at `indent`; the message is split over lines after "; " and after
    the notebook's name."""
    pieces = re.split(r"(?<=; )|(?<=ipynb, )", message)
    body = newline.join(f"{indent}    {json.dumps(p)}" for p in pieces)       # a double-quoted literal
    return f"{indent}raise NotImplementedError({newline}{body}){newline}"


def rewrite_source(text: str, regions: list[Region], chosen: set[str], stub_for: StubFor,
                   mode: str = "student") -> str:
    """The text of a file with its markers removed and its chosen regions rewritten.

    Args:
        text: the reference source; regions: `parse_source(text, ...)`.
        chosen: assignment names whose regions become stubs (mode "student").
        stub_for: region -> the exception message of its stub.
        mode: "student" (chosen regions -> stubs, other regions -> plain code) or "trace" (every region keeps
            its code, preceded by `__import__("_minidetra_trace").hit(name, key)`).
    """
    if mode not in ("student", "trace"):
        raise ValueError(f"mode must be 'student' or 'trace', got {mode!r}")
    lines = text.splitlines(keepends=True)
    newline = "\r\n" if "\r\n" in text else "\n"
    out: list[str] = []
    by_begin = {r.begin: r for r in regions}
    number = 1
    while number <= len(lines):
        region = by_begin.get(number)
        if region is None:
            out.append(lines[number - 1])
            number += 1
            continue
        if mode == "trace":
            out.append(f"{region.indent}__import__({TRACE_MODULE!r}).hit({region.name!r}, {region.key!r})"
                       f"{newline}")
            out.extend(lines[region.begin:region.end - 1])
        elif region.name in chosen:
            out.append(_stub(region.indent, stub_for(region), newline))
        else:
            out.extend(lines[region.begin:region.end - 1])
        number = region.end + 1
    return "".join(out)
