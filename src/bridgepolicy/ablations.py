"""The ablations of BridgePolicy (paper Tables 3-5, Figure 3 and the appendix): which part carries its gain.

Each axis varies one part against the default on the cpu8 protocol (fast path), with the tasks and seeds the
axis needs. An axis is a suite of its own (``bridgepolicy bench --suite ablate-heads``); all of them share one
results folder, ``results/ablations``, so that a cell two axes have in common (the default BridgePolicy on
pick-place-wall, say) runs once; ``--suite ablations`` is every axis at once, the decisive ones (heads,
fusion, aligner) first. ``bridgepolicy bench-report --suite ablations`` (or any ``ablate-*``) writes
docs/ablations.md (``bridgepolicy.ablation_report``).

A variant is a column of its axis's table: a method and the config values it sets (``Cell.sweep``); the
default column has none. Keys ``episodes`` and ``n_points`` choose the demonstrations instead
(``bench.DATA_KEYS``). The NFE axis trains nothing: its cells evaluate the default cells' final policies
with fewer or more sampling steps (``Cell.eval_only``).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

from bridgepolicy.bench import ADROIT_TUNED, Cell, Suite, _cpu_protocol

# The tasks of the axes: where our BridgePolicy is furthest below the paper's (heads, fusion, aligner, cloud size;
# the goal marker on two of them); two of the paper's MetaWorld alpha tasks (alpha, lambda-gamma, L1/L2, a_T
# input); Figure 3's MetaWorld tasks (demonstrations); and Adroit's door and pen, where the paper ran the heads, the
# fusion, lambda-gamma and L1/L2.
DIAGNOSIS_TASKS = ("coffee-pull", "pick-place", "pick-place-wall")
GOAL_MARKER_TASKS = ("pick-place", "pick-place-wall")  # the diagnosis tasks whose goal marker the camera can see
ALPHA_TASKS = ("coffee-push", "pick-place-wall")
DEMO_TASKS = ("handle-pull-side", "pick-place", "stick-pull")
ADROIT_ABLATION_TASKS = ("adroit-door", "adroit-pen")


@dataclass(frozen=True)
class Variant:
    column: str  # the table's column (and the paper's, where the paper has the axis)
    label: str = ""  # the cell id's suffix; "" for the default configuration
    method: str = "BridgePolicy"
    sweep: tuple[tuple[str, Any], ...] = ()
    row: str = ""  # axes that vary a second thing (the method, in the demonstrations axis) have a row per value


@dataclass(frozen=True)
class Axis:
    name: str  # the suite is ablate-NAME
    title: str
    question: str  # what the axis asks, for the report
    tasks: tuple[str, ...]
    seeds: tuple[int, ...]
    variants: tuple[Variant, ...]
    default: str  # the default's column: differences are taken to it, within a row
    paper: str = ""  # where the paper has this axis
    eval_only: bool = False  # variants evaluate the default cells' policies instead of training
    of: str = ""  # the axis this one repeats on other tasks (its paper table is that axis's); "" for none
    changed: str = ""  # where its default moved on this evidence: the one before, and what trains on the new one

    @property
    def base(self) -> str:
        """The axis this one is or repeats: its paper table and its place in the run order."""
        return self.of or self.name

    @property
    def rows(self) -> list[str]:
        return list(dict.fromkeys(v.row for v in self.variants))

    def cells(self) -> list[Cell]:
        """Seed-major, so that a partial run holds whole comparisons of the first seeds."""
        out = []
        for seed in self.seeds:
            for task in self.tasks:
                for v in self.variants:
                    default = v.column == self.default
                    out.append(Cell(task, v.method, seed, v.sweep, v.label,
                                    eval_only=self.eval_only and not default))
        return out


def _tuned(v: Variant) -> Variant:
    """The variant on its method's settings tuned on Adroit (``bench.ADROIT_TUNED``), their values added to its
    label (the default BridgePolicy column becomes ``l2``, concatenation ``concat_l2``)."""
    values = ADROIT_TUNED.get(v.method, ())
    if not values:
        return v
    parts = (v.label, *(str(value) for _, value in values))
    return replace(v, sweep=v.sweep + values, label="_".join(p for p in parts if p))


def _on_adroit(axis: Axis, **fields: Any) -> Axis:
    """The axis on Adroit's door and pen with the same seeds and variants, each on Adroit's tuned settings
    (``_tuned``), unless ``fields`` set them: a table of its own, so that a mean over tasks never mixes the two
    benchmarks."""
    tuned = ", ".join(f"{m} `{k}={v}`" for m, values in ADROIT_TUNED.items() for k, v in values)
    fields = {"variants": tuple(_tuned(v) for v in axis.variants),
              "question": f"{axis.question} Each method on its settings tuned on Adroit: {tuned} (`ADROIT_TUNED`).",
              **fields}
    return replace(axis, name=f"{axis.name}-adroit", title=f"{axis.title}, on Adroit", tasks=ADROIT_ABLATION_TASKS,
                   of=axis.name, **fields)


def _bridge(column: str, label: str, **values: Any) -> Variant:
    return Variant(column, label, sweep=tuple((f"policy.{k}", v) for k, v in values.items()))


def _per_method(methods: tuple[str, ...], columns: list[tuple[str, str, dict[str, Any]]]) -> tuple[Variant, ...]:
    """The columns (name, label, sweep) repeated for each method, one row per method."""
    return tuple(Variant(col, label, m, tuple(values.items()), row=m)
                 for m in methods for col, label, values in columns)


_LAM_GAMMA = [(lam, gamma) for gamma in (1e7, 1e5) for lam in (30, 50, 70)]  # the paper's column order

_AXES: tuple[Axis, ...] = (
    Axis("heads", "Policy head with the same encoder, aligner and fusion",
         "Does the bridge beat diffusion and regression when all three read the same aligned observation prior?",
         DIAGNOSIS_TASKS, (0, 1, 2),
         (Variant("Regression", method="Regression+aligner"), Variant("Diffusion", method="DP3+aligner"),
          Variant("Bridge"), Variant("DP3 (no aligner)", method="DP3")),
         default="Bridge", paper="Table 5"),
    Axis("fusion", "Modality fusion in the aligner",
         "Does cross-attention between the cloud's and the state's tokens beat a linear map of their concatenation?",
         DIAGNOSIS_TASKS, (0, 1, 2),
         (Variant("Cross-Attention"), _bridge("Concatenation", "concat", **{"aligner.fusion": "concat"})),
         default="Cross-Attention", paper="Table 3"),
    Axis("aligner", "How long the aligner trains, and the CLIP temperature",
         "Is freezing the aligner after 50/3000 of training (33 of 2000 steps, inside the warmup) an artefact of "
         "translating the paper's 50 epochs to a small budget?",
         DIAGNOSIS_TASKS, (0, 1, 2),
         (Variant("frozen at 1.7% (33 steps)"), _bridge("frozen at 10%", "freeze0.1", freeze_aligner_at=0.1),
          _bridge("frozen at 30%", "freeze0.3", freeze_aligner_at=0.3),
          _bridge("never frozen", "nofreeze", freeze_aligner_at=1.0),
          _bridge("tau 0.1", "tau0.1", clip_tau=0.1)),
         default="frozen at 1.7% (33 steps)"),
    Axis("alpha", "The weight alpha of the CLIP loss",
         "How much does the alignment loss's weight matter (0 trains the aligner by L_DB alone)?",
         ALPHA_TASKS, (0, 1),
         (*(Variant("1.0") if a == 1.0 else _bridge(f"{a}", f"alpha{a:g}", alpha=a) for a in (0.0, 0.5, 1.0, 2.0, 5.0)),
          # the reference for every axis on these tasks: is BridgePolicy at some setting ahead of DP3?
          Variant("DP3 (no aligner)", method="DP3")),
         default="1.0", paper="Table 4 and the appendix's MetaWorld table"),
    Axis("lam-gamma", "The bridge's steady-state deviation lambda and terminal penalty gamma",
         "Do lambda (a standard deviation, x/255) and gamma move success?",
         ALPHA_TASKS, (0, 1),
         tuple(Variant("(50, 1e7)") if (lam, g) == (50, 1e7) else
               _bridge(f"({lam}, 1e{len(str(int(g))) - 1})", f"lam{lam}_gamma1e{len(str(int(g))) - 1}",
                       lam=lam / 255, gamma=g) for lam, g in _LAM_GAMMA),
         default="(50, 1e7)", paper="the appendix's lambda-gamma table"),
    Axis("loss", "The norm of the bridge's loss L_DB",
         "L1 (UniDB's choice, ours) against L2.",
         ALPHA_TASKS, (0, 1),
         (Variant("L1"), _bridge("L2", "l2", loss="l2")),
         default="L1", paper="the appendix's L1/L2 table"),
    Axis("demos", "Demonstrations per task",
         "Does BridgePolicy lead DP3 with fewer demonstrations (Figure 3's claim)?",
         DEMO_TASKS, (0, 1),
         _per_method(("BridgePolicy", "DP3"), [("5", "demos5", {"episodes": 5}), ("10", "", {}),
                                              ("20", "demos20", {"episodes": 20})]),
         default="10", paper="Figure 3 (a plot without numbers in the paper's source)"),
    Axis("aT-input", "a_T as extra U-Net input",
         "Does feeding a_T = z_obs to the U-Net as input channels (the literal a_theta(a_t, a_T, t)) besides "
         "FiLM help?",
         ALPHA_TASKS, (0, 1),
         (Variant("FiLM only"), _bridge("FiLM and input", "aT_input", aT_as_input=True)),
         default="FiLM only"),
    Axis("points", "Points per cloud",
         "Does the CPU protocol's cut from the paper's 512 points to 256 cost BridgePolicy or DP3 success?",
         DIAGNOSIS_TASKS, (0, 1),
         _per_method(("BridgePolicy", "DP3"), [("256", "", {}), ("512", "points512", {"n_points": 512})]),
         default="256"),
    Axis("goal-marker", "The goal marker in the cloud",
         "Pick-place and pick-place-wall place the object at a goal drawn at random that nothing in the scene "
         "shows but MetaWorld's marker sphere (radius 2 cm), which our clouds leave out (`hide_sites`) and DP3's "
         "renderer, on MuJoCo's default visual options, would draw (read from its code, not run). How much of "
         "their success does the hidden goal cost, at our 256 points (4-6 of them on the marker) and the paper's "
         "512 (6-15; `benchmarks/goal_marker_points.py`)? The 512-point hidden cells are the points axis's. "
         "Coffee-pull, the third diagnosis task, is left out: its marker (radius 1 cm) is centred on the table "
         "top, under the crop's floor at 1 cm, so that showing it adds at most one point (none in 15 of 20 starts).",
         GOAL_MARKER_TASKS, (0, 1),
         _per_method(("BridgePolicy", "DP3"),
                     [("hidden", "", {}), ("shown", "goal_shown", {"env.hide_sites": False}),
                      ("hidden, 512 points", "points512", {"n_points": 512}),
                      ("shown, 512 points", "goal_shown_points512", {"env.hide_sites": False, "n_points": 512})]),
         default="hidden"),
    Axis("nfe", "Sampling steps (evaluation only)",
         "How does success change with the number of sampling steps, for the bridge and for DDIM? The cells "
         "evaluate the default cells' final policies on the same episodes; 10 is the default cell itself.",
         DIAGNOSIS_TASKS, (0, 1, 2),
         tuple(Variant(str(n), "" if n == 10 else f"nfe{n}", m, () if n == 10 else ((key, n),), row=m)
               for m, key in (("BridgePolicy", "policy.nfe"), ("DP3", "policy.num_inference_steps"))
               for n in (1, 2, 5, 10, 20)),
         default="10", eval_only=True),
)
# The axes the paper ran on Adroit too, with what their twins there set themselves. The L1/L2 axis is where
# Adroit's tuned loss came from: BridgePolicy's default there is L2 since it beat L1 on these cells, and DP3 has the
# matching sweep of its own loss (MSE, L2, against L1) as a second row.
ON_ADROIT: dict[str, dict[str, Any]] = {
    "heads": {}, "fusion": {}, "lam-gamma": {},
    "loss": dict(
        question="L1 (UniDB's choice, the paper's and the library's default) against L2, for the bridge's L_DB and, "
                 "as the matching sweep, for the loss of DP3's head (its default: MSE, L2).",
        variants=(*_per_method(("BridgePolicy",), [("L1", "", {}), ("L2", "l2", {"policy.loss": "l2"})]),
                  *_per_method(("DP3",), [("L1", "l1", {"policy.loss": "l1"}), ("L2", "", {})])),
        default="L2",
        changed="L1 for BridgePolicy, the library's default and the paper's, until this table put L2 above it; "
                "Adroit's cells train BridgePolicy on L2 since (`bench.ADROIT_TUNED`), MetaWorld's stay on L1"),
}
# each axis, followed by its Adroit twin where it has one
AXES: tuple[Axis, ...] = tuple(x for a in _AXES for x in ((a, _on_adroit(a, **ON_ADROIT[a.name]))
                                                           if a.name in ON_ADROIT else (a,)))

DECISIVE = ("heads", "fusion", "aligner")  # run first: these decide the diagnosis

PROTOCOL = _cpu_protocol(2000, eval_every=1000)


def axes_suite(name: str, axes: list[Axis], description: str, train: dict[str, Any] | None = None,
               report: list[Axis] | None = None, **fields: Any) -> Suite:
    """A suite of the axes' cells (a cell that two axes share once), on ``train`` (default: ``PROTOCOL``), whose
    report has a table for each axis of ``report`` (default: ``axes``), its results in results/ablations unless
    ``fields`` say otherwise.

    The cells run the decisive axes first (with their Adroit twins), then the other trained ones, then the
    evaluation-only ones; within each of the three, the MetaWorld cells before the Adroit ones, each seed-major
    across the axes, so that a partial run holds every axis of the group at its first seeds. The runner
    (``bench.run_suite``) evaluates each evaluation-only cell right after its source trains, while the policy is
    on disk."""
    def group(a: Axis) -> int:
        return 2 if a.eval_only else 0 if a.base in DECISIVE else 1

    order = sorted(((group(a), bool(a.of), c.seed, i, k), c)
                   for i, a in enumerate(axes) for k, c in enumerate(a.cells()))
    plan = list(dict.fromkeys(c for _, c in order))
    fields = {"folder": "ablations", "axes": tuple(axes if report is None else report), **fields}
    return Suite(name=name, tasks=tuple(dict.fromkeys(c.task for c in plan)),
                 methods=tuple(dict.fromkeys(c.method for c in plan)), seeds=tuple(sorted({c.seed for c in plan})),
                 train=PROTOCOL if train is None else train, kind="ablation", plan=tuple(plan),
                 description=description, **fields)


def get_axis(name: str) -> Axis:
    for axis in AXES:
        if axis.name == name:
            return axis
    raise ValueError(f"unknown ablation axis {name!r}; expected one of {[a.name for a in AXES]}")


def ordered_axes() -> list[Axis]:
    """The decisive axes first (each followed by its Adroit twin), the evaluation-only one last."""
    return sorted(AXES, key=lambda a: (a.base not in DECISIVE, a.eval_only))


DESCRIPTION = ("The ablations of BridgePolicy on the cpu8 protocol (2000 steps, batch 64, 10 demonstrations, 256 "
               "points, 20 evaluation episodes at step 1000 and at the end) on the fast path: one table per axis.")

SUITES: dict[str, Suite] = {
    "ablations": axes_suite("ablations", ordered_axes(), DESCRIPTION),
    # one axis each; their reports are the whole page, as the cells are shared
    **{f"ablate-{a.name}": axes_suite(f"ablate-{a.name}", [a], f"{a.title}: {a.question}", report=ordered_axes())
       for a in AXES},
}
