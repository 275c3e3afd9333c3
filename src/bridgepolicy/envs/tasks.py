"""The 50 MetaWorld v3 tasks, grouped by the paper's difficulty levels.

The groups are the paper's appendix tables (per-task success rates), which list 45 tasks; the paper's
"hand-pull" and "hand-pull-side" are MetaWorld's handle-pull and handle-pull-side. The five tasks the
paper does not list (faucet-close, faucet-open, handle-press, handle-press-side: Easy; push-back: Hard)
are grouped as in DP3, whose grouping the paper follows (28 Easy, 11 Medium, 6 Hard, 5 Very Hard).
"""

from __future__ import annotations

import difflib

DIFFICULTY: dict[str, tuple[str, ...]] = {
    "easy": (
        "button-press", "button-press-topdown", "button-press-topdown-wall", "button-press-wall",
        "coffee-button", "dial-turn", "door-close", "door-lock", "door-open", "lever-pull", "drawer-close",
        "reach", "window-close", "window-open", "handle-pull", "handle-pull-side", "door-unlock",
        "peg-unplug-side", "drawer-open", "reach-wall", "plate-slide-back", "plate-slide-back-side",
        "plate-slide", "plate-slide-side",
        "faucet-close", "faucet-open", "handle-press", "handle-press-side",  # not in the paper's tables
    ),
    "medium": (
        "basketball", "bin-picking", "box-close", "hammer", "peg-insert-side", "push-wall", "soccer",
        "coffee-pull", "coffee-push", "sweep", "sweep-into",
    ),
    "hard": (
        "pick-out-of-hole", "pick-place", "assembly", "push", "hand-insert",
        "push-back",  # not in the paper's tables
    ),
    "very_hard": ("stick-push", "stick-pull", "shelf-place", "pick-place-wall", "disassemble"),
}

TASKS: tuple[str, ...] = tuple(t for group in DIFFICULTY.values() for t in group)
PAPER_ALIASES = {"hand-pull": "handle-pull", "hand-pull-side": "handle-pull-side"}


def resolve_task(name: str) -> str:
    """A task's canonical short name ("drawer-open") from a short, v3 ("drawer-open-v3") or paper name."""
    short = name.strip().lower().replace("_", "-")
    for suffix in ("-goal-observable", "-goal-hidden", "-v3", "-v2"):
        short = short.removesuffix(suffix)
    short = PAPER_ALIASES.get(short, short)
    if short not in TASKS:
        close = difflib.get_close_matches(short, TASKS, n=4, cutoff=0.5)
        hint = f"; did you mean {', '.join(close)}?" if close else f"; known tasks: {', '.join(TASKS)}"
        raise ValueError(f"unknown MetaWorld task {name!r}{hint}")
    return short


def difficulty_of(task: str) -> str:
    task = resolve_task(task)
    return next(level for level, tasks in DIFFICULTY.items() if task in tasks)


def tasks_in(level: str) -> tuple[str, ...]:
    if level not in DIFFICULTY:
        raise ValueError(f"unknown difficulty {level!r}; expected one of {list(DIFFICULTY)}")
    return DIFFICULTY[level]
