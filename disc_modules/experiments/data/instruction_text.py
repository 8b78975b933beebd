"""What makes two instruction strings "the same": the normalisation the paraphrase sets
and the novel-wording generator both compare strings under.

Below both :mod:`~disc_modules.experiments.data.paraphrases` (which re-exports it) and
:mod:`~disc_modules.experiments.data.novel_wording`, so neither imports the other to reach it.
"""

from __future__ import annotations

import re

__all__ = ["normalise_instruction"]


def normalise_instruction(text: str) -> str:
    """Lower case, punctuation dropped, spaces collapsed: what makes two strings "the same"."""
    return " ".join(re.sub(r"[^\w\s]", " ", text.lower()).split())
