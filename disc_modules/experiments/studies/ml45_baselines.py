"""The baselines of the ML45 studies, each at its size knob matched to the trainable count
of DISC at the ``cpu`` preset (``python -m disc_modules.policies``; ``tests/test_study.py``
checks them), Diffusion Policy sampled with 10 DDIM steps: one place for every ML45 study.
"""

from __future__ import annotations

__all__ = ["ML45_BASELINES"]

#: policy -> the settings that define it
ML45_BASELINES = {
    "film": {"policy": "film", "width": 272},
    "hyperzero": {"policy": "hyperzero", "width": 36},
    "hypogen": {"policy": "hypogen", "width": 64},
    "octo": {"policy": "octo", "width": 104},
    "dp": {"policy": "dp", "width": 28, "dp_inference_steps": 10},
}
