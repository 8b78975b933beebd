"""The generated-parameter manifold: does theta organise tasks by what they ask for?

    python -m disc_modules.experiments.manifold results/metaworld_ml45_state.safetensors
    python -m disc_modules.experiments.manifold CKPT --paraphrases heldout --out results/manifold_ml45

For every Meta-World task (the 45 ML45 training tasks and the 5 test tasks) the
policy generates theta from the canonical instruction and from each paraphrase of
the chosen set. Written beside ``--out``:

* ``.png`` -- a 2-D t-SNE (scikit-learn) of the whole flattened theta, coloured by
  the paper's category; canonical points labelled with the task, paraphrases small;
* ``.md`` / ``.json`` -- the distance between tasks that share a scene
  (:data:`SAME_SCENE_PAIRS`) relative to the median distance between tasks;
  each task's 3 nearest tasks in parameter space (cosine
  distance between canonical thetas); how often a task's nearest neighbour is in
  its own category, for theta and, as the reference, for the instruction
  embeddings it was generated from (mean of the text tokens), against chance; and
  the ratio of the mean distance between paraphrases of one task to the mean
  distance between tasks (whole theta and per layer): well below 1 means
  paraphrases land together.

The paper shows a t-SNE of generated parameters clustering by task type; this
makes the claim a number that can be checked on any checkpoint.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

__all__ = ["generated_points", "manifold_summary", "main", "SAME_SCENE_PAIRS"]

#: ML45 task pairs that share their objects and differ in what to do with them; the
#: initial state tells them apart (the drawer starts shut or open, the peg on or off),
#: so a policy can solve both without the instruction. Their theta distance shows
#: whether the hypernetwork generated one policy and left the task to the state.
SAME_SCENE_PAIRS = (
    ("drawer-open", "drawer-close"),
    ("window-open", "window-close"),
    ("faucet-open", "faucet-close"),
    ("door-lock", "door-unlock"),
    ("door-open", "door-close"),
    ("coffee-pull", "coffee-push"),
    ("assembly", "disassemble"),
    ("plate-slide", "plate-slide-back"),
    ("plate-slide-side", "plate-slide-back-side"),
    ("handle-press-side", "handle-pull-side"),
    ("handle-press", "handle-pull"),
    ("stick-push", "stick-pull"),
)


def _flat(params, key=None) -> torch.Tensor:
    """``(K, P)``: every leaf of ``params`` (or of its layer ``key``) flattened and concatenated."""
    node = params if key is None else params.get(key)
    leaves = [node.get(k).flatten(1) for k in sorted(node.keys(True, True), key=str)]
    return torch.cat(leaves, 1).float()


@torch.no_grad()
def generated_points(policy, tasks: list[str], paraphrases: str = "heldout") -> dict:
    """Theta, per layer and whole, for each task's canonical instruction and paraphrases.

    Args:
        policy: a policy with a hypernetwork (DISC, HyperZero, HyPoGen: has ``generate``).
        tasks: Meta-World task names.
        paraphrases: ``"heldout"``, ``"train"`` or ``"none"`` (canonical only).

    Returns:
        ``{"task": [M], "canonical": [M] bool, "instruction": [M], "whole": (M, P),
        "layers": {name: (M, P_l)}, "text": (M, D)}``.
    """
    from disc_modules.experiments.data.paraphrases import instruction_set

    rows = []
    for task in tasks:
        rows.append((task, True, instruction_set(task, "canonical")[0]))
        if paraphrases != "none":
            rows += [(task, False, t) for t in instruction_set(task, paraphrases)]
    instructions = [r[2] for r in rows]
    policy.eval()
    params = policy.generate(instructions)  # TensorDict [M]
    layers = sorted({k[0] if isinstance(k, tuple) else k for k in params.keys()}, key=str)
    tokens, mask = policy.text_encoder.encode(instructions)  # (M, L, D), (M, L)
    text = (tokens * mask.unsqueeze(-1)).sum(1) / mask.sum(1, keepdim=True)
    return {
        "task": [r[0] for r in rows],
        "canonical": torch.tensor([r[1] for r in rows]),
        "instruction": instructions,
        "whole": _flat(params),
        "layers": {str(k): _flat(params, k) for k in layers},
        "text": text.float(),
    }


def _cosine_distances(x: torch.Tensor) -> torch.Tensor:
    x = torch.nn.functional.normalize(x - x.mean(0), dim=1)  # centred: the shared part removed
    return 1 - x @ x.T


def _nn_same_category(x: torch.Tensor, categories: list[str]) -> float:
    d = _cosine_distances(x).fill_diagonal_(float("inf"))
    nearest = d.argmin(1).tolist()
    return sum(categories[i] == categories[j] for i, j in enumerate(nearest)) / len(categories)


def _chance_same_category(categories: list[str]) -> float:
    n = len(categories)
    counts = {c: categories.count(c) for c in set(categories)}
    return sum(m * (m - 1) for m in counts.values()) / (n * (n - 1))


def _within_between(x: torch.Tensor, tasks: list[str]) -> float:
    """Mean distance between points of one task / mean distance between tasks."""
    d = _cosine_distances(x)
    ids = torch.tensor([sorted(set(tasks)).index(t) for t in tasks])
    same = ids[:, None] == ids[None, :]
    off = ~torch.eye(len(tasks), dtype=torch.bool)
    return float(d[same & off].mean() / d[~same].mean())


def manifold_summary(points: dict, category_of) -> dict:
    """Nearest neighbours, category agreement against chance, paraphrase spread."""
    canon = points["canonical"]
    tasks = [t for t, c in zip(points["task"], canon.tolist(), strict=True) if c]
    cats = [category_of(t) for t in tasks]
    whole = points["whole"][canon]
    d = _cosine_distances(whole).fill_diagonal_(float("inf"))
    neighbours = {
        t: [(tasks[j], round(float(d[i, j]), 4)) for j in d[i].argsort()[:3].tolist()]
        for i, t in enumerate(tasks)
    }
    summary = {
        "tasks": len(tasks),
        "params_per_policy": int(whole.shape[1]),
        "nearest_same_category": {
            "theta": _nn_same_category(whole, cats),
            "instruction_embedding": _nn_same_category(points["text"][canon], cats),
            "chance": _chance_same_category(cats),
        },
        "neighbours": neighbours,
    }
    median = float(d[torch.isfinite(d)].median())
    summary["same_scene_pairs"] = {
        f"{a} / {b}": round(float(d[tasks.index(a), tasks.index(b)]) / median, 4)
        for a, b in SAME_SCENE_PAIRS
        if a in tasks and b in tasks
    }
    if (~canon).any():
        summary["paraphrase_within_over_between"] = {
            "theta": _within_between(points["whole"], points["task"]),
            "instruction_embedding": _within_between(points["text"], points["task"]),
            **{
                f"layer {k}": _within_between(v, points["task"])
                for k, v in points["layers"].items()
            },
        }
    return summary


def plot_tsne(points: dict, category_of, path: Path, seed: int = 0) -> None:
    """2-D t-SNE of the whole theta, coloured by category, canonical points labelled."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from sklearn.manifold import TSNE

    from disc_modules.experiments.report import save_png

    x = points["whole"]
    x = torch.nn.functional.normalize(x - x.mean(0), dim=1).numpy()
    xy = TSNE(2, perplexity=min(30, len(x) - 1), metric="cosine", random_state=seed).fit_transform(
        x
    )
    cats = [category_of(t) for t in points["task"]]
    colours = {c: f"C{i}" for i, c in enumerate(sorted(set(cats)))}
    fig, ax = plt.subplots(figsize=(11, 9))
    canon = points["canonical"].tolist()
    for c in colours:
        idx = [i for i, k in enumerate(cats) if k == c]
        ax.scatter(
            xy[idx, 0], xy[idx, 1], s=[40 if canon[i] else 8 for i in idx], c=colours[c], label=c
        )
    for i, t in enumerate(points["task"]):
        if canon[i]:
            ax.annotate(t, xy[i], fontsize=7, xytext=(3, 3), textcoords="offset points")
    ax.legend(title="category")
    ax.set_title("t-SNE of generated target parameters (large: canonical, small: paraphrases)")
    ax.set_xticks([])
    ax.set_yticks([])
    fig.tight_layout()
    save_png(fig, path, dpi=110)
    plt.close(fig)


def _markdown(record: dict) -> str:
    s = record["summary"]
    nn = s["nearest_same_category"]
    lines = [
        f"# Generated-parameter manifold: {record['checkpoint']}",
        "",
        f"{s['tasks']} tasks, {s['params_per_policy']:,} generated parameters each; "
        f"paraphrases: {record['paraphrases']}. Plot: `{Path(record['plot']).name}`.",
        "",
        "| nearest neighbour in the same category | rate |",
        "|---|---|",
        f"| generated theta | {100 * nn['theta']:.0f}% |",
        f"| instruction embedding (mean text token) | {100 * nn['instruction_embedding']:.0f}% |",
        f"| chance | {100 * nn['chance']:.0f}% |",
        "",
    ]
    if "paraphrase_within_over_between" in s:
        lines += ["| paraphrase spread: within-task / between-task distance | ratio |", "|---|---|"]
        lines += [f"| {k} | {v:.3f} |" for k, v in s["paraphrase_within_over_between"].items()]
        lines.append("")
    if s.get("same_scene_pairs"):
        lines += [
            "| same-scene pair (the state tells them apart) | theta distance / median "
            "between-task distance |",
            "|---|---|",
            *(f"| {k} | {v:.3f} |" for k, v in s["same_scene_pairs"].items()),
            "",
        ]
    lines += ["| task | 3 nearest tasks (cosine distance of theta) |", "|---|---|"]
    for task, near in sorted(s["neighbours"].items()):
        lines.append(f"| {task} | " + ", ".join(f"{t} ({d:.3f})" for t, d in near) + " |")
    lines += ["", f"Command: `{record['command']}`  ", f"Commit: `{record['git_commit']}`", ""]
    return "\n".join(lines)


def main(argv=None) -> dict:
    from disc_modules.experiments.envs.metaworld import metaworld_tasks, task_category
    from disc_modules.experiments.migrate import load_any_policy, read_any_build
    from disc_modules.experiments.provenance import provenance
    from disc_modules.guards import atomic_write_text, check_results_path
    from disc_modules.policies import HYPERNETWORK_POLICIES

    parser = argparse.ArgumentParser(
        description="t-SNE, nearest neighbours and paraphrase spread of a hypernetwork checkpoint's "
        "generated parameters over the Meta-World tasks.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    parser.add_argument("checkpoint", help="a DISC policy .safetensors (not a baseline)")
    parser.add_argument(
        "--paraphrases",
        default="heldout",
        choices=["heldout", "train", "none"],
        help="which paraphrases to generate beside each canonical instruction",
    )
    parser.add_argument(
        "--tasks", nargs="*", default=None, help="tasks (default: all 50 Meta-World tasks)"
    )
    parser.add_argument(
        "--out", default="results/manifold_ml45", help="output stem (.png/.md/.json)"
    )
    parser.add_argument("--overwrite", action="store_true", help="replace existing outputs")
    parser.add_argument("--seed", type=int, default=0, help="t-SNE seed")
    args = parser.parse_args(argv)
    started = provenance()
    out = Path(args.out)
    try:
        check_results_path(out.with_suffix(".json"), args.overwrite)
        kind = read_any_build(args.checkpoint).get("policy", "disc")
        if kind not in HYPERNETWORK_POLICIES:
            raise SystemExit(
                f"error: {args.checkpoint} is a {kind} checkpoint, which has no hypernetwork; "
                f"the manifold needs generated parameters ({', '.join(HYPERNETWORK_POLICIES)})."
            )
    except ValueError as err:
        raise SystemExit(f"error: {err}") from None
    tasks = args.tasks or metaworld_tasks("all")
    policy = load_any_policy(args.checkpoint)
    points = generated_points(policy, tasks, args.paraphrases)
    summary = manifold_summary(points, task_category)
    plot_tsne(points, task_category, out.with_suffix(".png"), args.seed)
    record = {
        **started,
        "checkpoint": str(args.checkpoint),
        "paraphrases": args.paraphrases,
        "tsne_seed": args.seed,
        "plot": str(out.with_suffix(".png")),
        "summary": summary,
    }
    atomic_write_text(out.with_suffix(".json"), json.dumps(record, indent=1))
    atomic_write_text(out.with_suffix(".md"), _markdown(record))
    print(_markdown(record))
    return record


if __name__ == "__main__":
    main()
