"""Which modules of the package are the reusable core, and which the experiment side.

**The rule.** A core module imports nothing from the experiment side, at module level or
inside a function; the experiment side may import the core. No two modules of the
package import each other, directly or through others (the package's import graph has
no cycle). ``tests/test_layout.py`` reads every ``import`` of every module with
:mod:`ast` (function-level ones too; only imports under ``if TYPE_CHECKING:``, which
never run, are left out) and fails naming each offending edge and each cycle.

* **Core** (:data:`CORE_MODULES`, :data:`CORE_PACKAGES`): the model and what loading,
  building and running it takes, for anyone who reuses the policies without this
  repository's experiments: the TensorDict keys, the configs and presets, the
  hypernetwork blocks, the target layout and application, :class:`DISCPolicy`, the
  text and observation encoders, augmentation, temporal ensembling, the optimizer
  groups, the policy registry, the baselines (policies too: they may use the core, not
  the experiment side), the policy file formats (save / load and their checks) and
  the shipped releases, loadable by name.
* **Experiment** (:data:`EXPERIMENT_PACKAGE`, the folder ``disc_modules/experiments/``):
  what produces and reads this repository's results: demo data, environments, training,
  evaluation, few-shot adaptation, statistics, reports, provenance, results records
  (which policy file, preset and settings a record ran with), the command-line
  helpers and console output, the analyses (confusion matrices, the manifold,
  videos) and the release maker.

The folders show the split: everything under ``disc_modules/experiments/`` is the
experiment side, everything else in ``disc_modules/`` is core. Every module is on
exactly one side; a new core module is added to the lists below (the test fails on a
module on neither).
"""

from __future__ import annotations

__all__ = [
    "PACKAGE",
    "CORE_MODULES",
    "CORE_PACKAGES",
    "EXPERIMENT_PACKAGE",
    "EXPERIMENT_MODULES",
    "EXPERIMENT_PACKAGES",
    "side_of",
]

PACKAGE = "disc_modules"

#: core modules, by dotted name
CORE_MODULES = frozenset(
    {
        "disc_modules",  # the package's __init__: the public config / policy / block names
        "disc_modules.layout",
        "disc_modules.keys",
        "disc_modules.configuration",
        "disc_modules.presets",  # named sizes and the preset builders
        "disc_modules.policy",
        "disc_modules.policies",  # the registry of every policy and its builders
        "disc_modules.policy_configs",  # one registered config per policy (baselines too)
        "disc_modules.pretrained",  # save_pretrained / load_pretrained for any policy
        "disc_modules.policy_file",  # the save_policy file format and its checks
        "disc_modules.io",  # save_policy / load_policy
        "disc_modules.guards",  # atomic writes, the pickle check (no package imports)
        "disc_modules.language",
        "disc_modules.vision",
        "disc_modules.augment",
        "disc_modules.ensemble",  # TemporalEnsemble, a policy wrapper
        "disc_modules.optim",  # the AdamW parameter groups of a policy
        "disc_modules.release",  # release names and directories (loading by name)
    }
)
#: core packages: the package and every module below it
CORE_PACKAGES = frozenset({"disc_modules.hyper", "disc_modules.target", "disc_modules.baselines"})

#: the experiment side is one package: ``disc_modules/experiments/`` and everything below it
EXPERIMENT_PACKAGE = "disc_modules.experiments"
#: experiment-side modules listed one by one (none: the package holds them all)
EXPERIMENT_MODULES: frozenset[str] = frozenset()
#: experiment-side packages: the package and every module below it
EXPERIMENT_PACKAGES = frozenset({EXPERIMENT_PACKAGE})


def _in_package(module: str, packages) -> bool:
    return any(module == p or module.startswith(p + ".") for p in packages)


def side_of(module: str) -> str | None:
    """``"core"``, ``"experiment"`` or ``None`` (on neither list) for a dotted module name.

    An explicit module entry wins over a package entry.
    """
    if module in CORE_MODULES:
        return "core"
    if module in EXPERIMENT_MODULES:
        return "experiment"
    if _in_package(module, CORE_PACKAGES):
        return "core"
    if _in_package(module, EXPERIMENT_PACKAGES):
        return "experiment"
    return None
