"""Instruction augmentation for training: word dropout over a task's instruction pool.

Each training string gets ``copies`` variants in which every word is dropped with
probability ``rate`` (at least ``min_words`` are kept, in order). The variants join the
pool that :class:`~disc_modules.experiments.train.trainer.BCTrainer` draws one string from
per task and batch, so the encoder's cache embeds them once, before the first step.

Why a fixed pool and not a fresh draw per batch: the trainer embeds its pool once and
caches it (the text encoder is frozen), so a finite, seeded set costs one encoder pass per
string for the whole run and a resumed run sees the same strings. The draw is seeded by the
string and ``seed`` (Python's string seeding hashes with SHA-512, not ``hash()``), so the
pool does not depend on the order of tasks or on the process.
"""

from __future__ import annotations

import random

__all__ = ["word_dropout_variants", "augment_pool"]


def word_dropout_variants(
    text: str, rate: float, copies: int, seed: int = 0, min_words: int = 2
) -> list[str]:
    """Up to ``copies`` distinct variants of ``text`` with words dropped, ``text`` excluded.

    Args:
        text: one instruction, words separated by spaces.
        rate: probability of dropping each word, in ``[0, 1)``.
        copies: how many draws to make (duplicates and ``text`` itself are removed, so
            fewer may come back, e.g. for a two-word string).
        seed: with ``text``, fixes the draws.
        min_words: a draw that keeps fewer words gets dropped words back, from the
            start of the string, until it keeps this many.

    Returns:
        The variants, in draw order.

    Raises:
        ValueError: ``rate`` outside ``[0, 1)``, ``copies < 0`` or ``min_words < 1``.

    Examples:
        >>> word_dropout_variants("put the red block in the bin", 0.3, 3, seed=0)
        ['block the bin', 'put the red block in bin', 'put the in bin']
        >>> word_dropout_variants("open door", 0.5, 4)
        []
    """
    if not 0.0 <= rate < 1.0:
        raise ValueError(f"word dropout rate must be in [0, 1), got {rate}.")
    if copies < 0:
        raise ValueError(f"word dropout copies must be >= 0, got {copies}.")
    if min_words < 1:
        raise ValueError(f"min_words must be >= 1, got {min_words}.")
    words = text.split()
    rng = random.Random(f"{seed}:{text}")
    out: list[str] = []
    for _ in range(copies):
        keep = [rng.random() >= rate for _ in words]
        for i in range(len(words)):  # too few kept: restore dropped words from the start
            if sum(keep) >= min_words:
                break
            keep[i] = True
        variant = " ".join(w for w, k in zip(words, keep) if k)
        if variant != text and variant not in out:
            out.append(variant)
    return out


def augment_pool(pool: list[str], rate: float, copies: int, seed: int = 0) -> list[str]:
    """``pool`` followed by the word-dropout variants of its strings (no duplicates).

    ``rate == 0`` or ``copies == 0`` returns ``pool`` unchanged (as a new list).

    Examples:
        >>> augment_pool(["close the drawer", "shut the drawer"], 0.5, 2, seed=1)
        ['close the drawer', 'shut the drawer', 'close the', 'shut drawer', 'shut the']
    """
    out = list(pool)
    if rate == 0.0 or copies == 0:
        return out
    seen = set(out)
    for text in pool:
        for variant in word_dropout_variants(text, rate, copies, seed):
            if variant not in seen:
                seen.add(variant)
                out.append(variant)
    return out
