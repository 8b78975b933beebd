"""Language-swap confusion in the shared scene: which block went into which bowl, per instruction.

From one initial state, the policy is run once with each of the 9 instructions;
the env reports the first (block, bowl) pair that came to rest (``"achieved"``,
see :mod:`disc_modules.experiments.envs.shared_scene`). Over many scenes this gives a
``9 x 10`` matrix, instructed task x achieved pair (+ a "nothing" column). A
policy that follows the instruction fills the diagonal; one that ignores it
does the same thing whatever it is told, so its rows are alike (vertical
stripes).

Rollouts use TorchRL's ``EnvBase.rollout`` on a ``SerialEnv`` of the 9
instructed envs, all reset to the same scene (shared-scene configuration seeds
do not depend on the task). TorchRL's ``Evaluator`` returns only each
episode's return, length and truncation, not the final ``"achieved"`` entry,
hence the rollout here.
"""

from __future__ import annotations

import time

import numpy as np
import torch
from torchrl.envs import SerialEnv

from disc_modules.ensemble import TemporalEnsemble
from disc_modules.experiments.console import StageLines
from disc_modules.experiments.envs.metaworld import MetaWorldConfig, config_seed
from disc_modules.experiments.envs.shared_scene import BLOCKS, BOWLS, SHARED_SCENE_TASKS
from disc_modules.experiments.evaluate import keep_thread_count

__all__ = [
    "ACHIEVED_LABELS",
    "LIFTED_LABELS",
    "instruction_confusion",
    "mean_confusion",
    "confusion_markdown",
    "plot_confusion",
    "plot_confusions",
]

#: column labels: the 9 (block, bowl) pairs in ``3 * block + bowl`` order, then nothing
ACHIEVED_LABELS = tuple(f"{b}->{c}" for b in BLOCKS for c in BOWLS) + ("nothing",)
#: which block was picked up first (``info["lifted"]``), then none
LIFTED_LABELS = (*BLOCKS, "none")


@keep_thread_count()
def instruction_confusion(
    policy,
    episodes: int,
    env_config: MetaWorldConfig | None = None,
    *,
    instructions: dict[str, list[str]] | None = None,
    seed_offset: int = 0,
    chunk_mode: str = "ensemble",
    ensemble_decay: float = -0.5,
    device: str | torch.device = "cpu",
    progress: bool = True,
) -> dict:
    """Run every shared-scene instruction from the same scenes and count what was achieved.

    Args:
        policy: a TensorDict actor writing ``("vla_action","chunk")`` and ``"action"``.
        episodes: scenes (evaluation configurations ``seed_offset ...``).
        env_config: observation settings.
        instructions: per task, the instruction strings to use (cycled over
            scenes), e.g. held-out paraphrases; default: the canonical ones.
        chunk_mode, ensemble_decay: chunk execution, as in evaluation.
        device: env device.

    Returns:
        ``{"tasks", "labels", "counts" (9 x 10 ints), "rates" (row-normalised),
        "diagonal" (fraction of episodes that did what they were told),
        "per_episode" ([episode][instructed] achieved index, -1 nothing), "seconds"}``.
    """
    from tqdm.auto import tqdm

    from disc_modules.experiments.envs.torchrl_metaworld import make_torchrl_env

    tasks = list(SHARED_SCENE_TASKS)
    seeds = [config_seed(tasks[0], seed_offset + k, "eval") for k in range(episodes)]
    env = SerialEnv(
        len(tasks),
        [
            lambda t=t: make_torchrl_env(
                t,
                seeds,
                env_config or MetaWorldConfig(),
                device=device,
                instructions=(instructions or {}).get(t),
            )
            for t in tasks
        ],
    )
    actor = TemporalEnsemble(policy, ensemble_decay) if chunk_mode == "ensemble" else policy
    max_steps = (env_config or MetaWorldConfig()).max_steps
    counts = np.zeros((len(tasks), len(ACHIEVED_LABELS)), dtype=np.int64)
    lifted_counts = np.zeros((len(tasks), len(LIFTED_LABELS)), dtype=np.int64)
    per_episode, per_episode_lifted = [], []
    start = time.perf_counter()
    lines = StageLines(episodes, "confusion scene", enabled=not progress)
    policy.eval()
    try:
        with torch.inference_mode():
            for _ in tqdm(range(episodes), desc="confusion", unit="scene", disable=not progress):
                if isinstance(actor, TemporalEnsemble):
                    actor.reset_history()
                rollout = env.rollout(
                    max_steps,
                    actor,
                    break_when_any_done=False,
                    break_when_all_done=True,
                )  # [9, T]
                done = rollout["next", "done"].squeeze(-1)  # (9, T)
                # every env ends by success or its step limit: its first done step is its last
                last = done.int().argmax(-1)
                achieved = rollout["next", "achieved"][torch.arange(len(tasks)), last]
                achieved = achieved.reshape(-1).tolist()
                lifted = rollout["next", "lifted"][torch.arange(len(tasks)), last]
                lifted = lifted.reshape(-1).tolist()
                per_episode.append(achieved)
                per_episode_lifted.append(lifted)
                for i, (a, b) in enumerate(zip(achieved, lifted)):
                    counts[i, a if a >= 0 else len(ACHIEVED_LABELS) - 1] += 1
                    lifted_counts[i, b if b >= 0 else len(LIFTED_LABELS) - 1] += 1
                lines.update(followed=float(np.trace(counts[:, :9]) / counts.sum()))
    finally:
        env.close()  # changes the thread count: keep_thread_count restores it
    rates = counts / counts.sum(1, keepdims=True)
    return {
        **_lifted_summary(lifted_counts),
        "per_episode_lifted": per_episode_lifted,
        "tasks": tasks,
        "labels": list(ACHIEVED_LABELS),
        "counts": counts.tolist(),
        "rates": rates.tolist(),
        "diagonal": float(np.trace(counts[:, :9]) / counts.sum()),
        "per_episode": per_episode,
        "seconds": time.perf_counter() - start,
    }


def confusion_markdown(confusion: dict) -> str:
    """The matrix as a Markdown table (percent of each instructed task's episodes)."""
    text = _matrix_markdown(confusion)
    if "lifted_counts" in confusion:
        text += (
            f"\n\nFirst block picked up: the instructed one in "
            f"**{100 * confusion['lifted_instructed']:.1f}%** of episodes, another one in "
            f"{100 * confusion['lifted_other']:.1f}%, none in the rest.\n\n"
            + _lifted_markdown(confusion)
        )
    return text


def _lifted_markdown(confusion: dict) -> str:
    counts = np.asarray(confusion["lifted_counts"])
    rates = counts / counts.sum(1, keepdims=True)
    lines = [
        "| instructed \\ picked up first | " + " | ".join(confusion["lifted_labels"]) + " |",
        "|---|" + "---|" * counts.shape[1],
    ]
    for task, row in zip(confusion["tasks"], rates):
        lines.append(f"| {task} | " + " | ".join(f"{100 * v:.0f}" for v in row) + " |")
    return "\n".join(lines)


def _matrix_markdown(confusion: dict) -> str:
    labels = confusion["labels"]
    lines = [
        "| instructed \\ achieved | " + " | ".join(labels) + " |",
        "|---|" + "---|" * len(labels),
    ]
    for task, row in zip(confusion["tasks"], confusion["rates"]):
        cells = [f"**{100 * v:.0f}**" if j == confusion["tasks"].index(task) else f"{100 * v:.0f}"
                 for j, v in enumerate(row)]  # fmt: skip
        lines.append(f"| {task} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def mean_confusion(confusions: list[dict]) -> dict:
    """Several matrices (e.g. one per training seed) summed into one, rates and diagonal redone."""
    counts = np.sum([np.asarray(c["counts"]) for c in confusions], axis=0)
    out = {
        **{k: confusions[0][k] for k in ("tasks", "labels")},
        "counts": counts.tolist(),
        "rates": (counts / counts.sum(1, keepdims=True)).tolist(),
        "diagonal": float(np.trace(counts[:, :9]) / counts.sum()),
    }
    if all("lifted_counts" in c for c in confusions):
        out.update(
            _lifted_summary(np.sum([np.asarray(c["lifted_counts"]) for c in confusions], axis=0))
        )
    return out


def _lifted_summary(lifted_counts: np.ndarray) -> dict:
    """Shares of episodes whose first block picked up was the instructed one / another one.

    ``lifted_counts``: ``(9, 4)``, instructed task x (block picked up first, or none).
    """
    rows = np.arange(len(lifted_counts))
    instructed = lifted_counts[rows, rows // len(BOWLS)].sum()
    total = lifted_counts.sum()
    return {
        "lifted_labels": list(LIFTED_LABELS),
        "lifted_counts": lifted_counts.tolist(),
        "lifted_instructed": float(instructed / total),
        "lifted_other": float((lifted_counts[:, : len(BLOCKS)].sum() - instructed) / total),
    }


def plot_confusion(confusion: dict, path, title: str = "") -> None:
    """Heat map of the row-normalised matrix (instructed rows, achieved columns)."""
    plot_confusions({title: confusion}, path)


def plot_confusions(confusions: dict[str, dict], path) -> None:
    """One heat map per entry (``{panel title: confusion}``), side by side, saved to ``path``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from disc_modules.experiments.report import save_png

    fig, axes = plt.subplots(1, len(confusions), figsize=(7.5 * len(confusions), 5.5))
    for ax, (title, confusion) in zip(np.atleast_1d(axes), confusions.items()):
        _draw(ax, confusion, title)
    fig.tight_layout()
    save_png(fig, path, dpi=110)
    plt.close(fig)


def _draw(ax, confusion: dict, title: str) -> None:
    rates = np.asarray(confusion["rates"])
    ax.imshow(rates, vmin=0, vmax=1, cmap="viridis")
    ax.set_xticks(range(rates.shape[1]), confusion["labels"], rotation=60, ha="right", fontsize=8)
    short = [t.replace("-block-in-", "->").removesuffix("-bowl") for t in confusion["tasks"]]
    ax.set_yticks(range(rates.shape[0]), short, fontsize=8)
    ax.set_xlabel("achieved (first block to rest in a bowl)")
    ax.set_ylabel("instructed")
    for i in range(rates.shape[0]):
        for j in range(rates.shape[1]):
            if rates[i, j] >= 0.005:
                ax.text(j, i, f"{100 * rates[i, j]:.0f}", ha="center", va="center", fontsize=7,
                        color="black" if rates[i, j] > 0.5 else "white")  # fmt: skip
    ax.set_title(title or f"instruction followed in {100 * confusion['diagonal']:.1f}% of episodes")
