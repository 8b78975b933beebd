"""Few-shot adaptation on Meta-World ML45's 5 test tasks (the paper's Algorithm 2).

For every test task, K demonstrations (1 to 20, a seeded subset of 20 expert demos per
task, nested over K) and adaptation seed, ``recipes/fewshot_metaworld.py`` fine-tunes a
trained policy on the K demos and evaluates it before any update and after 50, 200, 500
and 1,000 Adam steps on 20 held-out configurations per task:

* DISC (T = 1, 10,000 steps, seed 0; the ``cpu`` preset) adapts the target parameters its
  hypernetwork generates for the task's instruction (``generated``), against two
  controls: the target MLP's default initialisation (``random``) and the parameters
  generated for the least similar ML45 training instruction (``unrelated``);
* HyperZero and HyPoGen adapt their generated parameters the same way;
* FiLM, Octo-style and Diffusion Policy, which have no separate target to adapt, adapt
  LoRA adapters with as many trainable values as DISC generates per task (150,048).

Each baseline is the seed-0 policy of the ML45 comparison at 10,000 steps. The policy
files are not tracked: each cell names the one it adapted by SHA-256 and refuses another.
The grids were made by the script's earlier commands (each record names its own); their
records moved here unchanged.
"""

from __future__ import annotations

from disc_modules.experiments.fewshot_report import FewShotTable
from disc_modules.experiments.study import RunSpec, Study

#: the settings of every grid (the recipe's defaults otherwise: 5 test tasks, K 1-20,
#: evaluations at steps 0-1,000, 20 episodes, Adam 1e-4, batch 64, temporal ensembling)
COMMON = {"threads": 1, "progress": False}
#: policy file, SHA-256 and grid settings of each cell
DISC_FILE = "results/metaworld_ml45_state.safetensors"
DISC_SHA = "42bcfbcb41d5577e502f23597530265f8ec5e9aa556ab7ad83fa8c3746806ef0"
#: what LoRA trains in an entangled baseline: DISC's generated-target size at ``cpu``
LORA = {"inits": ["lora"], "lora_budget": 150048}
GRIDS = {
    "disc": (DISC_FILE, DISC_SHA, {"seeds": [0, 1, 2], "inits": ["generated"]}),
    "disc_controls": (DISC_FILE, DISC_SHA, {"seeds": [0, 1], "inits": ["random", "unrelated"]}),
    "film_lora": ("results/metaworld_ml45_state_film.safetensors",
                  "d5ca25a3b753b70aad358a96dc335d26602258583e73e5723d21fcec1340c00e",
                  {"seeds": [0, 1], **LORA}),
    "octo_lora": ("results/metaworld_ml45_state_octo.safetensors",
                  "da6d85af49f5178f0ef081d641abf28501940c8259b26df91f2ae5bf95b1609f",
                  {"seeds": [0, 1], **LORA}),
    # sampled with 10 DDIM steps, as in the ML45 comparison
    "dp_lora": ("results/metaworld_ml45_state_dp.safetensors",
                "471d506d2cf7cf6e54d570db0e10acb7cd9fd3008d27e7dea5e2d85967b6e835",
                {"seeds": [0, 1], **LORA, "dp_inference_steps": 10}),
    "hyperzero": ("results/metaworld_ml45_state_hyperzero.safetensors",
                  "b36dd0c247c0f5a4b158b6f1b48b7493a3b00dfd77f8da66e2194bb7f7397b8c",
                  {"seeds": [0, 1], "inits": ["generated"]}),
    "hypogen": ("results/metaworld_ml45_state_hypogen.safetensors",
                "9957068ecdeaada8c81849777b5130dc23abe77cfcd1524cc2f1aceb1ef0589c",
                {"seeds": [0, 1], "inits": ["generated"]}),
}  # fmt: skip


def _cells():
    for name, (checkpoint, sha, settings) in GRIDS.items():
        yield RunSpec(
            name, "fewshot_metaworld",
            {**COMMON, "checkpoint": checkpoint, **settings, "out_dir": f"runs/fewshot_full_{name}"},
            policy_sha256=sha,
        )  # fmt: skip


STUDY = Study(
    name="ml45_fewshot",
    question="On ML45's 5 test tasks, does DISC's generated start adapt from K demonstrations "
    "faster or further than a random or unrelated start, and than each baseline?",
    cells=tuple(_cells()),
    tables=(
        FewShotTable(
            "policies", "Every policy from its own start (LoRA for the entangled baselines)",
            (("disc", "generated"), ("film_lora", "lora"), ("hypogen", "generated"),
             ("hyperzero", "generated"), ("octo_lora", "lora"), ("dp_lora", "lora")),
            headline=True,
        ),
        FewShotTable(
            "controls", "DISC's generated start against a random and an unrelated start",
            (("disc", "generated"), ("disc_controls", "random"), ("disc_controls", "unrelated")),
        ),
    ),
)  # fmt: skip
