"""Hostile or careless input: no code runs from files, nothing is overwritten or lost.

Each test builds its bad input itself. Data-store and import cases are in
``test_reliability_data.py``.
"""

import importlib.util
import json
import os
import shutil
import signal
import subprocess
import sys
import warnings
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file, save_file
from tensordict import NonTensorData, TensorDict

from disc_modules.guards import (
    UnsafeFileError,
    UsageError,
    atomic_write_text,
    check_results_path,
    check_run_settings,
)
from disc_modules.io import PolicyFileError, load_policy, read_build, save_policy
from disc_modules.keys import INSTRUCTION_KEY, PARAMS_KEY, STATE_KEY, TASK_TOKENS_KEY
from disc_modules.presets import build_disc_policy, metaworld_obs_config
from tests.conftest import task_batch
from tests.test_train import make_trainer

ROOT = Path(__file__).resolve().parent.parent


class _RunsCode:
    """Unpickling this touches ``path``: stands in for any code a hostile file carries."""

    def __init__(self, path):
        self.path = str(path)

    def __reduce__(self):
        return (Path.touch, (Path(self.path),))


# ------------------------------------------------------------------ checkpoints
def test_checkpoint_holding_a_pickle_is_refused_before_it_is_read(text_encoder, tmp_path):
    make_trainer(text_encoder, tmp_path / "run", steps=2).train()
    component = tmp_path / "run" / "checkpoints" / "last" / "components" / "0002-progress"
    shutil.rmtree(component / "state")
    marker = tmp_path / "code_ran"
    import tensordict

    tensordict.save(TensorDict({"step": NonTensorData(_RunsCode(marker))}, []), component / "state")
    with pytest.raises(UnsafeFileError, match="other.pickle"):
        make_trainer(text_encoder, tmp_path / "run", steps=4).train()
    assert not marker.exists()


def test_save_killed_between_renames_recovers_the_backup(text_encoder, tmp_path):
    make_trainer(text_encoder, tmp_path / "run", steps=3).train()
    ckpt = tmp_path / "run" / "checkpoints"
    # what a kill inside Checkpoint.save leaves: the old checkpoint moved aside, a stage dir
    os.replace(ckpt / "last", ckpt / ".last.backup-0123")
    (ckpt / ".last.stage-4567").mkdir()
    resumed = make_trainer(text_encoder, tmp_path / "run", steps=5)
    assert resumed.train()["resumed"]
    assert sorted(p.name for p in ckpt.iterdir()) == ["last"]


_SIGTERM_CHILD = """
import sys, time
import torch
torch.set_num_threads(1)  # as the test process (conftest): same reduction order
sys.path.insert(0, {root!r})
from disc_modules.language import FrozenTextEncoder
from tests.test_train import make_trainer
trainer = make_trainer(FrozenTextEncoder.from_config(), {out!r}, steps=60)
step = trainer.train_step
def slow_step(batch):
    if trainer.progress.step == 3:
        print("ready", flush=True)
    time.sleep(0.05)
    return step(batch)
trainer.train_step = slow_step
try:
    trainer.train()
except KeyboardInterrupt:
    sys.exit(143 if trainer.stop_signal == "SIGTERM" else 130)
"""


@pytest.mark.slow
def test_sigterm_writes_a_checkpoint_that_resumes_exactly(text_encoder, tmp_path):
    out = tmp_path / "preempted"
    script = _SIGTERM_CHILD.format(root=str(ROOT), out=str(out))
    child = subprocess.Popen(
        [sys.executable, "-c", script], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    try:
        for line in child.stdout:  # log lines may come first
            if line.strip() == "ready":
                break
        else:
            pytest.fail(child.stderr.read()[-2000:])
        child.send_signal(signal.SIGTERM)
        assert child.wait(timeout=120) == 143, child.stderr.read()[-2000:]
    finally:
        child.kill()
    progress = out / "checkpoints" / "last" / "components" / "0002-progress" / "state.json"
    saved = {k["value"]: v["value"] for k, v in json.loads(progress.read_text())["items"]}
    stopped_at = saved["step"]
    assert 3 <= stopped_at < 60
    assert saved["seconds"] > 0 and saved["complete"] is True
    resumed = make_trainer(text_encoder, out, steps=60)
    stats = resumed.train()
    assert stats["resumed"] and stats["train_loop_complete"]
    # the reported time spans both processes: the first one's seconds are carried over
    assert stats["train_loop_seconds"] > saved["seconds"]
    straight = make_trainer(text_encoder, tmp_path / "straight", steps=60)
    straight.train()
    for key, value in straight.policy.state_dict().items():
        torch.testing.assert_close(resumed.policy.state_dict()[key], value, rtol=0, atol=0)


# ------------------------------------------------------------------ policy files
#: the "cpu" preset made small (a policy file records the config it was built from)
_SMALL = {"d_model": 16, "num_heads": 2, "win_layers": 1, "num_steps": 1}
_LABELS = {"preset": "cpu", "train_seed": 0}


def _tiny_policy(text_encoder):
    return build_disc_policy("cpu", text_encoder, metaworld_obs_config(), 4, 2, **_SMALL)


def _saved(encoder, tmp_path, **record_changes):
    """A tiny DISC policy file, its record edited by ``record_changes``
    (``a__b__c=v`` sets ``record[a][b][c]``)."""
    policy = _tiny_policy(encoder)
    path = save_policy(policy, tmp_path / "p.safetensors", _LABELS)
    if record_changes:
        from safetensors import safe_open

        with safe_open(str(path), "pt") as f:
            record = json.loads(f.metadata()["disc_build"])
        for dotted, value in record_changes.items():
            *nodes, leaf = dotted.split("__")
            node = record
            for name in nodes:
                node = node[name]
            node[leaf] = value
        save_file(load_file(str(path)), str(path), metadata={"disc_build": json.dumps(record)})
    return policy, path


def test_policy_file_round_trip_is_exact(text_encoder, tmp_path):
    policy, path = _saved(text_encoder, tmp_path)
    again = load_policy(path, text_encoder)
    for key, value in policy.state_dict().items():
        assert torch.equal(again.state_dict()[key], value), key
    assert again.config == policy.config and read_build(path)["train_seed"] == 0


def test_a_policy_whose_refinement_steps_share_blocks_round_trips(text_encoder, tmp_path):
    """`--share-steps` ties every step's blocks to step 0's: the file stores each tied tensor
    once, and loading it must neither call the others missing nor untie them."""
    shared = {**_SMALL, "num_steps": 3, "share_steps": True, "step_gate": "exp"}
    policy = build_disc_policy("cpu", text_encoder, metaworld_obs_config(), 4, 2, **shared)
    path = save_policy(policy, tmp_path / "shared.safetensors", _LABELS)
    again = load_policy(path, text_encoder)
    for key, value in policy.state_dict().items():
        assert torch.equal(again.state_dict()[key], value), key
    steps = again.hyper.steps
    assert steps[2].forward_sim is steps[0].forward_sim  # still one set of blocks


def test_crafted_sizes_are_refused_before_anything_is_allocated(
    text_encoder, tmp_path, monkeypatch
):
    import disc_modules.io as io

    built_on = []
    real_build = io.build_from_record

    def spy(build, text):
        built_on.append(torch.empty(0).device.type)  # the default device of this build
        return real_build(build, text)

    monkeypatch.setattr(io, "build_from_record", spy)
    _, path = _saved(text_encoder, tmp_path, config__hyper__d_model=4096)
    with pytest.raises(PolicyFileError, match="do not fit"):
        load_policy(path, text_encoder)
    assert built_on == ["meta"]  # only the shape-checking skeleton was built
    _, path = _saved(text_encoder, tmp_path, config__hyper__d_model=10**9)
    with pytest.raises(PolicyFileError, match=r"recorded config: hyper\.d_model: .* out of range"):
        load_policy(path, text_encoder)
    _, path = _saved(text_encoder, tmp_path, config__hyper__evil=1)
    with pytest.raises(PolicyFileError, match="evil"):
        load_policy(path, text_encoder)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"format": 3}, "format 3; this library reads format 2"),
        ({"surprise": 1}, r"unknown record entries \['surprise'\]"),
        ({"policy": "film"}, "describes a 'disc' policy, the file a 'film' one"),
        ({"policy_revision": 0}, "policy_revision must be a positive integer"),
        ({"labels__action_dim": 3}, "label 'action_dim' is reserved"),
        ({"labels__note": {"nested": 1}}, "label 'note' must be a number"),
    ],
)
def test_a_record_outside_the_schema_is_refused_by_name(text_encoder, tmp_path, change, message):
    _, path = _saved(text_encoder, tmp_path, **change)
    with pytest.raises(PolicyFileError, match=message):
        read_build(path)


def test_labels_that_would_shadow_the_config_are_refused_when_saving(text_encoder, tmp_path):
    with pytest.raises(PolicyFileError, match="label 'horizon' is reserved"):
        save_policy(_tiny_policy(text_encoder), tmp_path / "p.safetensors", {"horizon": 4})
    assert not (tmp_path / "p.safetensors").exists()


def test_paths_inside_a_policy_file_are_never_opened(text_encoder, tmp_path):
    missing = tmp_path / "not_here" / "resnet.pth"
    _, path = _saved(text_encoder, tmp_path, config__obs__pretrained_weights=str(missing))
    load_policy(path, text_encoder)  # the recorded weights path is ignored, not opened
    _, path = _saved(text_encoder, tmp_path, config__text__model=str(tmp_path / "some_encoder"))
    with pytest.raises(PolicyFileError, match="never opened"):
        load_policy(path)  # no encoder given: the recorded path is not followed


def test_another_text_encoder_than_the_trained_one_is_an_error(text_encoder, tmp_path):
    fingerprint = dict(text_encoder.fingerprint, weights_sha256="0" * 64)
    _, path = _saved(text_encoder, tmp_path, text_encoder=fingerprint)
    with pytest.raises(PolicyFileError, match="another text encoder"):
        load_policy(path, text_encoder)


# ------------------------------------------------------------------ results and runs
def test_atomic_write_keeps_the_old_file_when_writing_fails(tmp_path, monkeypatch):
    target = atomic_write_text(tmp_path / "r.json", "old")

    def crash(*_):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", crash)
    with pytest.raises(OSError, match="disk full"):
        atomic_write_text(target, "new")
    assert target.read_text() == "old" and [p.name for p in tmp_path.iterdir()] == ["r.json"]
    umask = os.umask(0)
    os.umask(umask)
    assert target.stat().st_mode & 0o777 == 0o666 & ~umask  # as open() makes it, not 0600


def test_existing_results_are_not_replaced_without_overwrite(tmp_path):
    (tmp_path / "r.json").write_text("{}")
    with pytest.raises(UsageError, match="--overwrite"):
        check_results_path(tmp_path / "r.json", overwrite=False)
    check_results_path(tmp_path / "r.json", overwrite=True)
    with pytest.raises(UsageError, match="is a file"):
        check_results_path(tmp_path / "r.json" / "sub.json", overwrite=False)


def test_run_directory_resumes_only_with_its_own_settings(tmp_path):
    check_run_settings(tmp_path, {"seed": 0, "lr": 1e-3, "tasks": ["a", "b"]})
    check_run_settings(tmp_path, {"seed": 0, "lr": 1e-3, "tasks": ("a", "b")})  # same
    with pytest.raises(UsageError, match=r"seed: 0 -> 1.*tasks"):
        check_run_settings(tmp_path, {"seed": 1, "lr": 1e-3, "tasks": ["a"]})
    legacy = tmp_path / "legacy"
    (legacy / "checkpoints").mkdir(parents=True)
    with pytest.raises(UsageError, match="cannot be checked"):
        check_run_settings(legacy, {"seed": 0})
    # a setting added after the run started: resumable at its default, not otherwise
    check_run_settings(tmp_path, {"seed": 0, "lr": 1e-3, "tasks": ["a", "b"], "size": 128},
                       defaults={"size": 128})  # fmt: skip
    with pytest.raises(UsageError, match=r"size: 128 -> 32"):
        check_run_settings(tmp_path, {"seed": 0, "lr": 1e-3, "tasks": ["a", "b"], "size": 32},
                           defaults={"size": 128})  # fmt: skip


def _recipe():
    """``recipes/bc_metaworld.py`` as a module (its checks run in this process: cheap)."""
    if "_bc_metaworld" not in sys.modules:
        spec = importlib.util.spec_from_file_location(
            "_bc_metaworld", ROOT / "recipes" / "bc_metaworld.py"
        )
        module = sys.modules["_bc_metaworld"] = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
    return sys.modules["_bc_metaworld"]


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--steps", "0"], "--steps must be >= 1"),
        (["--demos", "0"], "--demos must be >= 1"),
        (["--batch-size", "-4"], "--batch-size must be >= 1"),
        (["--tasks"], "--tasks is empty"),
        (["--tasks", "drawer-open", "drawer-open"], "more than once"),
        (["--tasks", "drawer-opn"], "Unknown Meta-World tasks"),
        (["--data-dir", "{file}"], "is a file"),
        (["--out-dir", "{file}/run"], "--out-dir"),
        (["--eval-only"], "needs --checkpoint"),
        (["--checkpoint-every", "0"], "--checkpoint-every"),
    ],
)
def test_recipe_rejects_bad_arguments_before_any_work(argv, message, tmp_path, capsys):
    (tmp_path / "f").write_text("")
    argv = [a.replace("{file}", str(tmp_path / "f")) for a in argv]
    argv += ["--results", str(tmp_path / "res.json")] if "--results" not in argv else []
    with pytest.raises(SystemExit, match=message):
        _recipe().main([*argv, "--no-progress"])


def test_default_results_never_touch_the_committed_results(text_encoder, tmp_path):
    recipe = _recipe()
    _, ckpt = _saved(text_encoder, tmp_path)
    args = recipe.parse_dataclass(recipe.Args, ["--eval-only", "--checkpoint", str(ckpt)])
    assert recipe.results_path(args) == Path(args.out_dir) / "results.json"
    args = recipe.parse_dataclass(recipe.Args, ["--tasks", "drawer-open"])
    assert recipe.results_path(args) == Path(args.out_dir) / "results.json"
    args = recipe.parse_dataclass(recipe.Args, [])  # the full training run too
    assert recipe.results_path(args) == Path(args.out_dir) / "results.json"
    headline = tmp_path / "headline.json"
    headline.write_text("{}")
    with pytest.raises(SystemExit, match="--overwrite"):
        recipe.main(["--eval-only", "--checkpoint", str(ckpt), "--results", str(headline)])
    assert headline.read_text() == "{}"


def test_eval_only_labels_come_from_the_checkpoint(text_encoder, tmp_path):
    recipe = _recipe()
    _, ckpt = _saved(text_encoder, tmp_path, labels__instruction_style="name")
    out = str(tmp_path / "r.json")
    with pytest.raises(SystemExit, match="contradicts the checkpoint"):
        recipe.main(
            ["--eval-only", "--checkpoint", str(ckpt), "--policy", "film", "--results", out]
        )
    args = recipe.parse_dataclass(recipe.Args, ["--eval-only", "--checkpoint", str(ckpt)])
    recipe.check_args(args, ["--eval-only", "--checkpoint", str(ckpt)])
    assert (args.policy, args.instruction_style) == ("disc", "name")


def test_seed_fixes_the_initial_weights(text_encoder):
    recipe = _recipe()

    def weights(seed):
        args = recipe.parse_dataclass(recipe.Args, ["--seed", str(seed), "--preset", "cpu"])
        torch.manual_seed(1234)  # whatever ran before must not matter
        policy, _ = recipe.make_policy(args, text_encoder, torch.device("cpu"))
        return torch.cat([p.detach().flatten() for p in policy.parameters()])

    assert torch.equal(weights(3), weights(3))
    assert not torch.equal(weights(3), weights(4))


# ------------------------------------------------------------------ inputs the model misreads
def test_long_and_unreadable_instructions_warn_once(text_encoder):
    long = "open the drawer " * 12 + "then close it"
    with pytest.warns(UserWarning, match="the text encoder reads"):
        text_encoder.encode([long])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        text_encoder.encode([long])  # cached: no second warning
    with pytest.warns(UserWarning, match="unknown"):
        text_encoder.encode(["უჯრა გახსენი"])  # Georgian: outside the MiniLM vocabulary


def test_nan_observation_is_an_error_naming_the_key(text_encoder):
    policy = _tiny_policy(text_encoder).eval()
    state = torch.randn(2, 39)
    state[1, 5] = float("nan")
    td = TensorDict({INSTRUCTION_KEY: ["open the drawer"] * 2, STATE_KEY: state}, [2])
    with pytest.raises(ValueError, match=r"observation.*state.*NaN"):
        policy(td)


def test_masked_text_positions_cannot_leak_into_the_parameters(text_encoder):
    policy = _tiny_policy(text_encoder).eval()
    td = task_batch(batch=2, length=6, dim=text_encoder.feature_dim, valid=[4, 6])
    clean = policy.hyper(td.clone()).get(PARAMS_KEY)
    poisoned = td.clone()
    tokens = poisoned.get(TASK_TOKENS_KEY).clone()
    tokens[0, 4:] = float("nan")  # padding of row 0
    poisoned.set(TASK_TOKENS_KEY, tokens)
    out = policy.hyper(poisoned).get(PARAMS_KEY)
    for key, value in clean.items(True, True):
        torch.testing.assert_close(out.get(key), value)
    tokens[1, 0] = float("inf")  # a real token of row 1
    poisoned.set(TASK_TOKENS_KEY, tokens)
    with pytest.raises(ValueError, match="NaN or inf at unmasked"):
        policy.hyper(poisoned)


def test_provenance_names_the_files_that_differed_from_the_commit(monkeypatch):
    import subprocess as sp

    from disc_modules.experiments import provenance as prov

    real_run = sp.run

    def fake_git(cmd, **kwargs):
        if cmd[0] != "git":
            return real_run(cmd, **kwargs)
        out = {"rev-parse": "abc123\n", "diff": "disc_modules/hyper.py\nresults/x.md\n"}
        return sp.CompletedProcess(cmd, 0, stdout=out.get(cmd[3], ""), stderr="")

    monkeypatch.setattr(prov.subprocess, "run", fake_git)
    record = prov.provenance()
    assert record["git_dirty"] is True
    assert record["git_dirty_files"] == ["disc_modules/hyper.py", "results/x.md"]
    line = prov.provenance_line(record)
    assert "commit `abc123` with uncommitted changes to disc_modules/hyper.py, results/x.md" in line
    clean = dict(record, git_dirty=False, git_dirty_files=[])
    assert "uncommitted" not in prov.provenance_line(clean)


def test_provenance_records_a_command_to_retype_in_the_checkout(tmp_path):
    from disc_modules.experiments.provenance import REPO, _invocation

    repo = Path(__file__).resolve().parent.parent
    assert REPO == repo  # commands are written relative to the checkout's root
    cases = {
        # `python -m disc_modules.experiments.stats`: sys.argv[0] is the module's file
        (str(repo / "disc_modules" / "experiments" / "stats.py"), "--runs", "a.json"): [
            "-m", "disc_modules.experiments.stats", "--runs", "a.json"
        ],
        (str(repo / "disc_modules" / "experiments" / "train" / "__main__.py"), "-h"): [
            "-m", "disc_modules.experiments.train", "-h"
        ],
        # a recipe started by absolute path (the comparison runner's children)
        (str(repo / "recipes" / "bc_metaworld.py"), "--seed", "1"): [
            "recipes/bc_metaworld.py", "--seed", "1"
        ],
        ("recipes/bc_metaworld.py",): ["recipes/bc_metaworld.py"],
        (str(tmp_path / "mine.py"), "--x"): [str(tmp_path / "mine.py"), "--x"],
        ("",): [""],
    }  # fmt: skip
    for argv, expected in cases.items():
        assert _invocation(list(argv), repo, cwd=repo) == expected
    # from another directory the other arguments are relative to it: kept as typed
    script = [str(repo / "recipes" / "bc_metaworld.py"), "--results", "r.json"]
    assert _invocation(script, repo, cwd=tmp_path) == script
