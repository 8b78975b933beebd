"""LeRobot policy plugin for DISC (``lerobot-train --policy.type=disc``).

LeRobot imports this package at start-up (its plugin discovery imports every
installed distribution named ``lerobot_policy_*``); importing it registers
:class:`DISCConfig` as the policy type ``"disc"``. LeRobot then finds
``DISCPolicy`` in :mod:`.modeling_disc` and ``make_disc_pre_post_processors`` in
:mod:`.processor_disc` by naming convention; both are imported lazily here.
"""

from __future__ import annotations

from .configuration_disc import DISCConfig

__all__ = ["DISCConfig", "DISCPolicy", "make_disc_pre_post_processors"]


def __getattr__(name: str):
    if name == "DISCPolicy":
        from .modeling_disc import DISCPolicy

        return DISCPolicy
    if name == "make_disc_pre_post_processors":
        from .processor_disc import make_disc_pre_post_processors

        return make_disc_pre_post_processors
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
