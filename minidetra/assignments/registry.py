"""The classroom assignments: what a student implements, where, which tests grade it, and what to read first.

Each `Assignment` lists the functions that hold its solution regions (`parts`), the tests that grade it (test
files whose tests carry `@pytest.mark.assignment("<name>")`; pytest node ids only for a test that cannot be
marked), the notebook section that explains the idea, and the expected effort.
`python -m minidetra.assignments make` checks this list against the markers in the source (every part has a
region, every region is listed, a region that does not end in a return has its outputs named in `defines`), and
`python -m minidetra.assignments audit` checks that every grading test runs its own assignment's regions and
no other assignment's, so that a student's score on one assignment never depends on another.

Grading tests exercise one component in isolation. Where a component calls another assignment's component
(the matcher and the forecasting loss call the rotated IoU), `tests/test_assignment_components.py` replaces
that dependency with an independent oracle (shapely polygons), so the test fails or passes on the student's
own code only.
"""
from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Part:
    """One function that holds a solution region.

    path: the file, relative to the repository root. function: its qualified name (e.g. "Class.method").
    what: what the student writes there, in a few words (it goes into the stub's message).
    section: the notebook section for this part, when it is not the assignment's section.
    defines: for a region that does not end in a return, what it must leave for the lines after it, with
        shapes; it goes into the stub's message, and `make` checks that it names every such variable.
    public: the public function that reaches this part when `function` is private (e.g. `rotated_iou` for
        `_overlaps`): what the notebooks call, and what a student-version notebook says to import.
    """

    path: str
    function: str
    what: str
    section: str | None = None
    defines: str | None = None
    public: str | None = None


@dataclass(frozen=True)
class Assignment:
    """One assignment.

    name: identifier used by the markers and on the command line. title: one line for tables.
    parts: the functions with its solution regions. tests: pytest node ids that also grade it, relative to the
    repository root ("file", "file::test" or "file::test[param]"), for tests that cannot carry a marker (a
    renamed one counts as missing). notebook, section: where the idea is explained (the stub points there; a
    part may name another section of the same notebook). minutes: expected effort for a student who has read
    the notebook. marked_in: test files whose tests marked `@pytest.mark.assignment("<name>")` grade it (a
    marked test that is renamed is still graded).
    """

    name: str
    title: str
    parts: tuple[Part, ...]
    tests: tuple[str, ...]
    notebook: str
    section: str
    minutes: int
    marked_in: tuple[str, ...] = ()


_GEOMETRY = "tests/test_geometry.py"
_COMPONENTS = "tests/test_assignment_components.py"
_METRICS = "tests/test_metrics.py"
_ATTENTION = "tests/test_attention.py"
_POSE = "tests/test_pose_update.py"
_LIDAR = "tests/test_lidar_encoder.py"
_LOSSES = "tests/test_losses.py"

ASSIGNMENTS: tuple[Assignment, ...] = (
    Assignment(
        name="deformable_sampling",
        title="Multi-scale deformable sampling (the core of deformable attention)",
        parts=(Part("minidetra/lidar/deformable.py", "ms_deform_sample",
                    "weighted bilinear samples of every level"),),
        tests=(),
        notebook="notebooks/01_lidar_encoder.ipynb",
        section="3. Multi-scale deformable attention (Zhu et al. 2020)",
        minutes=60,
        marked_in=(_LIDAR, _COMPONENTS),
    ),
    Assignment(
        name="factorized_attention",
        title="Factorized self-attention over time, modes and objects",
        parts=(Part("minidetra/model/attention.py", "FactorizedSelfAttention.forward",
                    "attention along one axis of the query volume"),
               Part("minidetra/model/attention.py", "ObjectSelfAttention.key_valid",
                    "the mask of padded objects")),
        tests=(),
        notebook="notebooks/05_factorized_self_attention.ipynb",
        section="1. Each attention, built inline",
        minutes=40,
        marked_in=(_ATTENTION,),
    ),
    Assignment(
        name="knn_map_attention",
        title="k-nearest map attention: neighbour selection and gathering",
        parts=(Part("minidetra/model/map_attention.py", "knn_indices", "the k nearest valid map tokens"),
               Part("minidetra/model/map_attention.py", "gather_tokens", "gathering tokens at neighbour indices")),
        tests=(),
        notebook="notebooks/06_local_cross_attention.ipynb",
        section="2. k-nearest map attention",
        minutes=40,
        marked_in=(_ATTENTION,),
    ),
    Assignment(
        name="pose_update",
        title="Pose update: waypoint decoding and headings from finite differences",
        parts=(Part("minidetra/model/pose_update.py", "headings_from_waypoints",
                    "headings from finite differences, kept when stationary"),
               Part("minidetra/model/pose_update.py", "PoseUpdate.forward",
                    "step 3, the waypoints from residuals in the t = 0 frame",
                    section="3. The whole pose update, inline",
                    defines="mu (B, N, F, Tf, 2): the new waypoints in the ego frame (metres)")),
        tests=(),
        notebook="notebooks/07_pose_update_and_refinement.ipynb",
        section="1. Headings from finite differences",
        minutes=60,
        marked_in=(_POSE,),
    ),
    Assignment(
        name="rotated_iou",
        title="Rotated BEV IoU by polygon clipping",
        parts=(Part("minidetra/geometry.py", "_clip_half_plane", "one Sutherland-Hodgman clipping step",
                    public="rotated_iou"),
               Part("minidetra/geometry.py", "_overlaps", "the intersection polygon, its area and the IoU",
                    defines="iou (P,) and union (P,): the IoU and the union area (m^2) of each pair",
                    public="rotated_iou")),
        tests=(),
        notebook="notebooks/08_learning.ipynb",
        section="1. Rotated IoU by polygon clipping",
        minutes=60,
        marked_in=(_GEOMETRY,),
    ),
    Assignment(
        name="hungarian_matching",
        title="Hungarian matching: the cost matrix and the assignment",
        parts=(Part("minidetra/losses/matcher.py", "HungarianMatcher.cost_matrix",
                    "the matching cost of every (prediction, object) pair"),
               Part("minidetra/losses/matcher.py", "HungarianMatcher.__call__",
                    "the minimum-cost assignment of one scene",
                    defines="matches with this scene's (pred_idx, gt_idx) appended (padded indices)")),
        tests=(),
        notebook="notebooks/08_learning.ipynb",
        section="5. Hungarian matching",
        minutes=40,
        marked_in=(_COMPONENTS,),
    ),
    Assignment(
        name="wta_loss",
        title="Winner-takes-all forecasting loss",
        parts=(Part("minidetra/losses/forecasting.py", "winner_modes", "the choice of the winner mode"),
               Part("minidetra/losses/forecasting.py", "forecasting_loss",
                    "the Laplacian NLL of the winner and the mode cross-entropy")),
        tests=(),
        notebook="notebooks/08_learning.ipynb",
        section="7. The forecasting loss: Laplacian likelihood, winner takes all",
        minutes=45,
        marked_in=(_LOSSES, _COMPONENTS),
    ),
    Assignment(
        name="forecasting_metrics",
        title="Forecasting metrics: minADE, minFDE, miss rate, brier-minFDE",
        parts=(Part("minidetra/metrics/forecasting.py", "displacement_errors", "ADE and FDE over valid steps"),
               Part("minidetra/metrics/forecasting.py", "per_object_errors",
                    "the K = 1 and K = 6 metrics of each object")),
        tests=(),
        notebook="notebooks/09_metrics.ipynb",
        section="2. Forecasting metrics (Argoverse 2 Motion definitions)",
        minutes=45,
        marked_in=(_METRICS, _COMPONENTS),
    ),
)


def get_assignments(names: list[str] | None = None,
                    assignments: tuple[Assignment, ...] = ASSIGNMENTS) -> list[Assignment]:
    """The assignments called `names` (all when None), in registry order; unknown names raise ValueError."""
    if names is None:
        return list(assignments)
    known = {a.name: a for a in assignments}
    unknown = [n for n in names if n not in known]
    if unknown:
        raise ValueError(f"unknown assignment(s) {', '.join(unknown)}; known: {', '.join(known)}")
    return [a for a in assignments if a.name in set(names)]


def stub_message(assignment: Assignment, function: str) -> str:
    """The message of the NotImplementedError that replaces a region of `assignment` in `function`: what to
    write, what the lines after the region need (`Part.defines`), and the notebook section to read."""
    part = next((p for p in assignment.parts if p.function == function), None)
    what = part.what if part is not None else assignment.title
    needs = f"the lines after it need {part.defines}; " if part is not None and part.defines else ""
    section = part.section if part is not None and part.section else assignment.section
    return (f"assignment {assignment.name}: implement {function} ({what}); {needs}see {assignment.notebook}, "
            f"section '{section}'")


def library_imports(assignment: Assignment) -> list[str]:
    """The import lines that give a notebook the library's version of what `assignment`'s students write:
    `from <module> import <name>` per module, with each part's public name (its class for a method)."""
    modules: dict[str, list[str]] = {}
    for part in assignment.parts:
        module = part.path.removesuffix(".py").replace("/", ".").removesuffix(".__init__")
        name = part.public or part.function.split(".")[0]
        if name not in modules.setdefault(module, []):
            modules[module].append(name)
    return [f"from {module} import {', '.join(names)}" for module, names in modules.items()]
