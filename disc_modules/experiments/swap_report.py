"""The language swap's study table: does a policy do the task it is told, or the one its
scene shows?

``recipes/language_swap_metaworld.py`` runs each task of ML45's same-scene pairs
(drawer-open / drawer-close, ...) with its own instruction and with its partner's, on the
same configurations; success is the env's own task. :class:`SwapTable` puts its records
side by side: success with the own instruction, with the partner's (the scene-following
rate: near 0 for a policy that follows the instruction), each with the record's own
interval, and partner's minus own, paired episode by episode
(:func:`disc_modules.experiments.stats.paired_run_difference`, the tasks as fixed strata,
95% intervals).
"""

from __future__ import annotations

import json
from dataclasses import dataclass

from disc_modules.experiments.stats import excludes_zero, paired_run_difference, success_interval

__all__ = ["SwapTable", "swap_outcomes"]


def swap_outcomes(record: dict) -> tuple[list[list[list[int]]], list[list[list[int]]]]:
    """``(own, partner)``: per env task of a pair, its episodes with its own instruction and
    with its partner's, shaped ``(tasks, 1, episodes)`` for the run-interval bootstrap."""
    own, partner = [], []
    for a, b in record["pairs"]:
        for task, other in ((a, b), (b, a)):
            own.append([record["per_run"][f"{task} <- '{task}'"]["outcomes"]])
            partner.append([record["per_run"][f"{task} <- '{other}'"]["outcomes"]])
    return own, partner


def _pooled(runs: list[list[list[int]]]) -> dict:
    """Success over every episode with the recipe's own interval (episodes pooled)."""
    episodes = [o for task in runs for run in task for o in run]
    return success_interval({"per_task": {"all": {"outcomes": episodes}}})


def _pct(estimate: dict) -> str:
    lo, hi = estimate["ci95"]
    return f"{100 * estimate['mean']:.1f} [{100 * lo:.1f}, {100 * hi:.1f}]"


@dataclass(frozen=True)
class SwapTable:
    """A study page section: one row per language-swap record.

    Attributes:
        name: the section's name (console line and headline source).
        rows: ``(label, run)`` per row: a cell of the study or a repository path.
        headline: the row whose partner's-instruction success is the study's headline
            (a label of :attr:`rows`; ``None``: no headline).
    """

    name: str
    rows: tuple[tuple[str, str], ...]
    headline: str | None = None

    def render(self, study, write: bool = False) -> tuple[list[str], dict | None]:
        """``(page lines, headline or None)``; it writes no file of its own."""
        lines = [
            "## Own instruction against the partner's",
            "",
            "Each task of an ML45 same-scene pair, 20 configurations, told its own task and "
            "then its partner's; success is the env's own task. Success in % over the pooled "
            "episodes with 95% bootstrap intervals, as each record gives them; partner's "
            "minus own is paired on the same configurations, tasks fixed (bold: the "
            "interval excludes 0). A policy that follows the instruction scores near 0 "
            "with the partner's.",
            "",
            "| policy | own instruction | partner's instruction | partner's minus own | record |",
            "|---|---|---|---|---|",
        ]
        headline = None
        for label, run in self.rows:
            path = study.resolve(run)
            if not path.is_file():
                lines.append(f"| {label} | not run yet | | | |")
                continue
            own, partner = swap_outcomes(json.loads(path.read_text()))
            o, p = (_pooled(runs) for runs in (own, partner))
            diff = paired_run_difference(partner, own)
            lo, hi = diff["ci95"]
            text = f"{100 * diff['difference']:+.1f} [{100 * lo:+.1f}, {100 * hi:+.1f}]"
            bold = f"**{text}**" if excludes_zero(diff["ci95"]) else text
            link = path.relative_to(study.folder).with_suffix(".md")
            lines.append(f"| {label} | {_pct(o)} | {_pct(p)} | {bold} | [{link.stem}]({link}) |")
            if label == self.headline:
                headline = {
                    "text": f"{label}: own instruction {_pct(o)}, partner's {_pct(p)}; "
                    f"partner's minus own {text} points",
                    "comparison": self.name,
                }
        return [*lines, ""], headline
