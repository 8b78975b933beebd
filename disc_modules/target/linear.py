"""The shape and row-token layout of one ``nn.Linear`` layer of a target network.

Below both :mod:`~disc_modules.target.layout` (which lists a target's layers) and
:mod:`~disc_modules.target.apply` (whose MLP fast path runs them), so neither imports
the other to reach it.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["LinearLayout"]


@dataclass(frozen=True)
class LinearLayout:
    """Shape and token layout of one ``nn.Linear`` layer of the target.

    Attributes:
        name: dotted module path inside the target (``"0"``, ``"head.fc"``).
        in_features: input width of the layer.
        out_features: output width = number of rows = number of row tokens.
        bias: whether the layer has a bias (appended to each row).
        num_chunks: tokens per row (``ceil(row_len / max_row_chunk)``).
        chunk_size: values per token; ``num_chunks * chunk_size >= row_len``.

    Examples:
        >>> from torch import nn
        >>> from disc_modules.target import LinearLayout, TargetSpec
        >>> target = nn.Sequential(nn.Linear(600, 8), nn.ReLU(), nn.Linear(8, 2, bias=False))
        >>> first, last = TargetSpec.from_module(target).layers
        >>> first  # rows of 600 weights + a bias: two tokens of 301 values each
        LinearLayout(name='0', in_features=600, out_features=8, bias=True, num_chunks=2, chunk_size=301)
        >>> first.row_len, first.num_tokens, first.num_params, first.key
        (601, 16, 4808, ('0',))
        >>> last.row_len, last.num_tokens
        (8, 2)
        >>> LinearLayout("head.fc", 16, 4, True, num_chunks=1, chunk_size=17).key
        ('head', 'fc')
    """

    name: str
    in_features: int
    out_features: int
    bias: bool
    num_chunks: int
    chunk_size: int

    @property
    def row_len(self) -> int:
        """Values in one row: ``in_features`` weights plus the bias if any."""
        return self.in_features + int(self.bias)

    @property
    def num_tokens(self) -> int:
        """Parameter tokens of this layer: ``out_features * num_chunks``."""
        return self.out_features * self.num_chunks

    @property
    def num_params(self) -> int:
        return self.out_features * self.row_len

    @property
    def key(self) -> tuple[str, ...]:
        """Nested TensorDict key prefix of this layer (``("head", "fc")``; ``()`` for a bare Linear)."""
        return tuple(self.name.split(".")) if self.name else ()
