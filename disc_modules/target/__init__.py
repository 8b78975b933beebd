"""The generated target network: layout, per-task grouping and application.

* :mod:`~disc_modules.target.layout` - :class:`TargetSpec` (which parameters,
  row tokens, initial parameters);
* :mod:`~disc_modules.target.grouping` - packing a flat batch by task;
* :mod:`~disc_modules.target.apply` - running per-task parameters
  (``vmap(functional_call)``, the measured MLP fast path, :class:`TargetApply`).
"""

from disc_modules.target.apply import (
    TargetApply,
    apply_functional,
    apply_grouped,
    apply_mlp_fast,
    apply_per_task,
)
from disc_modules.target.grouping import check_task_index, group_by_task, pack_by_task
from disc_modules.target.layout import LinearLayout, TargetSpec, UnsupportedTargetError

__all__ = [
    # layout
    "LinearLayout",
    "TargetSpec",
    "UnsupportedTargetError",
    # grouping
    "check_task_index",
    "group_by_task",
    "pack_by_task",
    # application
    "TargetApply",
    "apply_functional",
    "apply_grouped",
    "apply_mlp_fast",
    "apply_per_task",
]
