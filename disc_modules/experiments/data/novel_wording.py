"""Held-out instructions that differ from the training paraphrases *by construction*.

The ``"heldout"`` paraphrases were written by the same hand as the training ones, in the
same style and mostly with the same verbs and nouns. This module builds a second held-out
set, ``"novel"``, from a small lexicon (``novel_wording_lexicon.json``) and a fixed list of
sentence templates, and refuses to write it unless every string passes these rules:

* **Templates.** Every literal piece of every held-out template is absent from every
  training string of every task (and from the older held-out strings): no held-out string
  shares a frame such as "could you ...?" or "the aim is to ..." with training.
* **Verbs and nouns.** A task's held-out verbs and object-noun synonyms appear in no
  training string of its task family (the ``category`` of ``metaworld_tasks.json``; the
  shared scene is one family).
* **Distance.** Every held-out string is at least :data:`MIN_WORD_EDITS` word edits away
  from every training string of its task.
* **Hygiene.** No empty string, no duplicate (after :func:`normalise_instruction`) within
  a task or across tasks, and none equal to a training or older held-out string.

Each task gets :data:`STRINGS_PER_TASK` strings, two per category, interleaved so that
episode ``k`` (which :func:`disc_modules.experiments.envs.torchrl_metaworld.evaluation_env_fns` gives
string ``k mod 8``) cycles through the categories:

* ``verb`` -- a held-out verb, the training nouns;
* ``noun`` -- a training verb, held-out synonyms for every object noun;
* ``structure`` -- no imperative: a goal state ("end state: ...") or a terse form
  ("ring over peg");
* ``clause`` -- the training verb and nouns with an added distractor clause.

Every string is also in a held-out template, so each category changes its own thing *and*
the frame. Regenerate and check with::

    python -m disc_modules.experiments.data.novel_wording --write   # after editing the lexicon
    python -m disc_modules.experiments.data.novel_wording --check   # what the tests run
"""

from __future__ import annotations

import argparse
import json
import re
import string
from dataclasses import dataclass
from functools import lru_cache
from importlib import resources
from pathlib import Path

from disc_modules.experiments.data.instruction_text import normalise_instruction

__all__ = [
    "CATEGORIES",
    "MIN_WORD_EDITS",
    "STRINGS_PER_TASK",
    "WordingError",
    "NovelString",
    "build_novel_wording",
    "category_success",
    "check_novel_wording",
    "load_novel_wording",
    "novel_categories",
    "word_edit_distance",
]

CATEGORIES = ("verb", "noun", "structure", "clause")
STRINGS_PER_TASK = 2 * len(CATEGORIES)
MIN_WORD_EDITS = 3
LEXICON = "novel_wording_lexicon.json"
OUTPUTS = {
    "metaworld": ("metaworld_paraphrases.json", "metaworld_novel_wording.json"),
    "shared_scene": ("shared_scene_paraphrases.json", "shared_scene_novel_wording.json"),
}


class WordingError(ValueError):
    """A lexicon or a generated string breaks one of the split's rules (named in the text)."""


@dataclass(frozen=True)
class NovelString:
    """One held-out instruction and what it changes.

    Attributes:
        text: the instruction.
        category: one of :data:`CATEGORIES`.
        template: the held-out template it was built from.
    """

    text: str
    category: str
    template: str


def word_edit_distance(a: str, b: str) -> int:
    """Levenshtein distance between the normalised word sequences of ``a`` and ``b``.

    Examples:
        >>> word_edit_distance("put the ring on the peg", "Put the ring on the post!")
        1
    """
    x, y = normalise_instruction(a).split(), normalise_instruction(b).split()
    row = list(range(len(y) + 1))
    for i, wx in enumerate(x, 1):
        prev, row[0] = row[0], i
        for j, wy in enumerate(y, 1):
            prev, row[j] = row[j], min(row[j] + 1, row[j - 1] + 1, prev + (wx != wy))
    return row[-1]


def _fields(template: str) -> set[str]:
    return {f for _, f, _, _ in string.Formatter().parse(template) if f}


def _literals(template: str) -> list[str]:
    """The normalised literal pieces of ``template`` that hold at least one word."""
    pieces = (normalise_instruction(lit) for lit, _, _, _ in string.Formatter().parse(template))
    return [p for p in pieces if p]


def _contains_phrase(text: str, phrase: str) -> bool:
    return re.search(rf"(^| ){re.escape(phrase)}( |$)", text) is not None


def _fill(core: str, verb: str, nouns: dict[str, str]) -> str:
    return core.format(verb=verb, **nouns)


def _task_strings(task: str, entry: dict, templates: dict, index: int) -> list[NovelString]:
    """The 8 held-out strings of one task, interleaved by category (see module doc)."""
    for key in ("core", "verbs", "nouns", "goal", "terse"):
        if key not in entry:
            raise WordingError(f"lexicon task {task!r} lacks the field {key!r}")
    verbs, nouns = entry["verbs"], entry["nouns"]
    if len(verbs) < 3:
        raise WordingError(
            f"lexicon task {task!r}: 'verbs' needs a training verb and two held-out ones, "
            f"got {verbs}"
        )
    slots = _fields(entry["core"]) - {"verb"}
    for field in ("goal", "terse"):
        if not _fields(entry[field]) <= slots:
            raise WordingError(
                f"lexicon task {task!r}: {field} {entry[field]!r} names a slot that "
                f"'core' lacks (core slots: {sorted(slots)})"
            )
    if set(nouns) != slots:
        raise WordingError(
            f"lexicon task {task!r}: 'nouns' must give exactly the slots of core "
            f"{entry['core']!r} ({sorted(slots)}), got {sorted(nouns)}"
        )
    for slot, options in nouns.items():
        if len(options) < 3:
            raise WordingError(
                f"lexicon task {task!r}: noun slot {slot!r} needs its training noun and "
                f"two held-out synonyms, got {options}"
            )
    seen = {s: o[0] for s, o in nouns.items()}

    def pick(category: str, k: int) -> str:
        options = templates[category]
        return options[(index + 3 * k) % len(options)]

    out: dict[str, list[NovelString]] = {c: [] for c in CATEGORIES}
    for k in range(2):
        t = pick("verb", k)
        core = _fill(entry["core"], verbs[1 + k], seen)
        out["verb"].append(NovelString(t.format(core=core), "verb", t))
        t = pick("noun", k)
        core = _fill(entry["core"], verbs[0], {s: o[1 + k] for s, o in nouns.items()})
        out["noun"].append(NovelString(t.format(core=core), "noun", t))
        form = ("goal", "terse")[k]
        t = templates[form][index % len(templates[form])]
        phrase = entry[form].format(**seen)
        out["structure"].append(NovelString(t.format(**{form: phrase}), "structure", t))
        t = pick("clause", k)
        core = _fill(entry["core"], verbs[0], seen)
        out["clause"].append(NovelString(t.format(core=core), "clause", t))
    return [out[c][k] for k in range(2) for c in CATEGORIES]


def build_novel_wording(lexicon: dict, benchmark: str) -> dict[str, list[NovelString]]:
    """``{task: [8 NovelString]}`` for the tasks of ``benchmark`` in ``lexicon`` (unchecked)."""
    templates = lexicon["templates"]
    for name in ("verb", "noun", "clause", "goal", "terse"):
        if not templates.get(name):
            raise WordingError(f"lexicon templates lack the list {name!r}")
    tasks = lexicon[benchmark]
    return {task: _task_strings(task, e, templates, i) for i, (task, e) in enumerate(tasks.items())}


def check_novel_wording(
    novel: dict[str, list[NovelString]],
    paraphrases: dict[str, dict[str, list[str]]],
    lexicon_tasks: dict[str, dict],
    families: dict[str, str],
) -> None:
    """Refuse a split that breaks a rule of the module doc; the message names every offender.

    Args:
        novel: ``{task: strings}`` from :func:`build_novel_wording`.
        paraphrases: ``{task: {"train": [...], "heldout": [...]}}`` of the same tasks.
        lexicon_tasks: the lexicon's entries for these tasks (verbs and nouns to check).
        families: ``{task: family}``; verbs and nouns are checked across a family.

    Raises:
        WordingError: listing each offending string and the rule it breaks.
    """
    problems: list[str] = []
    every_training = [normalise_instruction(s) for p in paraphrases.values() for s in p["train"]]
    older = {normalise_instruction(s) for p in paraphrases.values() for s in p["heldout"]}
    family_words: dict[str, set[str]] = {}
    family_text: dict[str, list[str]] = {}
    for task, p in paraphrases.items():
        fam = families.get(task, "")
        normalised = [normalise_instruction(s) for s in p["train"]]
        family_text.setdefault(fam, []).extend(normalised)
        family_words.setdefault(fam, set()).update(w for s in normalised for w in s.split())
    templates = {s.template for strings in novel.values() for s in strings}
    for template in sorted(templates):
        for piece in _literals(template):
            hit = next((s for s in every_training if _contains_phrase(s, piece)), None)
            if hit is not None:
                problems.append(
                    f"template {template!r}: its words {piece!r} occur in the training "
                    f"string {hit!r}"
                )
    first_owner: dict[str, str] = {}
    for task, strings in novel.items():
        if task not in paraphrases:
            problems.append(f"task {task!r} has no training paraphrases to check against")
            continue
        fam = families.get(task, "")
        entry = lexicon_tasks[task]
        for verb in entry["verbs"][1:]:
            head = normalise_instruction(verb).split()[0]
            if head in family_words[fam]:
                problems.append(
                    f"task {task!r}: held-out verb {verb!r} occurs in a training string of "
                    f"family {fam!r}"
                )
        for slot, options in entry["nouns"].items():
            for noun in options[1:]:
                words = normalise_instruction(noun).split()
                if not words or words[-1] in family_words[fam]:
                    problems.append(
                        f"task {task!r}: held-out noun {noun!r} (slot {slot!r}) occurs in a "
                        f"training string of family {fam!r}"
                    )
        training = [normalise_instruction(s) for s in paraphrases[task]["train"]]
        for s in strings:
            norm = normalise_instruction(s.text)
            if not norm:
                problems.append(f"task {task!r}: an empty string ({s.category})")
                continue
            if norm in first_owner:
                problems.append(
                    f"task {task!r}: {s.text!r} duplicates a string of {first_owner[norm]!r}"
                )
            first_owner.setdefault(norm, task)
            if norm in older:
                problems.append(f"task {task!r}: {s.text!r} is an older held-out string")
            near = min(training, key=lambda t: word_edit_distance(norm, t))
            if word_edit_distance(norm, near) < MIN_WORD_EDITS:
                problems.append(
                    f"task {task!r}: {s.text!r} is within {MIN_WORD_EDITS - 1} word edits of "
                    f"the training string {near!r}"
                )
    if problems:
        raise WordingError(
            "the held-out wording breaks the split's rules; fix the lexicon "
            f"(disc_modules/experiments/data/{LEXICON}):\n  " + "\n  ".join(problems)
        )


def _package_json(name: str) -> dict:
    return json.loads(resources.files("disc_modules.experiments.data").joinpath(name).read_text())


def _families(benchmark: str, tasks) -> dict[str, str]:
    if benchmark == "shared_scene":
        return {t: "shared_scene" for t in tasks}
    table = _package_json("metaworld_tasks.json")["tasks"]
    return {t: table[t]["category"] for t in tasks}


def generate(benchmark: str, lexicon: dict | None = None) -> dict:
    """The checked JSON document of ``benchmark``'s novel wording.

    Raises:
        WordingError: the lexicon or a generated string breaks a rule.
    """
    lexicon = lexicon if lexicon is not None else _package_json(LEXICON)
    paraphrases = _package_json(OUTPUTS[benchmark][0])["tasks"]
    missing = sorted(set(paraphrases) - set(lexicon[benchmark]))
    if missing:
        raise WordingError(f"the lexicon has no {benchmark} entry for tasks {missing}")
    novel = build_novel_wording(lexicon, benchmark)
    check_novel_wording(
        novel, paraphrases, lexicon[benchmark], _families(benchmark, lexicon[benchmark])
    )
    return {
        "_about": (
            "Held-out instructions that differ from the training paraphrases by construction "
            f"(generated by python -m disc_modules.experiments.data.novel_wording --write from {LEXICON}; "
            "rules in disc_modules/experiments/data/novel_wording.py). Do not edit by hand."
        ),
        "version": 1,
        "categories": list(CATEGORIES),
        "tasks": {
            t: [{"text": s.text, "category": s.category} for s in strings]
            for t, strings in novel.items()
        },
    }


@lru_cache(maxsize=1)
def load_novel_wording() -> dict[str, list[dict[str, str]]]:
    """``{task: [{"text", "category"}, ...]}`` for the Meta-World and shared-scene tasks."""
    table: dict[str, list[dict[str, str]]] = {}
    for _, name in OUTPUTS.values():
        table.update(_package_json(name)["tasks"])
    return table


def novel_categories(task: str) -> list[str]:
    """The category of each ``"novel"`` string of ``task``, in the set's order.

    Raises:
        ValueError: ``task`` has no novel wording.
    """
    table = load_novel_wording()
    if task not in table:
        raise ValueError(f"No novel wording for task {task!r}; tasks: {', '.join(sorted(table))}.")
    return [s["category"] for s in table[task]]


def category_success(record: dict) -> dict[str, dict]:
    """Success per category of an evaluation on the ``"novel"`` set.

    Episode ``k`` of a task used string ``k mod n`` of its novel set, and a results record's
    per-episode ``outcomes`` are in configuration order, so each outcome maps to a category.

    Args:
        record: a ``recipes/bc_metaworld.py`` results record evaluated with
            ``--instructions novel``.

    Returns:
        ``{category: {"success": float, "episodes": int}}``.

    Raises:
        ValueError: the record was not evaluated on the novel set.
    """
    evaluated = (record.get("instructions") or {}).get("evaluated_on")
    if evaluated != "novel":
        raise ValueError(
            f"category_success needs a record evaluated with --instructions novel; this one "
            f"was evaluated on {evaluated!r}."
        )
    hits: dict[str, list[int]] = {k: [] for k in CATEGORIES}
    for task, result in record["per_task"].items():
        labels = novel_categories(task)
        for k, outcome in enumerate(result["outcomes"]):
            hits[labels[k % len(labels)]].append(outcome)
    return {
        k: {"success": sum(v) / len(v) if v else float("nan"), "episodes": len(v)}
        for k, v in hits.items()
    }


def _render(doc: dict) -> str:
    return json.dumps(doc, indent=1, ensure_ascii=False) + "\n"


def main(argv: list[str] | None = None) -> int:  # pragma: no cover - exercised via tests
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    mode = parser.add_mutually_exclusive_group(required=True)
    mode.add_argument("--write", action="store_true", help="regenerate the JSON files")
    mode.add_argument(
        "--check", action="store_true", help="fail if a committed file differs from the lexicon"
    )
    mode.add_argument(
        "--categories",
        nargs="+",
        metavar="RECORD",
        help="print success per category of results files evaluated with --instructions novel",
    )
    args = parser.parse_args(argv)
    if args.categories:
        print("| results file | " + " | ".join(CATEGORIES) + " |")
        print("|---|" + "---|" * len(CATEGORIES))
        for name in args.categories:
            cells = category_success(json.loads(Path(name).read_text()))
            row = " | ".join(f"{100 * cells[k]['success']:.1f}" for k in CATEGORIES)
            print(f"| {name} | {row} |")
        return 0
    folder = Path(__file__).parent
    stale = []
    for benchmark, (_, name) in OUTPUTS.items():
        text = _render(generate(benchmark))
        path = folder / name
        if args.write:
            path.write_text(text)
            print(f"wrote {path}")
        elif not path.exists() or path.read_text() != text:
            stale.append(str(path))
    if stale:
        print(f"out of date with {LEXICON}: {', '.join(stale)}; run with --write")
        return 1
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
