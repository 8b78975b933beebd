"""Word-dropout augmentation of the training instruction pool (``data/instruction_augment``)."""

import pytest

from disc_modules.experiments.data.instruction_augment import augment_pool, word_dropout_variants
from disc_modules.experiments.data.paraphrases import instruction_set

TEXT = "put the red block in the white bowl please"


def test_variants_are_ordered_subsequences_without_the_original_or_duplicates():
    variants = word_dropout_variants(TEXT, 0.3, 8, seed=0)
    assert variants and len(variants) == len(set(variants)) and TEXT not in variants
    for v in variants:
        it = iter(TEXT.split())
        assert all(word in it for word in v.split())  # words kept in order
        assert len(v.split()) >= 2


def test_draws_depend_on_seed_and_string_only():
    assert word_dropout_variants(TEXT, 0.3, 4, seed=1) == word_dropout_variants(
        TEXT, 0.3, 4, seed=1
    )
    assert word_dropout_variants(TEXT, 0.3, 4, seed=1) != word_dropout_variants(
        TEXT, 0.3, 4, seed=2
    )
    pool = ["open the drawer", TEXT]
    forward = augment_pool(pool, 0.3, 3, seed=0)
    backward = augment_pool(pool[::-1], 0.3, 3, seed=0)
    assert set(forward) == set(backward)  # a string's variants do not depend on its neighbours


def test_min_words_is_kept_even_at_a_high_rate():
    for v in word_dropout_variants(TEXT, 0.95, 10, seed=3, min_words=3):
        assert len(v.split()) == 3


def test_pool_keeps_originals_first_and_grows_on_a_real_task():
    pool = instruction_set("drawer-open", "train")
    augmented = augment_pool(pool, 0.2, 4, seed=0)
    assert augmented[: len(pool)] == pool
    assert len(pool) < len(augmented) <= 5 * len(pool)
    assert len(set(augmented)) == len(augmented)
    assert augment_pool(pool, 0.0, 4) == pool and augment_pool(pool, 0.2, 0) == pool


@pytest.mark.parametrize(
    "kwargs", [{"rate": 1.0}, {"rate": -0.1}, {"copies": -1}, {"min_words": 0}]
)
def test_bad_settings_are_refused_by_name(kwargs):
    settings = {"rate": 0.2, "copies": 2, **kwargs}
    with pytest.raises(ValueError, match=next(iter(kwargs))):
        word_dropout_variants(TEXT, **settings)
