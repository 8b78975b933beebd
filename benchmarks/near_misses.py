"""How close failed episodes come to success: the env's own target distance, policy vs expert.

    python benchmarks/near_misses.py --tasks reach reach-wall --episodes 20 --threads 1 \
        --checkpoints disc=results/metaworld_ml45_state.safetensors \
                      film=results/metaworld_ml45_state_film.safetensors

A success rate says how often a policy failed, not how: a policy that stops a
centimetre short of the goal and one that goes elsewhere both score 0. This runs
each policy on the evaluation configurations of the given Meta-World tasks, as the
evaluation does (TorchRL env, temporal ensembling, the episode ends at the first
success), on envs that also carry Meta-World's ``info["obj_to_target"]``, the
distance the task's success test thresholds (for reach: gripper centre to target;
for push: puck to goal; ``make_torchrl_env(..., diagnostics=True)``). The scripted
expert runs on the same configurations, rolled out as demo collection does. Per
task and policy it reports success, and over the failed episodes the median
closest and final ``obj_to_target`` and hand-to-goal distance (observation ``0:3``
against the goal ``36:39``), and how far the gripper centre sits from that hand.
Writes JSON + Markdown.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")

import torch  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from disc_modules.experiments.provenance import provenance, provenance_line  # noqa: E402
from disc_modules.experiments.report import write_json_and_markdown  # noqa: E402
from disc_modules.guards import check_results_path  # noqa: E402
from disc_modules.keys import STATE_KEY  # noqa: E402

#: observation slices of Meta-World v3's 39-value state (docs/metaworld.md)
HAND, GOAL = slice(0, 3), slice(36, 39)


def episode_distances(rollout) -> dict:
    """Success and distances of one finished rollout of a diagnostics env.

    Args:
        rollout: the TensorDict ``env.rollout`` returns, ``(T,)``, from an env made with
            ``diagnostics=True`` (``("next", "obj_to_target")``, ``("next", "tcp_to_hand")``).
    """
    nxt = rollout["next"]
    target = nxt["obj_to_target"].double()  # (T,)
    state = nxt[STATE_KEY].double()  # (T, 39)
    hand = (state[:, HAND] - state[:, GOAL]).norm(dim=-1)  # (T,)
    return {
        "success": bool(nxt["success"].any()),
        "steps": int(target.shape[0]),
        "min_obj_to_target": float(target.min()),
        "final_obj_to_target": float(target[-1]),
        "min_hand_to_goal": float(hand.min()),
        "final_hand_to_goal": float(hand[-1]),
        # the gripper centre (reach's test point) is not the hand the observation reports
        "gripper_to_hand": float(nxt["tcp_to_hand"].double().median()),
    }


def rollouts(env, actor, episodes: int, max_steps: int, reset_actor=None) -> list[dict]:
    """``episodes`` rollouts of ``actor`` (each reset moves to the next configuration).

    The caller owns ``env`` and closes it.
    """
    out = []
    with torch.inference_mode():
        for _ in range(episodes):
            if reset_actor is not None:
                reset_actor()
            rollout = env.rollout(max_steps, actor, break_when_any_done=True)
            out.append(episode_distances(rollout))
    return out


def policy_episodes(policy, task: str, seeds: list[int], max_steps: int, decay: float) -> list:
    """Roll ``policy`` out as the evaluation does (temporal ensembling, stop at success)."""
    from disc_modules.ensemble import TemporalEnsemble
    from disc_modules.experiments.envs.metaworld import MetaWorldConfig
    from disc_modules.experiments.envs.torchrl_metaworld import make_torchrl_env

    env = make_torchrl_env(task, seeds, MetaWorldConfig(max_steps=max_steps), diagnostics=True)
    actor = TemporalEnsemble(policy, decay)
    try:
        return rollouts(env, actor, len(seeds), max_steps, actor.reset_history)
    finally:
        env.close()


def expert_episodes(task: str, seeds: list[int], max_steps: int) -> list:
    """The scripted expert on the same configurations, as demo collection rolls it out."""
    from disc_modules.experiments.envs.expert_actor import ScriptedExpertActor
    from disc_modules.experiments.envs.metaworld import MetaWorldConfig
    from disc_modules.experiments.envs.torchrl_metaworld import make_expert_env

    env = make_expert_env(task, seeds, MetaWorldConfig(max_steps=max_steps), diagnostics=True)
    try:
        return rollouts(env, ScriptedExpertActor(task), len(seeds), max_steps)
    finally:
        env.close()


def _median(episodes: list[dict], key: str) -> float | None:
    values = [e[key] for e in episodes]
    return statistics.median(values) if values else None


def summarise(episodes: list[dict]) -> dict:
    failed = [e for e in episodes if not e["success"]]
    return {
        "success": sum(e["success"] for e in episodes) / len(episodes),
        "failed": len(failed),
        "median_gripper_to_hand": _median(episodes, "gripper_to_hand"),
        **{
            f"failed_median_{k}": _median(failed, k)
            for k in (
                "min_obj_to_target",
                "final_obj_to_target",
                "min_hand_to_goal",
                "final_hand_to_goal",
            )
        },  # fmt: skip
        "episodes": episodes,
    }


def _span(low: str, high: str) -> str:
    return low if low == high else f"{low}-{high}"


def markdown(record: dict) -> str:
    def cm(v):
        return "-" if v is None else f"{100 * v:.1f}"

    lines = [
        "# Near misses: how close failed episodes come to success",
        "",
        f"Meta-World ML45 state, evaluation configurations 0..{record['episodes'] - 1} per task, "
        f"temporal ensembling (decay {record['ensemble_decay']}), episodes end at the first "
        "success. Distances in cm, medians over the failed episodes: `obj_to_target` is the "
        "distance the task's success test thresholds (Meta-World's `info`), hand to goal is "
        "observation 0:3 against the goal 36:39.",
        "",
        "| task | policy | success | failed | closest obj_to_target | final obj_to_target "
        "| closest hand to goal | final hand to goal |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for task, rows in record["tasks"].items():
        for name, r in rows.items():
            lines.append(
                f"| {task} | {name} | {100 * r['success']:.0f}% | {r['failed']} | "
                f"{cm(r['failed_median_min_obj_to_target'])} | "
                f"{cm(r['failed_median_final_obj_to_target'])} | "
                f"{cm(r['failed_median_min_hand_to_goal'])} | "
                f"{cm(r['failed_median_final_hand_to_goal'])} |"
            )
    offsets = [
        r["median_gripper_to_hand"]
        for rows in record["tasks"].values()
        for r in rows.values()
        if r.get("median_gripper_to_hand") is not None
    ]
    if offsets:
        lines += [
            "",
            "The gripper centre (Meta-World's `tcp_center`, the point reach's test measures) "
            f"sits {_span(cm(min(offsets)), cm(max(offsets)))} cm from the hand position the "
            "observation reports (median per task and policy, over every step).",
        ]
    lines += ["", provenance_line(record), ""]
    return "\n".join(lines)


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--checkpoints", nargs="+", required=True, help="NAME=policy.safetensors, one per policy"
    )
    parser.add_argument("--tasks", nargs="+", required=True, help="Meta-World tasks")
    parser.add_argument("--episodes", type=int, default=20, help="configurations per task")
    parser.add_argument("--max-steps", type=int, default=500, help="episode step limit")
    parser.add_argument(
        "--ensemble-decay", type=float, default=-0.5, help="temporal ensembling exponent"
    )
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    parser.add_argument(
        "--results", default="results/near_misses_ml45.json", help="JSON (a .md is written beside)"
    )
    parser.add_argument("--overwrite", action="store_true", help="replace an existing results file")
    args = parser.parse_args(argv)
    bad = [c for c in args.checkpoints if "=" not in c]
    if bad or args.episodes < 1:
        raise SystemExit(f"--checkpoints takes NAME=FILE (got {bad}); --episodes must be >= 1.")
    out = check_results_path(Path(args.results), args.overwrite)
    if args.threads:
        torch.set_num_threads(args.threads)
    from disc_modules.experiments.envs.metaworld import config_seed
    from disc_modules.experiments.migrate import load_any_policy

    started = provenance()
    policies = {}
    for item in args.checkpoints:
        name, path = item.split("=", 1)
        policies[name] = load_any_policy(path)
        policies[name].eval()
    tasks = {}
    for task in args.tasks:
        seeds = [config_seed(task, k, "eval") for k in range(args.episodes)]
        rows = {
            name: summarise(
                policy_episodes(policy, task, seeds, args.max_steps, args.ensemble_decay)
            )
            for name, policy in policies.items()
        }
        rows["expert"] = summarise(expert_episodes(task, seeds, args.max_steps))
        tasks[task] = rows
        print(f"[near_misses] {task}: " + ", ".join(
            f"{n} {100 * r['success']:.0f}%" for n, r in rows.items()), flush=True)  # fmt: skip
    record = {
        **started,
        "checkpoints": dict(c.split("=", 1) for c in args.checkpoints),
        "episodes": args.episodes,
        "ensemble_decay": args.ensemble_decay,
        "seeds": {
            "eval_configurations": f"config_seed(task, k, 'eval'), k in [0, {args.episodes})"
        },
        "tasks": tasks,
    }
    text = markdown(record)
    write_json_and_markdown(out, record, text)
    print(text)
    return record


if __name__ == "__main__":
    main()
