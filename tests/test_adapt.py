"""Few-shot adaptation (disc_modules.experiments.adapt, recipes/fewshot_metaworld.py)."""

import importlib.util
import json
import os
import subprocess
import sys
import warnings
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from disc_modules.ensemble import TemporalEnsemble
from disc_modules.experiments.adapt import (
    AdaptConfig,
    AdaptedPolicy,
    adapt,
    bc_loss,
    initial_params,
    least_similar_instruction,
    select_demos,
)
from disc_modules.experiments.envs.metaworld import config_seed
from disc_modules.keys import (
    ACTION_CHUNK_KEY,
    ACTION_IS_PAD_KEY,
    ACTION_KEY,
    EPISODE_KEY,
    INSTRUCTION_KEY,
    STATE_KEY,
    TASK_ID_KEY,
)
from disc_modules.policies import build_policy
from disc_modules.presets import build_disc_policy, metaworld_obs_config
from tests.test_train import TINY, toy_data

ROOT = Path(__file__).resolve().parent.parent
INSTRUCTION = "open the drawer"


def tiny_policy(text_encoder):
    torch.manual_seed(0)
    return build_disc_policy(TINY, text_encoder, metaworld_obs_config(), action_dim=4, horizon=2)


def task_demos():
    """Task 0 of the toy data: 4 episodes of 12 transitions, chunks of H = 2."""
    data = toy_data()
    return data[data.get(TASK_ID_KEY) == 0]


def leaves(params: TensorDict) -> dict:
    return dict(params.flatten_keys(".").items())


# ------------------------------------------------------------------ library
def test_adaptation_changes_only_the_target_parameters(text_encoder):
    policy = tiny_policy(text_encoder).train()
    before = {k: v.clone() for k, v in policy.state_dict().items()}
    start = initial_params(policy, INSTRUCTION)
    params = adapt(policy, INSTRUCTION, task_demos(), AdaptConfig(steps=10, eval_at=(), lr=1e-2))
    assert all(p.grad is None for p in policy.parameters())
    after = policy.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before), "a policy weight changed"
    assert policy.training  # its mode is restored too
    assert not params.requires_grad
    changed = [
        not torch.equal(a, b) for a, b in zip(leaves(start).values(), leaves(params).values())
    ]
    assert all(changed), "every generated tensor is fine-tuned"


def test_adaptation_reduces_the_bc_loss_on_the_demos(text_encoder):
    policy = tiny_policy(text_encoder)
    demos = task_demos()
    seen = []

    def on_eval(step, params):
        seen.append((step, bc_loss(policy, params, demos)))

    config = AdaptConfig(steps=50, eval_at=(0, 10, 50), lr=3e-3, batch_size=16)
    params = adapt(policy, INSTRUCTION, demos, config, on_eval)
    assert [s for s, _ in seen] == [0, 10, 50]
    assert seen[0][1] == pytest.approx(bc_loss(policy, initial_params(policy, INSTRUCTION), demos))
    assert seen[-1][1] == pytest.approx(bc_loss(policy, params, demos))
    assert seen[-1][1] < 0.5 * seen[0][1], seen


def test_adaptation_is_deterministic_under_its_seed(text_encoder):
    policy = tiny_policy(text_encoder)
    demos = task_demos()

    def run(seed):
        config = AdaptConfig(steps=5, eval_at=(), lr=1e-2, batch_size=8, shots=2, seed=seed)
        return adapt(policy, INSTRUCTION, demos, config)

    a, b, c = run(0), run(0), run(1)
    assert all(torch.equal(x, y) for x, y in zip(leaves(a).values(), leaves(b).values()))
    assert not torch.equal(a["0", "weight"], c["0", "weight"])


def test_loss_is_the_trainers_bc_loss(text_encoder):
    """``bc_loss`` of the generated parameters equals TorchRL's BCLoss on the policy itself
    (how the trainer builds it: l2 on the chunk, padded steps masked)."""
    from torchrl.objectives import BCLoss

    from disc_modules.experiments.console import BCLOSS_ANNOTATION_WARNING

    policy = tiny_policy(text_encoder).eval()
    demos = task_demos()
    assert demos.get(ACTION_IS_PAD_KEY).any()  # the mask matters on this batch
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", BCLOSS_ANNOTATION_WARNING, UserWarning)
        trainer_loss = BCLoss(policy, loss_function="l2")
    trainer_loss.set_keys(action=ACTION_CHUNK_KEY, pad_mask=ACTION_IS_PAD_KEY)
    batch = demos.clone()
    batch.set(INSTRUCTION_KEY, [INSTRUCTION] * batch.batch_size[0])
    with torch.no_grad():
        expected = float(trainer_loss(batch)["loss_bc"])
    got = bc_loss(policy, initial_params(policy, INSTRUCTION), demos)
    assert got == pytest.approx(expected, rel=1e-5)


def test_random_init_has_the_generated_layout_and_other_values(text_encoder):
    policy = tiny_policy(text_encoder)
    generated = initial_params(policy, INSTRUCTION)
    rng = torch.get_rng_state()
    random = initial_params(policy, INSTRUCTION, "random", seed=0)
    assert torch.equal(rng, torch.get_rng_state())  # the global RNG is left alone
    assert random.batch_size == generated.batch_size == torch.Size([1])
    g, r = leaves(generated), leaves(random)
    assert list(g) == list(r)
    assert all(g[k].shape == r[k].shape and not torch.equal(g[k], r[k]) for k in g)
    again = leaves(initial_params(policy, INSTRUCTION, "random", seed=0))
    other = leaves(initial_params(policy, INSTRUCTION, "random", seed=1))
    assert all(torch.equal(r[k], again[k]) for k in r)
    assert not torch.equal(r["0.weight"], other["0.weight"])
    # nn.Linear's default init: uniform in +-1/sqrt(fan_in)
    assert r["0.weight"].abs().max() <= 39**-0.5


def test_unrelated_init_is_generated_from_the_other_instruction(text_encoder):
    policy = tiny_policy(text_encoder)
    other = "push the puck"
    got = initial_params(policy, INSTRUCTION, "unrelated", unrelated_instruction=other)
    want = initial_params(policy, other)
    assert all(torch.equal(a, b) for a, b in zip(leaves(got).values(), leaves(want).values()))
    with pytest.raises(ValueError, match="unrelated_instruction"):
        initial_params(policy, INSTRUCTION, "unrelated")


def test_least_similar_instruction(text_encoder):
    candidates = [INSTRUCTION, "open the drawer quickly", "press the button on the wall"]
    pick = least_similar_instruction(text_encoder, INSTRUCTION, candidates)
    assert pick == "press the button on the wall"
    with pytest.raises(ValueError, match="other than"):
        least_similar_instruction(text_encoder, INSTRUCTION, [INSTRUCTION])


def test_demo_subsets_are_whole_seeded_and_nested():
    demos = task_demos()
    episodes = {k: set(select_demos(demos, k, seed=3).get(EPISODE_KEY).tolist()) for k in (1, 2, 4)}
    assert [len(e) for e in episodes.values()] == [1, 2, 4]
    assert episodes[1] <= episodes[2] <= episodes[4]
    subset = select_demos(demos, 2, seed=3)
    assert subset.batch_size[0] == 2 * 12  # whole episodes
    draws = {
        tuple(sorted(set(select_demos(demos, 2, s).get(EPISODE_KEY).tolist()))) for s in range(8)
    }
    assert len(draws) > 1


def test_clear_errors(text_encoder):
    policy = tiny_policy(text_encoder)
    with pytest.raises(ValueError, match=r"K = 9 demonstrations asked for, but only 4"):
        adapt(policy, INSTRUCTION, task_demos(), AdaptConfig(steps=1, eval_at=(), shots=9))
    torch.manual_seed(0)
    film = build_policy("film", text_encoder, metaworld_obs_config(), 4, 2, "cpu", 32)
    for call in (
        lambda: adapt(film, INSTRUCTION, task_demos(), AdaptConfig(steps=1, eval_at=())),
        lambda: initial_params(film, INSTRUCTION),
        lambda: AdaptedPolicy(film, initial_params(policy, INSTRUCTION)),
    ):
        with pytest.raises(TypeError, match="FiLMPolicy has no hypernetwork.*LoRA"):
            call()
    with pytest.raises(ValueError, match=r"eval_at \[20\] lie outside"):
        AdaptConfig(steps=10, eval_at=(0, 20))
    with pytest.raises(ValueError, match="init must be one of"):
        AdaptConfig(init="zeros")
    with pytest.raises(ValueError, match="one parameter set"):
        AdaptedPolicy(policy, policy.generate([INSTRUCTION, "push the puck"]).detach())


def test_adapted_policy_writes_the_chunk_and_action(text_encoder):
    policy = tiny_policy(text_encoder).eval()
    params = initial_params(policy, INSTRUCTION)
    actor = AdaptedPolicy(policy, params)
    assert actor.in_keys == policy.in_keys and actor.out_keys == policy.out_keys
    td = TensorDict({INSTRUCTION_KEY: ["ignored"] * 5, STATE_KEY: torch.randn(5, 39)}, [5])
    with torch.no_grad():
        out = actor(td.clone())
        reference = policy(td.clone().set(INSTRUCTION_KEY, [INSTRUCTION] * 5))
    assert out[ACTION_CHUNK_KEY].shape == (5, 2, 4) and out[ACTION_KEY].shape == (5, 4)
    torch.testing.assert_close(out[ACTION_CHUNK_KEY], reference[ACTION_CHUNK_KEY])
    torch.testing.assert_close(out[ACTION_KEY], out[ACTION_CHUNK_KEY][:, 0])
    grid = TensorDict({INSTRUCTION_KEY: "ignored", STATE_KEY: torch.randn(2, 3, 39)}, [2, 3])
    with torch.no_grad():
        out = actor(grid)
    assert out[ACTION_CHUNK_KEY].shape == (2, 3, 2, 4) and out[ACTION_KEY].shape == (2, 3, 4)
    ensemble = TemporalEnsemble(actor, -0.5)
    step = TensorDict(
        {STATE_KEY: torch.randn(3, 39), "is_init": torch.ones(3, 1, dtype=torch.bool)}, [3]
    )
    with torch.no_grad():
        assert ensemble(step)[ACTION_KEY].shape == (3, 4)


# ------------------------------------------------------------------- recipe
def _recipe():
    spec = importlib.util.spec_from_file_location(
        "_test_fewshot_metaworld", ROOT / "recipes" / "fewshot_metaworld.py"
    )
    module = sys.modules[spec.name] = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


#: the "cpu" preset made small (a policy file records a named preset + overrides)
_SMALL = {"d_model": 16, "num_heads": 2, "win_layers": 1, "num_steps": 1}


def _checkpoint(text_encoder, path: Path, policy: str = "disc") -> Path:
    from disc_modules.io import save_policy

    torch.manual_seed(0)
    if policy == "disc":
        model = build_disc_policy("cpu", text_encoder, metaworld_obs_config(), 4, 2, **_SMALL)
    else:
        model = build_policy(policy, text_encoder, metaworld_obs_config(), 4, 2, "cpu", 32)
    return save_policy(model, path, {"preset": "cpu"})


def test_recipe_refuses_before_any_work(text_encoder, tmp_path):
    from disc_modules.experiments.cli import parse_dataclass
    from disc_modules.guards import UsageError

    recipe = _recipe()
    film = _checkpoint(text_encoder, tmp_path / "film.safetensors", "film")
    disc = _checkpoint(text_encoder, tmp_path / "disc.safetensors")
    out = ["--out-dir", str(tmp_path / "out")]

    def check(*flags):
        recipe.check_args(parse_dataclass(recipe.Args, [*flags, *out]))

    with pytest.raises(UsageError, match=r"'film' checkpoint is entangled; choose from lora"):
        check("--checkpoint", str(film), "--inits", "generated")
    with pytest.raises(UsageError, match="--lora-budget 5: .*only with an entangled"):
        check("--checkpoint", str(disc), "--lora-budget", "5")
    args = parse_dataclass(recipe.Args, ["--checkpoint", str(film), *out])
    recipe.check_args(args)
    assert args.inits == ["lora"]  # an entangled checkpoint's only starting point
    with pytest.raises(UsageError, match=r"--shots 5 is more than the 2 demos"):
        check("--checkpoint", str(disc), "--shots", "1", "5", "--demos-pool", "2")
    with pytest.raises(UsageError, match="--inits"):
        check("--checkpoint", str(disc), "--inits", "generated", "zeros")
    with pytest.raises(UsageError, match=r"--dp-inference-steps 10: .*Diffusion Policy"):
        check("--checkpoint", str(film), "--dp-inference-steps", "10")
    dp = _checkpoint(text_encoder, tmp_path / "dp.safetensors", "dp")
    with pytest.raises(UsageError, match=r"--dp-inference-steps 0: give a positive count"):
        check("--checkpoint", str(dp), "--dp-inference-steps", "0")
    args = parse_dataclass(
        recipe.Args, ["--checkpoint", str(dp), "--dp-inference-steps", "10", *out]
    )
    recipe.check_args(args)  # the count changes what a cell computes: an out-dir records it
    assert recipe.run_settings(args, "sha")["dp_inference_steps"] == 10
    (tmp_path / "out").mkdir(exist_ok=True)
    (tmp_path / "out" / "results.json").write_text("{}")
    with pytest.raises(UsageError, match="already exists"):
        check("--checkpoint", str(disc))


@pytest.mark.slow
@pytest.mark.metaworld
def test_recipe_adapts_an_entangled_baseline_with_lora(text_encoder, tmp_path):
    checkpoint = _checkpoint(text_encoder, tmp_path / "film.safetensors", "film")
    out = tmp_path / "out"
    cmd = [
        sys.executable, str(ROOT / "recipes" / "fewshot_metaworld.py"),
        "--checkpoint", str(checkpoint), "--tasks", "door-lock", "--shots", "1",
        "--steps-at", "0", "3", "--seeds", "0", "--eval-episodes", "1", "--demos-pool", "1",
        "--lora-budget", "3000", "--data-dir", str(tmp_path / "demos"), "--out-dir", str(out),
        "--threads", "1", "--no-progress",
    ]  # fmt: skip
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=tmp_path, env=env)
    assert done.returncode == 0, done.stderr[-3000:]
    cell = json.loads((out / "cells" / "door-lock_K1_seed0_lora.json").read_text())
    assert cell["lora"]["trainable"] > 0 and set(cell["steps"]) == {"0", "3"}
    assert cell["steps"]["3"]["bc_loss"] < cell["steps"]["0"]["bc_loss"]
    record = json.loads((out / "results.json").read_text())
    assert record["grid"]["inits"] == ["lora"] and record["adapt_config"]["lora_budget"] == 3000
    assert "with LoRA adapters" in (out / "results.md").read_text()


@pytest.mark.slow
@pytest.mark.metaworld
def test_recipe_runs_resumes_and_refuses_to_overwrite(text_encoder, tmp_path):
    checkpoint = _checkpoint(text_encoder, tmp_path / "policy.safetensors")
    out = tmp_path / "out"
    cmd = [
        sys.executable, str(ROOT / "recipes" / "fewshot_metaworld.py"),
        "--checkpoint", str(checkpoint),
        "--tasks", "door-lock",
        "--shots", "1",
        "--steps-at", "0", "2",
        "--seeds", "0",
        "--inits", "generated", "random",
        "--eval-episodes", "1",
        "--demos-pool", "2",
        "--data-dir", str(tmp_path / "demos"),
        "--out-dir", str(out),
        "--threads", "1",
        "--no-progress",
    ]  # fmt: skip
    env = dict(os.environ, PYTHONPATH=str(ROOT))

    def run(*extra):
        return subprocess.run(
            [*cmd, *extra], capture_output=True, text=True, timeout=600, cwd=tmp_path, env=env
        )

    first = run()
    assert first.returncode == 0, first.stderr[-3000:]
    assert "0 of 2 cells done, 2 to run" in first.stdout
    cells = sorted((out / "cells").glob("*.json"))
    assert [c.name for c in cells] == [
        "door-lock_K1_seed0_generated.json",
        "door-lock_K1_seed0_random.json",
    ]
    cell = json.loads(cells[0].read_text())
    assert set(cell["steps"]) == {"0", "2"} and len(cell["demo_episodes"]) == 1
    assert len(cell["steps"]["0"]["outcomes"]) == 1
    record = json.loads((out / "results.json").read_text())
    assert record["git_commit"] and record["grid"]["inits"] == ["generated", "random"]
    entry = record["summary"]["random"]["1"]["2"]
    assert 0.0 <= entry["ci95"][0] <= entry["mean"] <= entry["ci95"][1] <= 1.0
    assert (out / "results.md").exists() and (out / "results_K1.png").stat().st_size > 0
    stamps = [c.stat().st_mtime_ns for c in cells]

    refused = run()  # the results file exists: refused at start-up, nothing redone
    assert refused.returncode != 0 and "already exists" in refused.stderr
    assert "cells done" not in refused.stdout

    resumed = run("--overwrite")
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert "2 of 2 cells done, 0 to run" in resumed.stdout
    assert [c.stat().st_mtime_ns for c in cells] == stamps  # finished cells were skipped
    again = json.loads((out / "results.json").read_text())
    assert again["summary"] == record["summary"]

    changed = run("--overwrite", "--lr", "0.01")  # another setting in the same --out-dir
    assert changed.returncode != 0 and "other settings" in changed.stderr


def test_recipe_evaluates_all_configurations_of_a_cell_in_one_batched_round(tmp_path, monkeypatch):
    """Episode k of a cell is configuration k, run beside the others, in order."""
    from tests.test_eval import CountdownEnv, PidRecorder

    recipe = _recipe()
    started = []

    def fake_env(task, seeds, config, style, **_):
        (seed,) = seeds  # one configuration per env
        started.append(seed)
        return CountdownEnv(3 if seed % 2 == 0 else None)  # even seeds succeed

    monkeypatch.setattr(
        "disc_modules.experiments.envs.torchrl_metaworld.make_torchrl_env", fake_env
    )
    # the fakes are TorchRL envs, stepped in a SerialEnv (no MetaWorldBatchEnv of them)
    from disc_modules.experiments.envs.torchrl_metaworld import MetaWorldEnvFactory

    monkeypatch.setattr(MetaWorldEnvFactory, "batchable", staticmethod(lambda factories: False))
    from disc_modules.experiments.cli import parse_dataclass

    args = parse_dataclass(
        recipe.Args, ["--eval-episodes", "4", "--chunk-mode", "first", "--out-dir", str(tmp_path)]
    )
    evaluator = recipe.Evaluator(args, policy=None, instruction_style="natural")
    actor = PidRecorder()
    row = evaluator("door-lock", actor)
    seeds = [config_seed("door-lock", k, "eval") for k in range(4)]
    # every env holds one configuration (the runner may build an env more than once)
    assert list(dict.fromkeys(started)) == seeds and actor.batches == {(4,)}  # one round
    assert row["outcomes"] == [int(s % 2 == 0) for s in seeds] and not row["reused"]
    assert evaluator("door-lock", actor)["reused"]  # cached by the adapted weights' digest

    # another policy on the same task: the task's open envs serve it, no new build
    other = PidRecorder()
    other.weight = torch.nn.Parameter(torch.ones(1))  # another digest: not the cached row
    built = len(started)
    assert not evaluator("door-lock", other)["reused"] and len(started) == built
    evaluator("box-close", other)  # the next task: its own envs, the old ones closed
    assert started[built:] == [config_seed("box-close", k, "eval") for k in range(4)]
    evaluator.close()
    assert evaluator._env is None and torch.get_num_threads() == 1
