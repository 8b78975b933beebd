"""The held-out wording that differs from training by construction (``data/novel_wording``)."""

import copy
import json

import pytest

from disc_modules.experiments.data import novel_wording as nw
from disc_modules.experiments.data.paraphrases import instruction_set, load_paraphrases

PARAPHRASES = {
    "open-box": {
        "train": ["open the box", "could you open the box?", "please lift the lid of the box"],
        "heldout": ["the box should be open"],
    }
}
ENTRY = {
    "core": "{verb} the {box}",
    "verbs": ["open", "unseal", "uncover"],
    "nouns": {"box": ["box", "crate", "case"]},
    "goal": "the {box} standing open",
    "terse": "{box} open",
}
TEMPLATES = {
    "verb": ["kindly proceed to {core}", "as your next move, {core}"],
    "noun": ["single request: {core}", "{core} as the one job here"],
    "goal": ["end state: {goal}"],
    "terse": ["{terse}, your turn"],
    "clause": ["{core}, and pay no attention to the humming fan", "while the fan hums, {core}"],
}


def _lexicon(entry=ENTRY, templates=TEMPLATES) -> dict:
    return {"templates": copy.deepcopy(templates), "toy": {"open-box": copy.deepcopy(entry)}}


def _check(lexicon: dict, paraphrases=PARAPHRASES) -> list[nw.NovelString]:
    novel = nw.build_novel_wording(lexicon, "toy")
    nw.check_novel_wording(novel, paraphrases, lexicon["toy"], {"open-box": "f"})
    return novel["open-box"]


def test_word_edit_distance_counts_words_not_characters():
    assert nw.word_edit_distance("open the box", "Open the box!") == 0
    assert nw.word_edit_distance("open the box", "open the crate") == 1
    assert nw.word_edit_distance("open the box", "box") == 2
    assert nw.word_edit_distance("", "open the box") == 3


def test_a_valid_lexicon_gives_two_strings_per_category_interleaved():
    strings = _check(_lexicon())
    assert [s.category for s in strings] == list(nw.CATEGORIES) * 2
    verb, noun, structure, clause = strings[:4]
    assert verb.text == "kindly proceed to unseal the box"
    assert noun.text == "single request: open the crate"
    assert structure.text == "end state: the box standing open"
    assert clause.text.startswith("open the box")
    assert strings[6].text == "box open, your turn"  # the second structure string is terse


def test_template_that_shares_words_with_training_is_refused_by_name():
    templates = {**TEMPLATES, "verb": ["could you {core}", "as your next move, {core}"]}
    with pytest.raises(nw.WordingError, match=r"template 'could you \{core\}'.*could you open"):
        _check(_lexicon(templates=templates))


def test_training_verb_or_noun_in_the_held_out_slots_is_refused():
    entry = {**ENTRY, "verbs": ["open", "lift", "uncover"]}
    with pytest.raises(nw.WordingError, match="held-out verb 'lift'"):
        _check(_lexicon(entry))
    entry = {**ENTRY, "nouns": {"box": ["box", "lid", "case"]}}
    with pytest.raises(nw.WordingError, match="held-out noun 'lid'"):
        _check(_lexicon(entry))


def test_string_too_close_to_training_is_refused_naming_both():
    paraphrases = {"open-box": {**PARAPHRASES["open-box"]}}
    paraphrases["open-box"]["train"] = [*paraphrases["open-box"]["train"], "end state: the box"]
    with pytest.raises(nw.WordingError, match="'end state: the box standing open' is within 2"):
        _check(_lexicon(), paraphrases)


def test_duplicates_empty_strings_and_older_held_out_strings_are_refused():
    templates = {**TEMPLATES, "clause": ["{core}, and pay no attention to the humming fan"] * 2}
    entry = {**ENTRY, "verbs": ["open", "unseal", "unseal"]}
    with pytest.raises(nw.WordingError, match="duplicates a string of 'open-box'"):
        _check(_lexicon(entry, templates))
    paraphrases = {"open-box": {**PARAPHRASES["open-box"]}}
    paraphrases["open-box"]["heldout"] = ["end state: the box standing open"]
    with pytest.raises(nw.WordingError, match="is an older held-out string"):
        _check(_lexicon(), paraphrases)
    entry = {**ENTRY, "terse": "{box}"}
    templates = {**TEMPLATES, "terse": ["{terse}"]}
    with pytest.raises(nw.WordingError, match="within 2 word edits"):
        _check(_lexicon(entry, templates))


def test_malformed_entries_name_the_task_and_field():
    with pytest.raises(nw.WordingError, match="'open-box' lacks the field 'goal'"):
        _check(_lexicon({k: v for k, v in ENTRY.items() if k != "goal"}))
    with pytest.raises(nw.WordingError, match="two held-out synonyms"):
        _check(_lexicon({**ENTRY, "nouns": {"box": ["box", "crate"]}}))
    with pytest.raises(nw.WordingError, match="exactly the slots of core"):
        _check(_lexicon({**ENTRY, "nouns": {"lid": ["lid", "cap", "top"]}}))


def test_committed_files_are_what_the_lexicon_generates():
    assert nw.main(["--check"]) == 0


def test_every_task_has_a_checked_novel_set_disjoint_from_training():
    table = load_paraphrases()
    novel = nw.load_novel_wording()
    assert set(novel) == set(table)
    for task, strings in novel.items():
        assert [s["category"] for s in strings] == list(nw.CATEGORIES) * 2
        texts = instruction_set(task, "novel")
        assert texts == [s["text"] for s in strings]
        for text in texts:
            for train in table[task]["train"]:
                assert nw.word_edit_distance(text, train) >= nw.MIN_WORD_EDITS


def test_category_success_maps_episode_k_to_string_k_mod_8():
    task = "red-block-in-yellow-bowl"
    outcomes = [1, 0, 0, 0, 1, 0, 0, 0, 1, 1]  # episode 8 = string 0 (verb), 9 = noun
    record = {
        "instructions": {"evaluated_on": "novel"},
        "per_task": {task: {"outcomes": outcomes}},
    }
    cells = nw.category_success(record)
    assert cells["verb"] == {"success": 1.0, "episodes": 3}
    assert cells["noun"] == {"success": 1 / 3, "episodes": 3}
    assert cells["structure"]["success"] == 0.0 and cells["clause"]["episodes"] == 2
    with pytest.raises(ValueError, match="evaluated on 'heldout'"):
        nw.category_success({**record, "instructions": {"evaluated_on": "heldout"}})


def test_categories_cli_prints_a_row_per_record(tmp_path, capsys):
    record = {
        "instructions": {"evaluated_on": "novel"},
        "per_task": {"red-block-in-yellow-bowl": {"outcomes": [1] * 8}},
    }
    path = tmp_path / "r.json"
    path.write_text(json.dumps(record))
    assert nw.main(["--categories", str(path)]) == 0
    assert f"| {path} | 100.0 | 100.0 | 100.0 | 100.0 |" in capsys.readouterr().out


def _record(task_outcomes: dict, seed: int, evaluated: str) -> dict:
    return {
        "seeds": {"train_seed": seed, "eval_configurations": "k in [0, 8)"},
        "instructions": {"evaluated_on": evaluated},
        "per_task": {t: {"outcomes": o, "episodes": len(o)} for t, o in task_outcomes.items()},
        "overall": sum(map(sum, task_outcomes.values())) / sum(map(len, task_outcomes.values())),
    }
