"""Policy files of earlier revisions (format 1): the core refuses them by name, the
experiment side's one migration loads and converts them (disc_modules/experiments/migrate.py).

``tests/data/format1/`` holds files written by the code of commit 0a611ad (the last
revision that wrote format 1), with the action chunks that code's loader gave on a fixed
input, so these tests pin what the old code computed (to float tolerance: attention kernels
reorder sums with the thread count), not what the new code says.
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

DATA = Path(__file__).parent / "data" / "format1"
NAMES = ("disc", "film", "octo")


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
def test_the_core_refuses_an_earlier_file_naming_the_migration(name):
    with pytest.raises(EarlierFormatError, match="disc_modules.experiments.migrate"):
        load_policy(DATA / f"{name}.safetensors")


@pytest.mark.parametrize("name", NAMES)
def test_an_earlier_file_loads_with_what_the_old_code_computed(name):
    expected = load_file(DATA / "expected_chunks.safetensors")[name]
    policy = load_any_policy(DATA / f"{name}.safetensors")
    torch.testing.assert_close(_chunk(policy), expected, rtol=1e-5, atol=1e-6)
    assert policy.policy_config.policy == name  # it carries the config it migrated to


def test_the_earlier_record_is_read_with_its_own_fields():
    build = read_any_build(DATA / "disc.safetensors")
    assert (build["format"], build["preset"], build["paraphrases"]) == (1, "cpu", "train")
    assert hyper_setting(build, "num_steps") == 0 and hyper_setting(build, "share_steps", 9) == 9
    octo = read_any_build(DATA / "octo.safetensors")
    assert octo["policy_revision"] == 2 and octo["width"] == 16


@pytest.mark.parametrize("name", NAMES)
def test_conversion_keeps_tensors_and_labels(name, tmp_path):
    old, new = DATA / f"{name}.safetensors", tmp_path / "new.safetensors"
    convert_policy_file(old, new)
    build, earlier = read_build(new), read_any_build(old)
    assert build["format"] == 2
    for label in ("preset", "width", "instruction_style", "paraphrases", "train_seed"):
        assert build.get(label) == earlier.get(label), label
    assert hyper_setting(build, "num_steps") == (0 if name == "disc" else None)
    torch.testing.assert_close(load_file(new), load_file(old), rtol=0, atol=0)  # same tensors
    expected = load_file(DATA / "expected_chunks.safetensors")[name]
    torch.testing.assert_close(_chunk(load_policy(new)), expected, rtol=1e-5, atol=1e-6)
    with pytest.raises(FileExistsError, match="--overwrite"):
        convert_policy_file(old, new)
    with pytest.raises(PolicyFileError, match="already of the current format"):
        convert_policy_file(new, tmp_path / "again.safetensors")


def _edited(tmp_path, change) -> Path:
    path = tmp_path / "edited.safetensors"
    shutil.copy(DATA / "disc.safetensors", path)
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
def test_a_bad_earlier_record_is_refused_by_name(tmp_path, change, message):
    with pytest.raises(PolicyFileError, match=message):
        load_any_policy(_edited(tmp_path, change))


def test_an_earlier_file_whose_tensors_do_not_fit_is_refused(tmp_path):
    path = _edited(tmp_path, lambda r: r["hyper_overrides"].update(d_model=24))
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


def test_the_core_loaders_name_the_migration_for_an_earlier_file():
    from disc_modules import DISCPolicy, load_pretrained

    for load in (load_pretrained, DISCPolicy.from_pretrained):
        with pytest.raises(EarlierFormatError, match="python -m disc_modules.experiments.migrate"):
            load(DATA / "disc.safetensors")
