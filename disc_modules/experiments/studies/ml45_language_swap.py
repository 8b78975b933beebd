"""The language swap on Meta-World ML45's same-scene pairs: instruction or scene?

ML45 has task pairs that share their objects and differ in what to do with them
(drawer-open / drawer-close, door-lock / door-unlock, ...); the initial state tells the
two apart, so a policy can succeed without reading its instruction.
``recipes/language_swap_metaworld.py`` runs each task of a pair on 20 configurations with
its own instruction and with its partner's. Success with the partner's is the
scene-following rate: a policy that follows the instruction scores near 0. The shared
scene (``shared_scene``) is the benchmark where only the instruction tells the task.

The three policies are seed-0 ML45 policies of other studies, named by SHA-256 (policy
files are not tracked): the first committed ML45 policy (T = 1, ``cpu``, canonical
instructions, 10,000 steps) and two trained on 50 paraphrases per task (T = 1 at
``cpu_g4``, and WIN only at ``cpu``, ``ml45_paraphrases``'s ``win_only_paraphrases_seed0``).
"""

from __future__ import annotations

from disc_modules.experiments.study import RunSpec, Study
from disc_modules.experiments.swap_report import SwapTable

COMMON = {"threads": 1, "progress": False}
#: cell -> (label, policy file, its SHA-256)
POLICIES = {
    "t1_trained_canonical": (
        "DISC T = 1 (cpu), canonical-trained",
        "results/metaworld_ml45_state.safetensors",
        "42bcfbcb41d5577e502f23597530265f8ec5e9aa556ab7ad83fa8c3746806ef0",
    ),
    "t1_g4_trained_paraphrases": (
        "DISC T = 1 (cpu_g4), paraphrase-trained",
        "results/metaworld_ml45_state_paraphrases_g4/t1_trained_paraphrases.safetensors",
        "40c4fce65cf3e5eddc952c790ee2c86648bfe9d7567c4e1e18200cfa13ad8d75",
    ),
    "win_only_trained_paraphrases": (
        "DISC WIN only (cpu), paraphrase-trained",
        "results/metaworld_ml45_state_paraphrases/win_only_trained_paraphrases.safetensors",
        "d64fa92dd8e9612d845a10219482ee2695dbf84756bab154157aaa7cfc60b5df",
    ),
}

STUDY = Study(
    name="ml45_language_swap",
    question="On ML45's same-scene task pairs, does DISC do the task its instruction names, "
    "or the one its scene shows?",
    cells=tuple(
        RunSpec(name, "language_swap_metaworld", {**COMMON, "checkpoint": file},
                policy_sha256=sha)
        for name, (_, file, sha) in POLICIES.items()
    ),
    tables=(
        SwapTable("swap", tuple((label, name) for name, (label, _, _) in POLICIES.items()),
                  headline=POLICIES["win_only_trained_paraphrases"][0]),
    ),
)  # fmt: skip
