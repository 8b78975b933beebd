"""How close failed episodes come to success: the env's own target distance, policy vs expert.

    python benchmarks/near_misses.py --tasks reach reach-wall --episodes 20 --threads 1 \
        --checkpoints disc=results/metaworld_ml45_state.safetensors \
                      film=results/metaworld_ml45_state_film.safetensors

A success rate says how often a policy failed, not how: a policy that stops a
centimetre short of the goal and one that goes elsewhere both score 0. This runs
each policy on the evaluation configurations of the given Meta-World tasks, as the
evaluation does (TorchRL env, temporal ensembling, the episode ends at the first
success), then replays its actions in a plain Meta-World env to read what the
TorchRL env does not carry: ``info["obj_to_target"]``, the distance the task's
success test thresholds (for reach: gripper centre to target; for push: puck to
goal). The scripted expert runs on the same configurations. Per task and policy
it reports success, and over the failed episodes the median closest and final
``obj_to_target`` and hand-to-goal distance (observation ``0:3`` against the goal
``36:39``), and how far the gripper centre sits from that hand. Replays are checked
against the rollouts' success flags (the simulator is deterministic). Writes JSON +
Markdown.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from disc_modules.guards import check_results_path  # noqa: E402
from disc_modules.provenance import provenance, provenance_line  # noqa: E402
from disc_modules.report import write_json_and_markdown  # noqa: E402

#: observation slices of Meta-World v3's 39-value state (docs/metaworld.md)
HAND, GOAL = slice(0, 3), slice(36, 39)


def replay(task: str, seed: int, actions, max_steps: int) -> dict:
    """Step a plain Meta-World env of configuration ``seed`` with ``actions`` (or, when
    ``actions`` is ``None``, the scripted expert) until success; distances per episode."""
    from disc_modules.envs.metaworld import MetaWorldConfig, expert_policy, make_gym_env

    env = make_gym_env(task, MetaWorldConfig(max_steps=max_steps))
    expert = expert_policy(task) if actions is None else None
    env.seed(seed)
    obs, _ = env.reset()
    target, hand, offset, success = [], [], [], False
    for t in range(max_steps if actions is None else len(actions)):
        action = expert.get_action(obs) if expert else actions[t]
        obs, _, _, _, info = env.step(np.asarray(action, dtype=np.float64))
        target.append(float(info["obj_to_target"]))
        hand.append(float(np.linalg.norm(obs[HAND] - obs[GOAL])))
        # the gripper centre (reach's test point) is not the hand the observation reports
        offset.append(float(np.linalg.norm(env.unwrapped.tcp_center - obs[HAND])))
        if info["success"]:
            success = True
            break
    env.close()
    return {
        "success": success,
        "steps": len(target),
        "min_obj_to_target": min(target),
        "final_obj_to_target": target[-1],
        "min_hand_to_goal": min(hand),
        "final_hand_to_goal": hand[-1],
        "gripper_to_hand": statistics.median(offset),
    }


def policy_episodes(policy, task: str, seeds: list[int], max_steps: int, decay: float) -> list:
    """Roll ``policy`` out as the evaluation does; each episode's actions and success."""
    from disc_modules.envs.metaworld import MetaWorldConfig
    from disc_modules.envs.torchrl_metaworld import make_torchrl_env
    from disc_modules.evaluate import TemporalEnsemble

    env = make_torchrl_env(task, seeds, MetaWorldConfig(max_steps=max_steps))
    actor = TemporalEnsemble(policy, decay)
    out = []
    with torch.inference_mode():
        for _ in seeds:  # each reset moves to the next seed
            actor.reset_history()
            rollout = env.rollout(max_steps, actor, break_when_any_done=True)
            out.append((rollout["action"].numpy(), bool(rollout["next", "success"].any())))
    env.close()
    return out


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
            f"sits {cm(min(offsets))}-{cm(max(offsets))} cm from the hand position the "
            "observation reports (median per task and policy, over every step).",
        ]
    if record["replay_mismatches"]:
        lines += ["", f"Replays that disagreed with their rollout: {record['replay_mismatches']}."]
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
    from disc_modules.envs.metaworld import config_seed
    from disc_modules.io import load_policy

    started = provenance()
    policies = {}
    for item in args.checkpoints:
        name, path = item.split("=", 1)
        policies[name] = load_policy(path)
        policies[name].eval()
    tasks, mismatches = {}, 0
    for task in args.tasks:
        seeds = [config_seed(task, k, "eval") for k in range(args.episodes)]
        rows = {}
        for name, policy in policies.items():
            rolled = policy_episodes(policy, task, seeds, args.max_steps, args.ensemble_decay)
            episodes = []
            for seed, (actions, success) in zip(seeds, rolled):
                episode = replay(task, seed, actions, args.max_steps)
                mismatches += episode["success"] != success
                episodes.append({**episode, "success": success})
            rows[name] = summarise(episodes)
        rows["expert"] = summarise([replay(task, s, None, args.max_steps) for s in seeds])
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
        "replay_mismatches": mismatches,
        "tasks": tasks,
    }
    text = markdown(record)
    write_json_and_markdown(out, record, text)
    print(text)
    return record


if __name__ == "__main__":
    main()
