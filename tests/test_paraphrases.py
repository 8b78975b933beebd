"""The Meta-World instruction paraphrases (``disc_modules/experiments/data/metaworld_paraphrases.json``)."""

import json
import re
from importlib import resources

import pytest

N_TRAIN, N_HELDOUT, MAX_WORDS = 50, 10, 25


def normalise_instruction(text: str) -> str:
    """Lowercase, drop punctuation and collapse whitespace (the key for duplicate checks)."""
    text = re.sub(r"[^\w\s]", "", text.lower())
    return re.sub(r"\s+", " ", text).strip()


def _load(name: str) -> dict:
    return json.loads(resources.files("disc_modules.experiments.data").joinpath(name).read_text())


@pytest.fixture(scope="module")
def paraphrases() -> dict:
    return _load("metaworld_paraphrases.json")


@pytest.fixture(scope="module")
def task_table() -> dict:
    return _load("metaworld_tasks.json")


def find_duplicates(tasks: dict) -> list[tuple[str, str, str]]:
    """``(first place, second place, key)`` for every normalised repeat, anywhere in the file."""
    seen: dict[str, str] = {}
    dups = []
    for task, splits in tasks.items():
        for split in ("train", "heldout"):
            for i, text in enumerate(splits[split]):
                key, where = normalise_instruction(text), f"{task}/{split}[{i}]"
                if key in seen:
                    dups.append((seen[key], where, key))
                else:
                    seen[key] = where
    return dups


def test_normaliser_folds_case_punctuation_and_spaces():
    assert normalise_instruction("Open the drawer.") == normalise_instruction("open the drawer")
    assert normalise_instruction("  Could you,  open   the drawer? ") == (
        "could you open the drawer"
    )
    assert normalise_instruction("open the drawer") != normalise_instruction("close the drawer")


def test_duplicate_finder_sees_within_across_and_split_repeats():
    tasks = {
        "a": {"train": ["Open the drawer.", "open the drawer"], "heldout": ["Pull it!"]},
        "b": {"train": ["pull it"], "heldout": ["close the drawer", "OPEN THE DRAWER"]},
    }
    assert {d[1] for d in find_duplicates(tasks)} == {"a/train[1]", "b/train[0]", "b/heldout[1]"}
    assert find_duplicates({"a": {"train": ["x y z"], "heldout": ["x y"]}}) == []


def test_file_header(paraphrases):
    assert paraphrases["version"] == 1
    assert isinstance(paraphrases["_about"], str) and paraphrases["_about"].strip()


def test_task_set_matches_task_table(paraphrases, task_table):
    expected = set(task_table["ml45_train"]) | set(task_table["ml45_test"])
    assert len(expected) == 50
    assert set(task_table["tasks"]) == expected
    assert set(paraphrases["tasks"]) == expected


def test_counts_per_task(paraphrases):
    for task, splits in paraphrases["tasks"].items():
        assert set(splits) == {"train", "heldout"}, task
        assert len(splits["train"]) == N_TRAIN, task
        assert len(splits["heldout"]) == N_HELDOUT, task


def test_canonical_instruction_is_first_train_string(paraphrases, task_table):
    for task, entry in task_table["tasks"].items():
        train = paraphrases["tasks"][task]["train"]
        assert train[0] == entry["instruction"], task


def test_no_normalised_duplicates(paraphrases):
    assert find_duplicates(paraphrases["tasks"]) == []


def test_strings_are_short_nonempty_ascii(paraphrases):
    for task, splits in paraphrases["tasks"].items():
        for text in splits["train"] + splits["heldout"]:
            assert isinstance(text, str) and text.strip(), (task, text)
            assert text.isascii(), (task, text)
            assert text == text.strip() and normalise_instruction(text), (task, text)
            assert len(text.split()) < MAX_WORDS, (task, text)


# ---------------------------------------------------------------- the feature
def test_instruction_sets_and_bad_names():
    from disc_modules.experiments.data.paraphrases import instruction_set
    from disc_modules.experiments.envs.metaworld import task_instruction

    assert instruction_set("drawer-open", "canonical") == [task_instruction("drawer-open")]
    assert len(instruction_set("drawer-open", "train")) == 50
    assert len(instruction_set("drawer-open", "heldout")) == 10
    with pytest.raises(ValueError, match="canonical, train, heldout"):
        instruction_set("drawer-open", "test")


def test_env_cycles_the_given_instructions_over_episodes():
    from disc_modules.experiments.envs.torchrl_metaworld import make_torchrl_env
    from disc_modules.keys import INSTRUCTION_KEY

    pool = ["open the drawer please", "pull the drawer open"]
    env = make_torchrl_env("drawer-open", [1, 2, 3], instructions=pool)
    try:
        seen = [env.reset()[INSTRUCTION_KEY] for _ in range(3)]
    finally:
        env.close()
    assert seen == [pool[0], pool[1], pool[0]]


def test_trainer_draws_one_paraphrase_per_task_and_batch(text_encoder, tmp_path):
    from tests.test_train import make_trainer

    trainer = make_trainer(text_encoder, tmp_path, steps=1)
    pools = [[f"open the drawer, way {i}" for i in range(5)], ["push the puck"]]
    trainer.instructions = pools
    drawn = set()
    for _ in range(20):
        batch = trainer.sample()
        by_task = {}
        for task, text in zip(
            batch.get("task_id").tolist(), batch.get("language_instruction").tolist()
        ):
            by_task.setdefault(task, set()).add(text)
            assert text in pools[task]
        assert all(len(texts) == 1 for texts in by_task.values())  # one per task and batch
        drawn |= by_task.get(0, set())
    assert len(drawn) > 1  # and it varies over batches
