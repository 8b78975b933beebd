"""Policy files of earlier revisions (format 1): the core refuses them by name, the
experiment side's one migration loads and converts them (disc_modules/experiments/migrate.py).

``tests/data/format1/expected_chunks.safetensors`` holds the action chunks that the code of
commit 0a611ad (the last revision that wrote format 1) gave for DISC, FiLM and Octo-style
files it wrote, on a fixed input. The tests write the same files again, with the same seeded
construction and the format-1 record that code wrote (the files themselves are not kept in
git: the tree must stay small), so a loaded file must reproduce what the old code computed
(to float tolerance: attention kernels reorder sums with the thread count), not what the
new code says.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file
from tensordict import TensorDict

from disc_modules.experiments.migrate import (
    convert_policy_file,
    hyper_setting,
    load_any_policy,
    read_any_build,
)
from disc_modules.io import EarlierFormatError, PolicyFileError, load_policy, read_build
from disc_modules.keys import ACTION_CHUNK_KEY, INSTRUCTION_KEY, STATE_KEY

EXPECTED = Path(__file__).parent / "data" / "format1" / "expected_chunks.safetensors"
NAMES = ("disc", "film", "octo")


def _write_format_1(name: str, path: Path) -> None:
    """The file 0a611ad's ``save_policy`` wrote for the fixture ``name`` (its seeds, its
    build record, no recorded config: most earlier files have none)."""
    import warnings
    from dataclasses import asdict

    from safetensors.torch import save_model

    from disc_modules.language import FrozenTextEncoder, TextEncoderConfig
    from disc_modules.policies import build_policy
    from disc_modules.presets import build_disc_policy, metaworld_obs_config

    pooling = "mean" if name == "disc" else "tokens"
    text = FrozenTextEncoder.from_config(TextEncoderConfig(pooling=pooling))
    obs = metaworld_obs_config(False)
    torch.manual_seed(0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        if name == "disc":
            overrides = {"d_model": 16, "num_heads": 2, "num_steps": 0, "win_layers": 1}
            policy = build_disc_policy("cpu", text, obs, 4, 8, **overrides)
            build = {"policy": "disc", "preset": "cpu", "width": None,
                     "hyper_overrides": overrides, "paraphrases": "train", "train_seed": 0}  # fmt: skip
        else:
            width = {"film": 16, "octo": 16}[name]
            policy = build_policy(name, text, obs, 4, 8, "cpu", width)
            build = {"policy": name, "preset": "cpu", "width": width, "hyper_overrides": {},
                     "paraphrases": "none", "train_seed": 1}  # fmt: skip
    policy.obs_encoder.set_state_stats(torch.randn(39), torch.rand(39) + 0.5)
    record = {**build, "action_dim": 4, "horizon": 8, "text_model": None,
              "text_pooling": pooling, "instruction_style": "natural",
              "obs_config": asdict(policy.obs_encoder.config)}  # fmt: skip
    if name == "octo":
        record["octo_attention"] = policy.config.attention
    record["policy_revision"] = 2 if name == "octo" else 1
    record["text_encoder"] = text.fingerprint
    save_model(policy, str(path), metadata={"disc_build": json.dumps(record)})


@pytest.fixture(scope="module")
def DATA(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("format1")
    for name in NAMES:
        _write_format_1(name, folder / f"{name}.safetensors")
    return folder


def _input() -> TensorDict:
    g = torch.Generator().manual_seed(5)
    return TensorDict(
        {
            INSTRUCTION_KEY: ["open the drawer", "push the puck to the goal"],
            STATE_KEY: torch.randn(2, 39, generator=g),
        },
        [2],
    )


def _chunk(policy) -> torch.Tensor:
    with torch.no_grad():
        return policy.eval()(_input())[ACTION_CHUNK_KEY]


@pytest.mark.parametrize("name", NAMES)
def test_the_core_refuses_an_earlier_file_naming_the_migration(DATA, name):
    with pytest.raises(EarlierFormatError, match="disc_modules.experiments.migrate"):
        load_policy(DATA / f"{name}.safetensors")


@pytest.mark.parametrize("name", NAMES)
def test_an_earlier_file_loads_with_what_the_old_code_computed(DATA, name):
    expected = load_file(EXPECTED)[name]
    policy = load_any_policy(DATA / f"{name}.safetensors")
    torch.testing.assert_close(_chunk(policy), expected, rtol=1e-5, atol=1e-6)
    assert policy.policy_config.policy == name  # it carries the config it migrated to


def test_the_earlier_record_is_read_with_its_own_fields(DATA):
    build = read_any_build(DATA / "disc.safetensors")
    assert (build["format"], build["preset"], build["paraphrases"]) == (1, "cpu", "train")
    assert hyper_setting(build, "num_steps") == 0 and hyper_setting(build, "share_steps", 9) == 9
    octo = read_any_build(DATA / "octo.safetensors")
    assert octo["policy_revision"] == 2 and octo["width"] == 16


@pytest.mark.parametrize("name", NAMES)
def test_conversion_keeps_tensors_and_labels(DATA, name, tmp_path):
    old, new = DATA / f"{name}.safetensors", tmp_path / "new.safetensors"
    convert_policy_file(old, new)
    build, earlier = read_build(new), read_any_build(old)
    assert build["format"] == 2
    for label in ("preset", "width", "instruction_style", "paraphrases", "train_seed"):
        assert build.get(label) == earlier.get(label), label
    assert hyper_setting(build, "num_steps") == (0 if name == "disc" else None)
    torch.testing.assert_close(load_file(new), load_file(old), rtol=0, atol=0)  # same tensors
    expected = load_file(EXPECTED)[name]
    torch.testing.assert_close(_chunk(load_policy(new)), expected, rtol=1e-5, atol=1e-6)
    with pytest.raises(FileExistsError, match="--overwrite"):
        convert_policy_file(old, new)
    with pytest.raises(PolicyFileError, match="already of the current format"):
        convert_policy_file(new, tmp_path / "again.safetensors")


def _edited(data, tmp_path, change) -> Path:
    path = tmp_path / "edited.safetensors"
    shutil.copy(data / "disc.safetensors", path)
    with safe_open(str(path), "pt") as f:
        record = json.loads(f.metadata()["disc_build"])
        tensors = {k: f.get_tensor(k) for k in f.keys()}
    change(record)
    save_file(tensors, path, metadata={"disc_build": json.dumps(record)})
    return path


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda r: r.update(preset="huge"), "unknown preset 'huge'"),
        (lambda r: r.update(surprise=1), r"unknown build settings \['surprise'\]"),
        (lambda r: r["hyper_overrides"].update(depth=3), "names no HyperConfig field"),
        (lambda r: r["hyper_overrides"].update(d_model=1 << 20), "out of range"),
        (lambda r: r.update(text_pooling="max"), "text_pooling must be one of"),
        (lambda r: r.update(train_seed="0"), "train_seed must be an integer"),
    ],
)
def test_a_bad_earlier_record_is_refused_by_name(DATA, tmp_path, change, message):
    with pytest.raises(PolicyFileError, match=message):
        load_any_policy(_edited(DATA, tmp_path, change))


def test_an_earlier_file_whose_tensors_do_not_fit_is_refused(DATA, tmp_path):
    path = _edited(DATA, tmp_path, lambda r: r["hyper_overrides"].update(d_model=24))
    with pytest.raises(PolicyFileError, match="do not fit"):
        load_any_policy(path)


def test_an_octo_file_from_before_block_attention_migrates_to_full_attention(text_encoder):
    from disc_modules.experiments.migrate import config_of_format_1
    from disc_modules.presets import metaworld_obs_config

    build = {"policy": "octo", "preset": "cpu", "width": 16, "action_dim": 4, "horizon": 8,
             "obs_config": metaworld_obs_config().__dict__}  # fmt: skip
    assert config_of_format_1(build, text_encoder).octo.attention == "full"
    block = {**build, "octo_attention": "block_causal"}
    assert config_of_format_1(block, text_encoder).octo.attention == "block_causal"


def test_the_core_loaders_name_the_migration_for_an_earlier_file(DATA):
    from disc_modules import DISCPolicy, load_pretrained

    for load in (load_pretrained, DISCPolicy.from_pretrained):
        with pytest.raises(EarlierFormatError, match="python -m disc_modules.experiments.migrate"):
            load(DATA / "disc.safetensors")
