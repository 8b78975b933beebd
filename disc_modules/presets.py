"""Named configurations: ``paper`` (the authors' sizes, for a GPU), ``cpu`` (a laptop) and
``cpu_g4`` (``cpu`` at the same trainable size with four parameter rows per token)."""

from __future__ import annotations

from dataclasses import dataclass

from disc_modules.augment import AugmentConfig
from disc_modules.configuration import PRESET_NAMES, preset_sizes
from disc_modules.hyper.policy import HyperConfig
from disc_modules.keys import IMAGE_KEY, STATE_KEY, WRIST_IMAGE_KEY
from disc_modules.language import FrozenTextEncoder
from disc_modules.policy import DISCPolicy, TargetMLPConfig
from disc_modules.vision import ObsEncoderConfig

__all__ = [
    "Preset",
    "PRESETS",
    "resolve_preset",
    "default_num_steps",
    "RECORDED_DEFAULT_NUM_STEPS",
    "runner_device",
    "build_disc_policy",
    "libero_obs_config",
    "metaworld_obs_config",
    "SHARED_SCENE_STATE_DIM",
]


@dataclass(frozen=True)
class Preset:
    """Sizes of the hypernetwork and of the generated target.

    Attributes:
        hyper: hypernetwork settings (``task_dim`` is taken from the text encoder).
        target: generated MLP settings.

    Examples:
        >>> from disc_modules.configuration import TargetMLPConfig
        >>> from disc_modules.hyper import HyperConfig
        >>> from disc_modules.presets import PRESETS, Preset
        >>> cpu_g4 = PRESETS["cpu_g4"]
        >>> cpu_g4.hyper.d_model, cpu_g4.hyper.rows_per_token, cpu_g4.target
        (60, 4, TargetMLPConfig(hidden=256, depth=4, activation='relu'))
        >>> tiny = Preset(  # build_disc_policy(tiny, text_encoder, obs_config, 4) builds it
        ...     HyperConfig(d_model=16, num_heads=2, win_layers=1),
        ...     TargetMLPConfig(hidden=16, depth=2),
        ... )
        >>> tiny.hyper.num_steps, tiny.hyper.step_gate  # HyperConfig's defaults for the rest
        (1, 'sigmoid')
    """

    hyper: HyperConfig
    target: TargetMLPConfig


#: The named sizes, derived from :mod:`disc_modules.configuration` (where each preset is
#: defined and explained); :meth:`disc_modules.configuration.DISCConfig.from_preset` gives
#: the whole config of one.
PRESETS: dict[str, Preset] = {name: Preset(*preset_sizes(name)) for name in PRESET_NAMES}


def resolve_preset(preset: str, on_cuda: bool, cpu_default: str = "cpu_g4") -> str:
    """The preset a recipe's ``--preset`` names: ``auto`` is ``paper`` on CUDA, else
    ``cpu_default`` (``cpu_g4`` unless a recipe asks for another). Recipes record this
    resolved name, so a comparison can tell which sizes a run had; why each recipe's
    CPU default is what it is sits beside its ``Args.cpu_preset``.

    Raises:
        ValueError: ``preset`` is neither ``auto`` nor a key of :data:`PRESETS`.
    """
    if preset == "auto":
        return "paper" if on_cuda else cpu_default
    if preset not in PRESETS:
        raise ValueError(f"Unknown preset {preset!r}; choose auto or one of {list(PRESETS)}.")
    return preset


#: what a results record with no refinement-step count (``num_steps: None``) ran: every
#: preset's own T = 1, the default of every entry point until the recipes began to record
#: the resolved count (:func:`default_num_steps`)
RECORDED_DEFAULT_NUM_STEPS = 1


def default_num_steps(preset: str) -> int:
    """The refinement steps T a training entry point uses when none is given: 0 (WIN only)
    at the CPU presets, the preset's own (T = 1, the authors') at ``paper``.

    The one rule of every entry point (``bc_metaworld``, ``bc_shared_scene``,
    ``bc_libero``, ``benchmarks/throughput.py``, the LeRobot plugin). Measured at equal
    training minutes on this 2-core CPU, 3 seeds each: on ML45 (state, ``cpu_g4``) WIN
    only at 30,000 steps is level with T = 1 at 20,000 (+0.5 [-0.1, +1.2] points) in 0.29x
    the training minutes (20.6 against 71.0 min); on the shared scene (``cpu``) WIN only
    at 9,000 steps beats T = 1 at 3,000 by +23.7 points (docs/architecture/refinement.md,
    docs/shared_scene/win_only.md). The preset
    definitions keep T = 1 (:data:`PRESETS`), so a preset still names the authors' model
    and its trainable count, which the baselines' widths are matched to.

    Raises:
        ValueError: ``preset`` is not a key of :data:`PRESETS`.

    Examples:
        >>> from disc_modules.presets import default_num_steps
        >>> default_num_steps("cpu_g4"), default_num_steps("cpu"), default_num_steps("paper")
        (0, 0, 1)
    """
    if preset not in PRESETS:
        raise ValueError(f"Unknown preset {preset!r}; choose one of {sorted(PRESETS)}.")
    return PRESETS[preset].hyper.num_steps if preset == "paper" else 0


def runner_device(preset: str) -> str:
    """The ``--device`` a runner (comparison, paraphrase grid, ablation) gives each recipe
    run of ``preset``: ``auto`` for ``paper`` (CUDA where there is one), ``cpu`` for the CPU
    presets, so a CPU-preset run computes the same on a GPU machine as on the laptop CPU it
    is sized for, and its records stay comparable with the committed ones.

    Raises:
        ValueError: ``preset`` is not a key of :data:`PRESETS`.
    """
    if preset not in PRESETS:
        raise ValueError(f"Unknown preset {preset!r}; choose one of {sorted(PRESETS)}.")
    return "auto" if preset == "paper" else "cpu"


def libero_obs_config(
    pretrained_weights: str | None = None, augment: bool = True
) -> ObsEncoderConfig:
    """Agentview + eye-in-hand ResNet-18 (512 each) + proprio 8 -> 256: 1280 features.

    ``augment``: random resized crop + colour jitter in training (the paper's).
    """
    return ObsEncoderConfig(
        image_keys=(IMAGE_KEY, WRIST_IMAGE_KEY),
        state_key=STATE_KEY,
        state_dim=8,
        state_proj_dim=256,
        pretrained_weights=pretrained_weights,
        augment=AugmentConfig() if augment else None,
    )


#: the state width of the shared scene (:data:`disc_modules.envs.shared_scene.STATE_DIM`,
#: which the environment defines; a copy here so the core needs no environment code)
SHARED_SCENE_STATE_DIM = 59


def metaworld_obs_config(
    pixels: bool = False, pretrained_weights: str | None = None, state_dim: int = 39
) -> ObsEncoderConfig:
    """Meta-World: the state (normalised, passed through), or one camera + the state.

    ``state_dim``: 39 on Meta-World, 59 in the shared scene (:data:`SHARED_SCENE_STATE_DIM`).
    """
    if pixels:
        return ObsEncoderConfig(
            image_keys=(IMAGE_KEY,),
            state_key=STATE_KEY,
            state_dim=state_dim,
            state_proj_dim=256,
            pretrained_weights=pretrained_weights,
        )
    return ObsEncoderConfig(image_keys=(), state_key=STATE_KEY, state_dim=state_dim)


def build_disc_policy(
    preset: str | Preset,
    text_encoder: FrozenTextEncoder,
    obs_config: ObsEncoderConfig,
    action_dim: int,
    horizon: int = 8,
    **hyper_overrides,
) -> DISCPolicy:
    """A :class:`DISCPolicy` of the named preset.

    Args:
        preset: a key of :data:`PRESETS` (``"paper"``, ``"cpu"``, ``"cpu_g4"``) or a
            :class:`Preset`.
        text_encoder: the frozen text encoder.
        obs_config: the observation encoder settings.
        action_dim: A, the action width.
        horizon: H, the action chunk length.
        **hyper_overrides: :class:`HyperConfig` fields to change (e.g. ``num_steps=3``).
    """
    if isinstance(preset, str):
        if preset not in PRESETS:
            raise ValueError(f"Unknown preset {preset!r}; choose one of {sorted(PRESETS)}.")
        preset = PRESETS[preset]
    hyper = HyperConfig(**{**preset.hyper.__dict__, **hyper_overrides})
    return DISCPolicy.build(text_encoder, obs_config, action_dim, horizon, preset.target, hyper)


def _print_sizes() -> None:  # pragma: no cover - documentation helper
    import warnings

    from disc_modules.language import FrozenTextEncoder

    text = FrozenTextEncoder.from_config()
    rows = [
        ("paper", libero_obs_config(), 7),
        ("cpu", metaworld_obs_config(), 4),
        ("cpu_g4", metaworld_obs_config(), 4),
    ]
    print(
        "| preset | target | generated params / task | hypernetwork params (T = 1) | "
        "obs encoder params | recipes' default T | hypernetwork params at it |"
    )
    print("|---|---|---|---|---|---|---|")
    for name, obs, action_dim in rows:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            policy = build_disc_policy(name, text, obs, action_dim)
            steps = default_num_steps(name)
            default = build_disc_policy(name, text, obs, action_dim, num_steps=steps)
        hyper = sum(p.numel() for p in policy.hyper.parameters())
        enc = sum(p.numel() for p in policy.obs_encoder.parameters())
        at_default = sum(p.numel() for p in default.hyper.parameters())
        print(
            f"| `{name}` | {policy.spec!r} | {policy.spec.num_params:,} | {hyper:,} | {enc:,} "
            f"| {steps} | {at_default:,} |"
        )


if __name__ == "__main__":  # pragma: no cover
    import argparse

    argparse.ArgumentParser(
        description="Print the sizes of the DISC presets (generated parameters per task, "
        "hypernetwork and observation-encoder parameters) and the refinement steps T the "
        "training entry points default to at each (0 = WIN only). No options."
    ).parse_args()
    _print_sizes()
