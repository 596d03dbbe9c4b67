"""Solution cells: the notebook cells that build an assignment's code inline, and their student-version stubs.

The notebooks build each graded piece inline before comparing it with minidetra's version, so a student who
reads them sees one way to write the solution. A cell that does so carries, in its metadata, the tag
"solution" and the assignment's name:

    "metadata": {"tags": ["solution"], "assignment": "rotated_iou"}

In a student version made for that assignment, `make` replaces every such cell by a stub cell, outputs
cleared: comments naming the assignment, the library functions to write and the import that gives the cells
below minidetra's version, then `raise NotImplementedError(...)`; the cell is tagged "raises-exception" so that
the notebook still runs under nbval. The removed cell's top-level imports stay in the stub (the cells below
may use them), and the stub names the variables of the removed cell that the cells below read. A markdown
cell tagged "solution" becomes a one-line note. Cells of assignments that are not handed out, and notebooks
without solution cells, are copied unchanged.

`solution_cells` checks one notebook (a "solution" tag without a known assignment name is a `NotebookError`,
`path: cell N: problem`, N the cell's position from 0, markdown cells counted); `student_notebook` rewrites it.
"""
from __future__ import annotations

import ast
import json
from dataclasses import dataclass

from minidetra.assignments.markers import MarkerError
from minidetra.assignments.registry import Assignment, library_imports

SOLUTION_TAG = "solution"
RAISES_TAG = "raises-exception"          # nbval: this cell may raise


class NotebookError(MarkerError):
    """A malformed solution cell; str(error) is `path: cell N: problem`."""

    def __init__(self, path: str, cell: int, problem: str) -> None:
        self.path, self.line, self.problem = str(path), cell, problem
        ValueError.__init__(self, f"{path}: cell {cell}: {problem}")


@dataclass(frozen=True)
class SolutionCell:
    """One solution cell. path: the notebook (posix, relative to the repository root). index: the cell's
    position, from 0. name: its assignment."""

    path: str
    index: int
    name: str


def _load(text: str, path: str) -> dict:
    try:
        notebook = json.loads(text)
    except (ValueError, RecursionError) as err:
        raise NotebookError(path, 0, f"not a notebook ({type(err).__name__}: {' '.join(str(err).split())[:80]})") \
            from None
    if not isinstance(notebook, dict) or not isinstance(notebook.get("cells"), list):
        raise NotebookError(path, 0, "not a notebook (no list of cells)")
    return notebook


def solution_cells(text: str, path: str, known: set[str]) -> list[SolutionCell]:
    """The solution cells of one notebook's text, checked: each names a known assignment."""
    if f'"{SOLUTION_TAG}"' not in text:                      # cheap: most notebooks hold none
        return []
    found = []
    for index, cell in enumerate(_load(text, path)["cells"]):
        metadata = cell.get("metadata") if isinstance(cell, dict) else None
        tags = metadata.get("tags") if isinstance(metadata, dict) else None
        if not isinstance(tags, list) or SOLUTION_TAG not in tags:
            continue
        name = metadata.get("assignment")
        if not isinstance(name, str) or not name:
            raise NotebookError(path, index, f"tagged '{SOLUTION_TAG}' but its metadata names no assignment "
                                             f'(add "assignment": "<name>")')
        if name not in known:
            raise NotebookError(path, index, f"unknown assignment '{name}' (the registry knows: "
                                             f"{', '.join(sorted(known))})")
        found.append(SolutionCell(path, index, name))
    return found


def _code(cell: dict) -> str:
    source = cell.get("source", "")
    return "".join(source) if isinstance(source, list) else str(source)


def _python(source: str) -> str:
    """A cell's source with IPython magics and shell lines blanked."""
    return "\n".join("" if line.lstrip().startswith(("%", "!")) else line for line in source.splitlines())


def _parse(source: str) -> ast.Module | None:
    """A cell's source as Python (magics blanked); None if it does not parse."""
    try:
        return ast.parse(_python(source))
    except SyntaxError:
        return None


_SCOPES = (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef, ast.Lambda, ast.ListComp, ast.SetComp,
           ast.DictComp, ast.GeneratorExp)


def _bound(tree: ast.AST | None) -> list[str]:
    """The names a cell binds at top level (assignments, loop and with targets, defs, imports), in order."""
    found: list[str] = []

    def visit(node: ast.AST) -> None:
        for child in ast.iter_child_nodes(node):
            name = None
            if isinstance(child, ast.Name) and isinstance(child.ctx, ast.Store):
                name = child.id
            elif isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                name = child.name
            elif isinstance(child, ast.alias):
                name = child.asname or child.name.split(".")[0]
            if name is not None and name not in found:
                found.append(name)
            if not isinstance(child, _SCOPES):
                visit(child)

    if tree is not None:
        visit(tree)
    return found


class _ReadsFirst(ast.NodeVisitor):
    """The names of `pending` that a cell reads before it binds them itself, visiting in execution order
    (a value before its targets, a loop's iterable before its target); a name bound in an inner scope (an
    argument, a comprehension variable, a function's local) shadows the cell's. Binding a name at top level
    removes it from `pending`."""

    def __init__(self, pending: set[str]) -> None:
        self.pending, self.read, self.inner = pending, [], []       # inner: the stack of inner scopes' names

    def visit_Name(self, node: ast.Name) -> None:
        if isinstance(node.ctx, ast.Load):
            if node.id in self.pending and not any(node.id in scope for scope in self.inner) \
                    and node.id not in self.read:
                self.read.append(node.id)
        elif not self.inner:
            self.pending.discard(node.id)

    def visit_Assign(self, node: ast.Assign) -> None:
        self.visit(node.value)
        for target in node.targets:
            self.visit(target)

    def visit_AnnAssign(self, node: ast.AnnAssign) -> None:
        if node.value is not None:
            self.visit(node.value)
        self.visit(node.target)

    def visit_AugAssign(self, node: ast.AugAssign) -> None:
        self.visit(node.value)
        if isinstance(node.target, ast.Name):
            self.visit_Name(ast.Name(node.target.id, ast.Load()))
        self.visit(node.target)

    def visit_NamedExpr(self, node: ast.NamedExpr) -> None:
        self.visit(node.value)
        self.visit(node.target)

    def visit_For(self, node: ast.For) -> None:
        self.visit(node.iter)
        self.visit(node.target)
        for statement in node.body + node.orelse:
            self.visit(statement)

    visit_AsyncFor = visit_For

    def visit_alias(self, node: ast.alias) -> None:
        if not self.inner:
            self.pending.discard(node.asname or node.name.split(".")[0])

    def _scope(self, node: ast.AST, body: list[ast.AST]) -> None:
        """An inner scope: its arguments and every name it binds are its own."""
        names = {n.id for b in body for n in ast.walk(b) if isinstance(n, ast.Name) and isinstance(n.ctx, ast.Store)}
        arguments = getattr(node, "args", None)
        if isinstance(arguments, ast.arguments):
            names |= {a.arg for a in (*arguments.posonlyargs, *arguments.args, *arguments.kwonlyargs,
                                      arguments.vararg, arguments.kwarg) if a is not None}
        self.inner.append(names)
        for child in body:
            self.visit(child)
        self.inner.pop()

    def visit_FunctionDef(self, node: ast.FunctionDef) -> None:
        for decorator in node.decorator_list:
            self.visit(decorator)
        self._scope(node, node.body)
        if not self.inner:
            self.pending.discard(node.name)

    visit_AsyncFunctionDef = visit_FunctionDef

    def visit_ClassDef(self, node: ast.ClassDef) -> None:
        for child in (*node.decorator_list, *node.bases):
            self.visit(child)
        self._scope(node, node.body)
        if not self.inner:
            self.pending.discard(node.name)

    def visit_Lambda(self, node: ast.Lambda) -> None:
        self._scope(node, [node.body])

    def _comprehension(self, node: ast.AST, results: list[ast.AST]) -> None:
        self._scope(node, [part for g in node.generators for part in (g.iter, g.target, *g.ifs)] + results)

    def visit_ListComp(self, node: ast.ListComp) -> None:
        self._comprehension(node, [node.elt])

    visit_SetComp = visit_GeneratorExp = visit_ListComp

    def visit_DictComp(self, node: ast.DictComp) -> None:
        self._comprehension(node, [node.key, node.value])


def _wrapped(words: list[str], prefix: str, width: int = 110) -> list[str]:
    """`words` joined by ", " into comment lines of at most `width` characters, the first starting `prefix`."""
    lines, line = [], f"# {prefix}"
    for i, word in enumerate(words):
        piece = word + ("," if i < len(words) - 1 else "")
        if len(line) + 1 + len(piece) > width:
            lines.append(line)
            line = "#  "
        line += " " + piece
    return lines + [line]


def _imports(tree: ast.Module | None) -> list[ast.stmt]:
    return [] if tree is None else [n for n in tree.body if isinstance(n, (ast.Import, ast.ImportFrom))]


def later_reads(removed: str, later: list[str]) -> list[str]:
    """The names that the cells `later` (sources, in order) read from the cell `removed` before binding them
    themselves: what a student version that leaves `removed` out must define again. Its imports do not count
    (the stub keeps them)."""
    tree = _parse(removed)
    imported = _bound(ast.Module(body=_imports(tree), type_ignores=[]))
    reads, needed = _ReadsFirst({n for n in _bound(tree) if n not in imported}), []
    for source in later:
        reads.read = []
        later_tree = _parse(source)
        if later_tree is not None:
            reads.visit(later_tree)
        needed += [n for n in reads.read if n not in needed]
    return needed


def defined_functions(source: str) -> set[str]:
    """The functions and classes a cell defines at top level."""
    tree = _parse(source)
    return set() if tree is None else {n.name for n in tree.body
                                       if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef))}


def stub_source(assignment: Assignment, removed: str, later: list[str], same_notebook: bool) -> str:
    """The source of the stub that replaces a solution cell of `assignment`.

    removed: the solution cell's source; later: the sources of the code cells after it that the student
    version keeps; same_notebook: whether the notebook is the assignment's own (the stub then says "section ...
    above")."""
    tree = _parse(removed)
    kept = _imports(tree)
    needed = later_reads(removed, later)
    where = (f"section '{assignment.section}' above" if same_notebook
             else f"{assignment.notebook}, section '{assignment.section}'")
    lines = [f"# Assignment {assignment.name}: the student version leaves out the inline solution that stood here.",
             "# Write it in the library:"]
    lines += [f"#   {p.path}: {p.function} ({p.what})" for p in assignment.parts]
    lines += [f"# Read {where}; check your code with",
              f"#   python -m minidetra.assignments grade --only {assignment.name}",
              "# To continue, the cells below can use minidetra's version (it runs once yours passes):"]
    lines += [f"#   {line}" for line in library_imports(assignment)]
    if needed:
        lines += _wrapped([f"`{n}`" for n in needed], "The cells below read")
        lines += ["# from the removed cell: define them here (your own inline version) to run those cells."]
    if kept:                                                      # the cells below may rely on them
        lines += ["# The removed cell's imports:"] + [ast.get_source_segment(_python(removed), n) for n in kept]
    functions = " and ".join(p.function for p in assignment.parts)
    message = f"assignment {assignment.name}: the inline solution of this cell is yours to write; "
    lines += [f"raise NotImplementedError({json.dumps(message)}",
              f"                          {json.dumps(f'implement {functions} in the library')})"]
    return "\n".join(lines)


def _stub_cell(cell: dict, assignment: Assignment, later: list[str], same_notebook: bool) -> dict:
    metadata = {k: v for k, v in cell.get("metadata", {}).items() if k != "execution"}
    metadata["tags"] = [t for t in metadata.get("tags", []) if t not in (SOLUTION_TAG, RAISES_TAG)]
    new = {"cell_type": cell["cell_type"], "metadata": metadata}
    if "id" in cell:
        new["id"] = cell["id"]
    if cell.get("cell_type") == "code":
        metadata["tags"].append(RAISES_TAG)
        source = stub_source(assignment, _code(cell), later, same_notebook)
        new.update(execution_count=None, outputs=[])
    else:
        functions = ", ".join(f"`{p.function}`" for p in assignment.parts)
        source = (f"*Removed in the student version: this cell showed the solution of assignment "
                  f"`{assignment.name}` ({functions}).*")
    if not metadata["tags"]:
        del metadata["tags"]
    new["source"] = source.splitlines(keepends=True)
    return new


def student_notebook(text: str, path: str, chosen: set[str], assignments: dict[str, Assignment]) -> str | None:
    """The notebook `text` with the solution cells of the `chosen` assignments replaced by stubs, or None when
    it has none (the file is then copied byte for byte). Written as Jupyter writes notebooks."""
    cells = [c for c in solution_cells(text, path, set(assignments)) if c.name in chosen]
    if not cells:
        return None
    notebook = _load(text, path)
    removed = {c.index for c in cells}
    sources = [(i, _code(c)) for i, c in enumerate(notebook["cells"])
               if c.get("cell_type") == "code" and i not in removed]
    for solution in cells:
        assignment = assignments[solution.name]
        later = [s for i, s in sources if i > solution.index]
        notebook["cells"][solution.index] = _stub_cell(notebook["cells"][solution.index], assignment, later,
                                                       same_notebook=path == assignment.notebook)
    return json.dumps(notebook, indent=1, sort_keys=True, ensure_ascii=False) + "\n"
