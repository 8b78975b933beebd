"""A run as data: which recipe, with which settings, and which of them change its result.

A :class:`RunSpec` is one cell of a study: a recipe (a key of :data:`RECIPES`)
and the settings it runs with (the recipe's ``Args`` field names, e.g.
``{"steps": 10000, "seed": 0}``; everything else at the recipe's default). Whether an
earlier results record is this cell is decided in one place, :meth:`RunSpec.matches`:
every setting of the recipe counts except those in :data:`NOT_RESULT_SETTINGS` (speed,
logging and output paths), a setting a record lacks counts as its default (the recipe
gained it after that run), ``device`` compares by type, and the record's policy revision
must be the current one. Demo data is identified by the settings that generate it (tasks,
demo count, observation, episode length, post-success steps), never by its folder, so the
same demos under another path are the same run.
"""

from __future__ import annotations

import dataclasses
import shlex
import sys
from dataclasses import dataclass, field
from pathlib import Path

from disc_modules.experiments.cli import device_type, recipe_args
from disc_modules.experiments.records import recorded_preset, refinement_steps
from disc_modules.policy_file import policy_revision

__all__ = [
    "RECIPES",
    "NOT_RESULT_SETTINGS",
    "FIXED_BY_POLICY_FILE",
    "RunSpec",
    "SpecError",
]

ROOT = Path(__file__).resolve().parents[3]
#: the recipes a spec may run, by name
RECIPES = {
    "bc_metaworld": ROOT / "recipes" / "bc_metaworld.py",
    "bc_shared_scene": ROOT / "recipes" / "bc_shared_scene.py",
    "fewshot_metaworld": ROOT / "recipes" / "fewshot_metaworld.py",
    "language_swap_metaworld": ROOT / "recipes" / "language_swap_metaworld.py",
}

#: recipe settings that change how fast a run goes, what it logs or films and where it
#: writes, never what it computes: the only settings a reused record may differ in
NOT_RESULT_SETTINGS = frozenset(
    {
        "threads",
        "progress",
        "logger",
        "videos",
        "video_tasks",
        "overwrite",
        "checkpoint_every",
        "out_dir",
        "results",
        "data_dir",
        "eval_workers",
        # an --eval-only run's policy file is identified by its SHA-256 (a cell's
        # ``needs``), not by where it lies
        "checkpoint",
    }
)


#: what the policy file fixes: in an ``--eval-only`` cell these settings are the
#: evaluated file's (the recipe records them from it), and the file is identified by its
#: SHA-256 through the cell's ``needs`` instead
FIXED_BY_POLICY_FILE = frozenset(
    {
        "demos",
        "post_success_steps",
        "policy",
        "width",
        "preset",
        "num_steps",
        "share_steps",
        "step_gate",
        "rows_per_token",
        "win_layers",
        "instruction_style",
        "text_model",
        "text_pooling",
        "paraphrases",
        "word_dropout",
        "steps",
        "batch_size",
        "lr",
        "warmup_steps",
        "grad_clip",
        "sampling",
        "tasks_per_batch",
        "seed",
        "compile",
    }
)


class SpecError(ValueError):
    """A spec that names an unknown recipe or setting, or a record that is not its run."""


@dataclass(frozen=True)
class RunSpec:
    """One run of a recipe.

    Attributes:
        name: the cell's name in its study (e.g. ``"pm_seed1"``); its results file is
            ``<study results>/<name>.json``.
        recipe: a key of :data:`RECIPES`.
        settings: recipe settings by ``Args`` field name (the others at their defaults).
        needs: names of cells whose outputs this one reads (an ``--eval-only`` run of
            another cell's policy): they run first.
        policy_sha256: the SHA-256 of the policy file this cell reads (its ``checkpoint``
            setting), when another study or an earlier script trained it: a record is this
            cell's run only if it names that file (``checkpoint_sha256``), wherever the file
            lay, and the cell runs only once the file at ``checkpoint`` is that one.

    Raises:
        SpecError: an unknown recipe, or a setting the recipe does not have (named).
    """

    name: str
    recipe: str
    settings: dict = field(default_factory=dict)
    needs: tuple[str, ...] = ()
    policy_sha256: str | None = None

    def __post_init__(self):
        if self.recipe not in RECIPES:
            raise SpecError(
                f"{self.name}: unknown recipe {self.recipe!r}; choose one of {', '.join(RECIPES)}."
            )
        known = set(self.defaults())
        unknown = sorted(set(self.settings) - known)
        if unknown:
            raise SpecError(
                f"{self.name}: {self.recipe} has no setting {unknown[0]!r} "
                f"(settings are the recipe's --flags with '_' for '-')."
            )

    # ------------------------------------------------------------------ settings
    def defaults(self) -> dict:
        """The recipe's settings with nothing given."""
        return recipe_args(RECIPES[self.recipe], [])

    def argv(self, results: Path | None = None, extra: dict | None = None) -> list[str]:
        """The recipe's command-line flags for these settings (plus ``extra``)."""
        settings = {**self.settings, **(extra or {})}
        if results is not None:
            settings["results"] = str(results)
        out = []
        for key, value in settings.items():
            flag = "--" + key.replace("_", "-")
            if isinstance(value, bool):
                out.append(flag if value else "--no-" + key.replace("_", "-"))
            elif isinstance(value, list | tuple):
                out += [flag, *map(str, value)]
            elif value is None:
                continue
            else:
                out += [flag, str(value)]
        return out

    def command(self, results: Path, extra: dict | None = None) -> list[str]:
        """``[python, recipe, flags...]``, run from the repository root."""
        return [
            sys.executable,
            str(RECIPES[self.recipe].relative_to(ROOT)),
            *self.argv(results, extra),
        ]

    def cpu_preset(self) -> str:
        """The preset ``--preset auto`` names on a CPU for this spec's recipe."""
        return "cpu" if self.recipe == "bc_shared_scene" else "cpu_g4"

    def resolved_preset(self) -> str:
        """The preset this spec's run builds (``auto`` resolved for its ``--device``)."""
        from disc_modules.presets import resolve_preset

        settings = recipe_args(RECIPES[self.recipe], self.argv())
        on_cuda = device_type(str(settings.get("device", "auto"))) == "cuda"
        return resolve_preset(settings.get("preset", "auto"), on_cuda, self.cpu_preset())

    def result_settings(self) -> dict:
        """Every setting that changes the result, with defaults filled in (for an
        ``--eval-only`` cell, less those its policy file fixes)."""
        effective = recipe_args(RECIPES[self.recipe], self.argv())
        skip = NOT_RESULT_SETTINGS | (FIXED_BY_POLICY_FILE if effective.get("eval_only") else set())
        return {k: v for k, v in effective.items() if k not in skip}

    # ------------------------------------------------------------------ reuse
    def differences(self, record: dict) -> list[str]:
        """How an earlier results record differs from this run (``[]``: it is this run).

        Each entry names a setting with the record's value and this spec's.
        """
        done = record.get("args")
        if not isinstance(done, dict):
            return ["the record holds no settings ('args')"]
        defaults = self.defaults()
        out = []
        for key, now in self.result_settings().items():
            was = done.get(key, defaults[key])
            if key == "device":
                same = device_type(was) == device_type(now)
            elif key == "num_steps" and not done.get("eval_only"):
                # a record's None ran T = 1; a spec's None runs today's default T
                was = refinement_steps(done, recorded=True)
                now = refinement_steps(
                    {**self.result_settings(), "num_steps": now}, recorded=False,
                    cpu_preset=self.cpu_preset(),
                )  # fmt: skip
                same = was == now
            elif key == "preset" and not done.get("eval_only"):
                # an older record may say ``auto``: compare (and name) the sizes each
                # resolves to
                was, now = recorded_preset(record), self.resolved_preset()
                same = was == now
            elif key == "tasks" and isinstance(was, list) and isinstance(now, list):
                same = sorted(was) == sorted(now)
            else:
                same = _plain(was) == _plain(now)
            if not same:
                out.append(f"{key}: {was!r} there, {now!r} here")
        if self.policy_sha256 is not None:
            # the policy file is identified by its content; its definition came with it
            sha = record.get("checkpoint_sha256")
            if sha != self.policy_sha256:
                out.append(
                    f"checkpoint_sha256: {_short(sha)} there, {_short(self.policy_sha256)} "
                    "here (another policy file)"
                )
            return out
        policy = done.get("policy", "disc")
        if not done.get("eval_only"):
            revision = record.get("policy_revision", 1)
            if revision != policy_revision(policy):
                out.append(
                    f"policy_revision: {revision} there, {policy_revision(policy)} here "
                    f"(the {policy} policy's definition changed)"
                )
        return out

    def matches(self, record: dict) -> bool:
        """Whether ``record`` is this run (see :meth:`differences`)."""
        return not self.differences(record)

    def shell(self, results: Path) -> str:
        """The command as one shell line."""
        return shlex.join(["python", *self.command(results)[1:]])


def _short(sha: str | None) -> str:
    return repr(sha[:12] + "...") if sha else "none"


def _plain(value):
    """JSON-equal form: tuples as lists."""
    if isinstance(value, tuple | list):
        return [_plain(v) for v in value]
    if dataclasses.is_dataclass(value):
        return dataclasses.asdict(value)
    return value
