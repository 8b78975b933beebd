"""One registry for every policy: ``build_policy("disc" | "hyperzero" | "hypogen" | "film" | "octo" | "dp", ...)``.

``width`` is each family's size knob (see :data:`SIZE_KNOBS`); :func:`match_width`
searches it so a baseline's trainable parameters match a budget, and
``python -m disc_modules.policies`` prints the matched table.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import warnings

from torch import nn

from disc_modules.language import FrozenTextEncoder, text_config_of
from disc_modules.policy_configs import policy_config, policy_from_config
from disc_modules.policy_file import POLICIES, POLICY_REVISIONS, policy_revision
from disc_modules.presets import PRESETS, SHARED_SCENE_STATE_DIM, build_disc_policy
from disc_modules.vision import ObsEncoderConfig

__all__ = [
    "POLICIES",
    "HYPERNETWORK_POLICIES",
    "POLICY_REVISIONS",
    "policy_revision",
    "SIZE_KNOBS",
    "build_policy",
    "policy_size",
    "OBS_LAYOUTS",
    "count_trainable",
    "match_width",
    "matched_sizes",
]

#: The policies whose hypernetwork writes a target network (``generate``): few-shot
#: adaptation fine-tunes that target and the manifold reads it; the others are entangled.
HYPERNETWORK_POLICIES = ("disc", "hyperzero", "hypogen")

# POLICIES (the names), POLICY_REVISIONS (each policy's definition revision, recorded in
# its files and results) and policy_revision() live in disc_modules.policy_file, below
# the builders, so a policy file can be checked without building a policy.

#: The config field each family scales (``None``: keep the family's default).
SIZE_KNOBS = {
    "disc": "d_model",
    "hyperzero": "hidden",
    "hypogen": "latent",
    "film": "hidden",
    "octo": "d_model",
    "dp": "down_dims",
}


def count_trainable(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters() if p.requires_grad)


def build_policy(
    name: str,
    text_encoder: FrozenTextEncoder,
    obs_config: ObsEncoderConfig,
    action_dim: int,
    horizon: int = 8,
    preset: str = "cpu",
    width: int | None = None,
) -> nn.Module:
    """Any policy of the library with the VLA keys in and an action chunk out.

    Args:
        name: one of :data:`POLICIES`.
        preset: the DISC preset; hypernetwork baselines generate the same target.
        width: the family's size knob (``None`` = default; for ``dp`` the first
            U-Net width, the others doubling, and a step embedding of
            ``max(32, 2 * width)``).
    """
    if name not in POLICIES:
        raise ValueError(f"Unknown policy {name!r}; choose one of {', '.join(POLICIES)}.")
    if name == "disc":
        return build_disc_policy(
            preset,
            text_encoder,
            obs_config,
            action_dim,
            horizon,
            **({"d_model": width} if width else {}),
        )
    # a baseline is built from its registered config (disc_modules.policy_configs), so
    # the policy carries the config that rebuilds it (policy.policy_config)
    config = policy_config(
        name,
        action_dim=action_dim,
        obs=obs_config,
        horizon=horizon,
        preset=preset,
        width=width,
        text=text_config_of(text_encoder),
    )
    return policy_from_config(config, text_encoder)


def match_width(name: str, budget: int, build, lo: int = 8, hi: int = 2048, step: int = 8) -> int:
    """Smallest multiple of ``step`` whose trainable count reaches ``budget`` (bisection)."""

    def count(w: int) -> int:
        return count_trainable(build(name, w))

    lo, hi = lo // step, hi // step
    while lo < hi:
        mid = (lo + hi) // 2
        if count(mid * step) < budget:
            lo = mid + 1
        else:
            hi = mid
    best = lo * step
    below = max(step, best - step)
    return below if abs(count(below) - budget) < abs(count(best) - budget) else best


def _obs(obs: str) -> tuple[ObsEncoderConfig, int]:
    """The observation config and action width of a benchmark name."""
    from disc_modules.presets import libero_obs_config, metaworld_obs_config

    if obs in ("metaworld_state", "state"):
        return metaworld_obs_config(), 4
    if obs == "shared_scene_state":
        return metaworld_obs_config(state_dim=SHARED_SCENE_STATE_DIM), 4
    if obs == "libero":
        return libero_obs_config(), 7
    raise ValueError(f"obs must be one of {', '.join(OBS_LAYOUTS)}; got {obs!r}.")


#: observation layouts the sizes can be counted with (``"state"`` = ``"metaworld_state"``)
OBS_LAYOUTS = ("metaworld_state", "state", "shared_scene_state", "libero")


def matched_sizes(
    preset: str = "cpu", obs: str = "metaworld_state", text_encoder: FrozenTextEncoder | None = None
) -> dict[str, tuple[int | None, int]]:
    """``{policy: (width, trainable params)}`` with every baseline's width matched to DISC's count.

    Args:
        preset: the DISC preset whose trainable count is the budget.
        obs: ``"metaworld_state"`` (39-dim state, 4-dim action; ``"state"`` is the same),
            ``"shared_scene_state"`` (59-dim state) or ``"libero"`` (two cameras + proprio,
            7-dim action).
        text_encoder: reused if given (loading MiniLM takes a second).

    Returns:
        A new dict on every call. Without ``text_encoder`` (the packaged MiniLM) the
        sizes are computed once per ``(preset, obs)`` in this process: matching every
        baseline's width builds each policy a few dozen times (~20 s on 2 cores).
    """
    if text_encoder is None:
        return dict(_default_matched_sizes(preset, obs))
    return _matched_sizes(preset, obs, text_encoder)


@functools.cache
def _default_matched_sizes(preset: str, obs: str) -> dict[str, tuple[int | None, int]]:
    """:func:`matched_sizes` with the packaged text encoder (cached; callers copy it)."""
    return _matched_sizes(preset, obs, FrozenTextEncoder.from_config())


def _matched_sizes(
    preset: str, obs: str, text: FrozenTextEncoder
) -> dict[str, tuple[int | None, int]]:
    obs_config, action_dim = _obs(obs)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")

        def build(name, width=None):
            return build_policy(
                name, text, dataclasses.replace(obs_config), action_dim, 8, preset, width
            )

        disc = count_trainable(build("disc"))
        sizes: dict[str, tuple[int | None, int]] = {"disc": (None, disc)}
        for name in POLICIES[1:]:
            w = match_width(
                name, disc, build, lo=4 if name == "hypogen" else 8, step=4 if name != "octo" else 8
            )
            sizes[name] = (w, count_trainable(build(name, w)))
    return sizes


def policy_size(
    name: str,
    width: int | None,
    preset: str = "cpu",
    obs: str = "metaworld_state",
    text_encoder: FrozenTextEncoder | None = None,
) -> int:
    """Trainable parameters of policy ``name`` at size knob ``width`` (``None``: its default)."""
    text = text_encoder or FrozenTextEncoder.from_config()
    obs_config, action_dim = _obs(obs)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return count_trainable(build_policy(name, text, obs_config, action_dim, 8, preset, width))


def main() -> None:  # pragma: no cover - CLI
    parser = argparse.ArgumentParser(
        description="Trainable parameters of every policy, matched to DISC."
    )
    parser.add_argument(
        "--preset", default="cpu", choices=sorted(PRESETS), help="DISC preset (default: cpu)"
    )
    parser.add_argument(
        "--obs",
        default="state",
        choices=list(OBS_LAYOUTS),
        help="observation layout the sizes are counted with: state (Meta-World, 39 values; "
        "metaworld_state is the same), shared_scene_state (59), libero (2 cameras + proprio)",
    )
    args = parser.parse_args()
    text = FrozenTextEncoder.from_config()
    sizes = matched_sizes(args.preset, args.obs, text)
    disc = sizes["disc"][1]
    print(f"| policy | {'/'.join(SIZE_KNOBS.values())} | trainable params | vs DISC |")
    print("|---|---|---|---|")
    for name, (w, n) in sizes.items():
        knob = "default" if w is None else f"{SIZE_KNOBS[name]}={w}"
        print(f"| {name} | {knob} | {n:,} | {n / disc:.2f} |")
    lora_budgets(args.preset, args.obs, sizes, text)


def lora_budgets(
    preset: str, obs: str, sizes: dict[str, tuple[int | None, int]], text: FrozenTextEncoder
) -> None:  # pragma: no cover - CLI
    """Print the LoRA rank of each entangled baseline (at its ``sizes`` width) matched to DISC's target."""
    from disc_modules.baselines.lora import LoRAConfig, add_lora

    obs_config, action_dim = _obs(obs)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        target = build_policy("disc", text, obs_config, action_dim, 8, preset).spec.num_params
        print(f"\nLoRA adapters matched to DISC's generated target ({target:,} params per task):")
        print("| policy | rank | trainable (adapters) | vs target |")
        print("|---|---|---|---|")
        for name in ("film", "octo", "dp"):
            policy = build_policy(
                name, text, dataclasses.replace(obs_config), action_dim, 8, preset, sizes[name][0]
            )
            report = add_lora(policy, LoRAConfig(budget=target))
            print(
                f"| {name} | {report.rank} | {report.trainable:,} | {report.trainable / target:.2f} |"
            )


if __name__ == "__main__":  # pragma: no cover
    main()
