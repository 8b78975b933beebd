"""Recipe flags reach the model they build (no simulator, no training)."""

import hashlib
import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from disc_modules.experiments.cli import parse_dataclass

ROOT = Path(__file__).resolve().parent.parent


def _recipe(name: str):
    spec = importlib.util.spec_from_file_location(f"_test_{name}", ROOT / "recipes" / f"{name}.py")
    module = sys.modules[spec.name] = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)  # dataclasses look their module up in sys.modules
    return module


@pytest.mark.parametrize("num_steps", [0, 1, 3])
def test_refinement_flags_reach_the_hypernetwork(text_encoder, num_steps):
    import torch

    recipe = _recipe("bc_metaworld")
    flags = ["--num-steps", str(num_steps), "--step-gate", "exp", "--share-steps"]
    args = parse_dataclass(recipe.Args, flags)
    policy, _ = recipe.make_policy(args, text_encoder, torch.device("cpu"))
    assert policy.hyper.num_steps == num_steps == policy.config.hyper.num_steps
    assert (policy.config.hyper.step_gate, policy.config.hyper.share_steps) == ("exp", True)
    if num_steps:
        assert policy.hyper.steps[0].meta_update.gate == "exp"
        assert len({id(s.forward_sim) for s in policy.hyper.steps}) == 1


@pytest.mark.parametrize(
    ("recipe_name", "flags", "expected"),
    [
        ("bc_metaworld", [], 0),  # auto -> cpu_g4 on a CPU: WIN only
        ("bc_metaworld", ["--preset", "paper"], 1),  # the authors' model keeps T = 1
        ("bc_metaworld", ["--num-steps", "3"], 3),  # a given T is kept
        ("bc_shared_scene", [], 0),  # auto -> cpu there
        ("bc_metaworld", ["--policy", "film"], None),  # not a DISC setting
    ],
)
def test_the_default_refinement_is_win_only_at_the_cpu_presets(recipe_name, flags, expected):
    import torch

    recipe = _recipe(recipe_name)
    args = parse_dataclass(recipe.Args, flags)
    bc = recipe if recipe_name == "bc_metaworld" else recipe.bc_metaworld
    bc.resolve_num_steps(args, torch.device("cpu"))
    assert args.num_steps == expected


def test_a_bad_device_is_refused_by_name_before_any_work():
    from disc_modules.experiments.train.trainer import resolve_device
    from disc_modules.guards import UsageError

    assert resolve_device("cpu").type == "cpu"
    with pytest.raises(UsageError, match="'gpu' is not a device: use auto, cpu, cuda"):
        resolve_device("gpu")
    if not torch.cuda.is_available():
        with pytest.raises(UsageError, match="CUDA is not available here; use --device cpu"):
            resolve_device("cuda:0")


def test_runner_takes_the_trainers_total_time_over_the_log_sum(tmp_path):
    compare = _recipe("compare_metaworld")
    log = tmp_path / "run" / "train" / "scalars" / "samples_per_s.csv"
    log.parent.mkdir(parents=True)
    log.write_text("100,256\n200,128\n")  # 100 s + 200 s
    old = {"args": {"out_dir": str(tmp_path / "run"), "batch_size": 256}, "train_seconds": 30}
    assert compare.train_minutes(old) == pytest.approx(5.0)
    new = dict(old, train_loop_seconds=420.0, train_loop_complete=True)
    assert compare.train_minutes(new) == pytest.approx(7.0)
    partial = dict(old, train_loop_seconds=60.0, train_loop_complete=False)  # pre-field resume
    assert compare.train_minutes(partial) == pytest.approx(5.0)
    eval_only = {"args": {"out_dir": str(tmp_path / "eval")}, "train_seconds": None}
    assert compare.train_minutes(eval_only) is None  # unknown, not 0 minutes
    assert compare._mean_known([None, 4.0, 6.0]) == 5.0 and compare._minutes(None) == "n/a"


def test_runner_reads_the_flags_of_a_run_whose_runner_was_stopped():
    compare = _recipe("compare_metaworld")
    written = {"comparison_command": ["--policy", "dp"], "command": "python x.py"}
    assert compare._comparison_command(written) == ["--policy", "dp"]
    orphan = {"command": "python /work/jobs/recipes/bc_shared_scene.py --policy dp --seed 0"}
    assert compare._comparison_command(orphan) == ["--policy", "dp", "--seed", "0"]
    assert compare._comparison_command({"command": "python other.py --policy dp"}) is None


def test_heldout_table_pairs_each_policy_with_its_canonical_runs_and_with_disc(tmp_path):
    compare = _recipe("compare_metaworld")

    def record(wins: list[int]) -> dict:  # one task, episode k succeeds iff wins[k]
        return {"per_task": {"red-block-in-white-bowl": {"outcomes": wins}}, "seeds": {}}

    folder = tmp_path / "cmp_heldout"
    folder.mkdir()
    (folder / "disc.json").write_text(json.dumps(record([1] * 8 + [0] * 2)))
    (folder / "film.json").write_text(json.dumps(record([1] * 2 + [0] * 8)))
    (folder / "film_seed1.json").write_text(json.dumps(record([0] * 10)))
    runs = {
        "disc": {0: record([1] * 10)},
        "film": {0: record([1] * 5 + [0] * 5), 1: record([1] * 5 + [0] * 5)},
        "octo": {0: record([0] * 10)},  # no held-out run: no row
    }
    args = compare.parse_dataclass(compare.Args, ["--results", str(tmp_path / "cmp.json")])
    rows = compare.heldout_summary(args, runs)
    assert set(rows) == {"disc", "film"}
    assert rows["film"]["seeds"] == [0, 1] and rows["film"]["heldout"] == pytest.approx(0.1)
    assert rows["film"]["difference"] == pytest.approx(0.1 - 0.5)
    assert rows["film"]["vs_disc"]["seeds"] == [0]  # DISC has a held-out run for seed 0 only
    assert rows["film"]["vs_disc"]["difference"] == pytest.approx(0.2 - 0.8)
    assert "vs_disc" not in rows["disc"]
    text = "\n".join(compare.heldout_table(rows))
    assert "held-out minus DISC's held-out" in text and "(seeds 0)" in text
    bars = dict((b[0], b[1:]) for b in compare.wording_bars(rows))
    assert bars["film"][:2] == pytest.approx((50.0, 10.0))  # canonical, held-out (%)
    assert bars["film"][2] <= 10.0 <= bars["film"][3]  # the held-out interval brackets it
    chart = compare.plot_wording(rows, tmp_path / "wording.png")
    assert chart.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_heldout_table_refuses_a_file_of_another_checkpoint_or_other_configurations(tmp_path):
    compare = _recipe("compare_metaworld")

    def record(sha: str, scenes: str = "k in [0, 4)") -> dict:
        return {
            "per_task": {"red-block-in-white-bowl": {"outcomes": [1, 0, 1, 0]}},
            "seeds": {"eval_configurations": scenes},
            "checkpoint": f"runs/{sha}/policy.safetensors",
            "checkpoint_sha256": sha,
        }

    folder = tmp_path / "cmp_heldout"
    folder.mkdir()
    args = compare.parse_dataclass(compare.Args, ["--results", str(tmp_path / "cmp.json")])
    (folder / "disc.json").write_text(json.dumps(record("aaa")))
    assert compare.heldout_summary(args, {"disc": {0: record("aaa")}})["disc"]["seeds"] == [0]
    with pytest.raises(SystemExit, match="not the policy file of its canonical run"):
        compare.heldout_summary(args, {"disc": {0: record("bbb")}})
    (folder / "disc.json").write_text(json.dumps(record("aaa", "k in [4, 8)")))
    with pytest.raises(SystemExit, match="different configurations"):
        compare.heldout_summary(args, {"disc": {0: record("aaa")}})


def test_heldout_wording_pass_evaluates_the_runs_policy_file_once(tmp_path, monkeypatch):
    compare = _recipe("compare_metaworld")
    checkpoint = tmp_path / "run" / "policy.safetensors"
    checkpoint.parent.mkdir()
    checkpoint.write_bytes(b"weights")
    aaa = hashlib.sha256(b"weights").hexdigest()
    record = {"checkpoint": str(checkpoint), "checkpoint_sha256": aaa, "episodes_per_task": 7}
    argv = ["--benchmark", "shared_scene", "--results", str(tmp_path / "cmp.json")]
    args = compare.fill_defaults(
        compare.parse_dataclass(compare.Args, [*argv, "--out-dir", str(tmp_path / "runs")])
    )
    calls = []

    def fake_run(cmd, **kw):  # the recipe: writes the results file it was given
        calls.append(cmd)
        out = Path(cmd[cmd.index("--results") + 1])
        out.parent.mkdir(parents=True, exist_ok=True)
        sha = hashlib.sha256(Path(cmd[cmd.index("--checkpoint") + 1]).read_bytes()).hexdigest()
        out.write_text(json.dumps({"checkpoint_sha256": sha}))
        return subprocess.CompletedProcess(cmd, 0)

    monkeypatch.setattr(compare.subprocess, "run", fake_run)
    path = compare.run_heldout(args, "film", 1, record)
    assert path == tmp_path / "cmp_heldout" / "film_seed1.json" and path.exists()
    (cmd,) = calls
    flag = {k: cmd[cmd.index(k) + 1] for k in ("--checkpoint", "--instructions", "--eval-episodes")}
    assert flag == {
        "--checkpoint": str(checkpoint),
        "--instructions": "heldout",
        "--eval-episodes": "7",
    }
    assert "--eval-only" in cmd and cmd[cmd.index("--confusion-episodes") + 1] == "0"
    compare.run_heldout(args, "film", 1, record)  # the same policy file: kept, not rerun
    assert len(calls) == 1
    retrained = tmp_path / "run" / "retrained.safetensors"
    retrained.write_bytes(b"other weights")
    other = {**record, "checkpoint": str(retrained)}
    other["checkpoint_sha256"] = hashlib.sha256(b"other weights").hexdigest()
    with pytest.raises(SystemExit, match="evaluated another policy file"):
        compare.run_heldout(args, "film", 1, other)
    args.overwrite = True
    compare.run_heldout(args, "film", 1, other)
    assert len(calls) == 2 and "--overwrite" in calls[-1]
    # a policy file changed since its run is not evaluated as that run's policy
    checkpoint.write_bytes(b"weights, retrained")
    with pytest.raises(SystemExit, match="SHA-256 differs"):
        compare.run_heldout(args, "film", 2, record)
    assert len(calls) == 2
    checkpoint.unlink()
    with pytest.raises(SystemExit, match="is missing"):
        compare.run_heldout(args, "film", 2, record)


def test_heldout_wording_pass_evaluates_a_committed_copy_of_a_gone_policy_file(
    tmp_path, monkeypatch
):
    """Run directories do not outlive a machine; the copy under results/ with the run's
    recorded SHA-256 is the same policy, so the held-out pass evaluates it."""
    compare = _recipe("compare_metaworld")
    monkeypatch.chdir(tmp_path)  # recorded paths are relative to the repository root
    copy = Path("results") / "shared_scene" / "film_seed1.safetensors"
    copy.parent.mkdir(parents=True)
    copy.write_bytes(b"weights")
    record = {
        "checkpoint": "runs/compare/film_seed1/policy.safetensors",  # gone
        "checkpoint_sha256": hashlib.sha256(b"weights").hexdigest(),
        "episodes_per_task": 7,
    }
    args = compare.fill_defaults(
        compare.parse_dataclass(
            compare.Args, ["--benchmark", "shared_scene", "--results", "results/cmp.json"]
        )
    )
    calls = []

    def fake_run(cmd, **kw):
        calls.append(cmd)
        out = Path(cmd[cmd.index("--results") + 1])
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps({"checkpoint_sha256": record["checkpoint_sha256"]}))
        return subprocess.CompletedProcess(cmd, 0)

    monkeypatch.setattr(compare.subprocess, "run", fake_run)
    with pytest.warns(UserWarning, match="using results"):
        compare.run_heldout(args, "film", 1, record)
    (cmd,) = calls
    assert cmd[cmd.index("--checkpoint") + 1] == str(copy)


def test_runner_passes_post_success_steps_to_every_run_and_reads_older_runs_as_none(tmp_path):
    runner = _recipe("compare_metaworld")
    args = runner.fill_defaults(parse_dataclass(runner.Args, ["--post-success-steps", "10"]))
    cmd = runner.policy_command(args, "film", 272, tmp_path / "film.json", 0)
    assert cmd[cmd.index("--post-success-steps") + 1] == "10"
    plain = runner.fill_defaults(parse_dataclass(runner.Args, []))
    assert "--post-success-steps" not in runner.policy_command(plain, "film", 272, tmp_path / "f")
    old = tmp_path / "old.json"  # a results file written before the option existed
    old.write_text(json.dumps({"policy": "film", "args": {
        **{k: getattr(plain, k) for k in runner.SHARED_SETTINGS if k != "post_success_steps"},
        "policy": "film", "seed": 0, "tasks": plain.tasks, "obs": "state", "eval_seed_offset": 0,
    }}))  # fmt: skip
    assert runner.reused_record(plain, "film", 0, old)["reused_from"] == str(old)
    with pytest.raises(SystemExit, match="post_success_steps"):
        runner.reused_record(args, "film", 0, old)


def test_eval_envs_per_task_split_each_tasks_configurations_and_wording_among_its_copies(
    monkeypatch,
):
    """E copies of a task run, between them, episode k's configuration seed and held-out
    string exactly once each, as one env per task would; bad values are refused."""
    import disc_modules.experiments.envs.torchrl_metaworld as tmw
    from disc_modules.guards import UsageError

    recipe = _recipe("bc_metaworld")
    monkeypatch.setattr(
        tmw, "make_torchrl_env", lambda task, seeds, *a, instructions=None, **kw: (
            task, seeds, instructions
        ),
    )  # fmt: skip

    def episodes(argv):
        args = parse_dataclass(recipe.Args, ["--tasks", "reach", "door-lock", *argv])
        recipe.check_args(args)
        built = [make() for make in recipe.eval_env_fns(args, None, "cpu")]
        copies = args.eval_envs_per_task
        assert len(built) == 2 * copies and [b[0] for b in built[::copies]] == args.tasks
        per_task = {}
        for i, (task, seeds, wording) in enumerate(built):  # copy j: episodes j, j + E, ...
            for r, pair in enumerate(zip(seeds, wording)):
                per_task.setdefault(task, {})[r * copies + i % copies] = pair
        return {t: [e[k] for k in sorted(e)] for t, e in per_task.items()}

    flags = ["--eval-episodes", "7", "--instructions", "heldout", "--eval-seed-offset", "20"]
    one = episodes(flags)
    assert one == episodes([*flags, "--eval-envs-per-task", "3"])
    assert one == episodes([*flags, "--eval-envs-per-task", "7"])
    assert len(one["reach"]) == 7 and len({w for _, w in one["reach"]}) == 7
    for bad in ("0", "8"):
        with pytest.raises(UsageError, match=r"--eval-envs-per-task must be in \[1, "):
            episodes([*flags, "--eval-envs-per-task", bad])
    runner = _recipe("compare_metaworld")
    args = runner.fill_defaults(parse_dataclass(runner.Args, ["--eval-envs-per-task", "10"]))
    cmd = runner.policy_command(args, "dp", 28, Path("dp.json"), 0)
    assert cmd[cmd.index("--eval-envs-per-task") + 1] == "10"
    plain = runner.fill_defaults(parse_dataclass(runner.Args, []))
    assert "--eval-envs-per-task" not in runner.policy_command(plain, "dp", 28, Path("dp.json"))


def test_a_run_or_result_of_an_earlier_policy_definition_is_not_resumed_or_reused(tmp_path):
    """policies.POLICY_REVISIONS: Octo-style's block attention (revision 2) does not resume
    a run directory, or reuse a results file, of the full-attention variant (revision 1)."""
    from dataclasses import asdict

    recipe = _recipe("bc_metaworld")
    out = tmp_path / "octo_run"
    argv = ["--policy", "octo", "--tasks", "reach", "--out-dir", str(out),
            "--results", str(tmp_path / "octo.json")]  # fmt: skip
    args = parse_dataclass(recipe.Args, argv)
    old = {k: v for k, v in asdict(args).items() if k not in recipe.RUN_INDEPENDENT}
    out.mkdir()
    (out / "run_settings.json").write_text(json.dumps(old))  # started before the revision
    with pytest.raises(SystemExit, match="policy_revision: 1 -> 2"):
        recipe.main(argv)
    compare = _recipe("compare_metaworld")
    cargs = parse_dataclass(compare.Args, ["--tasks", "reach"])
    shared = {k: getattr(cargs, k) for k in compare.SHARED_SETTINGS}
    old = dict(old, **shared, seed=0, tasks=["reach"], eval_seed_offset=0, obs="state")
    record = {"args": old, "policy": "octo"}
    (tmp_path / "old.json").write_text(json.dumps(record))
    with pytest.raises(SystemExit, match=r"settings \(policy_revision: 1 there, 2 here\)"):
        compare.reused_record(cargs, "octo", 0, tmp_path / "old.json")
    film = {"args": dict(old, policy="film"), "policy": "film"}
    (tmp_path / "film.json").write_text(json.dumps(film))
    assert compare.reused_record(cargs, "film", 0, tmp_path / "film.json")["policy"] == "film"


def test_a_run_directory_started_with_device_auto_resumes_with_the_device_it_picked(tmp_path):
    """A run directory records the device type; one recorded as `auto` (before it did) is
    the run `--device cpu` makes on a CPU box, so only real differences are refused."""
    from dataclasses import asdict

    recipe = _recipe("bc_metaworld")
    here = "cuda" if torch.cuda.is_available() else "cpu"
    out = tmp_path / "run"
    argv = ["--tasks", "reach", "--device", here, "--out-dir", str(out),
            "--results", str(tmp_path / "r.json")]  # fmt: skip
    args = parse_dataclass(recipe.Args, argv)
    old = {k: v for k, v in asdict(args).items() if k not in recipe.RUN_INDEPENDENT}
    old.update(
        device="auto", seed=1, policy_revision=1, preset="cpu_g4" if here == "cpu" else "paper",
        num_steps=0 if here == "cpu" else 1,  # recorded resolved (WIN only on a CPU)
    )  # fmt: skip
    out.mkdir()
    (out / "run_settings.json").write_text(json.dumps(old))
    with pytest.raises(SystemExit, match=r"other settings \(seed: 1 -> 0\)"):
        recipe.main(argv)  # the seed differs; `auto` is not called a difference
    old["device"] = "cpu" if here == "cuda" else "cuda:1"
    (out / "run_settings.json").write_text(json.dumps(old))
    with pytest.raises(SystemExit, match="device: '(cpu|cuda)' -> '(cpu|cuda)'; seed"):
        recipe.main(argv)


def test_a_run_or_result_of_auto_before_cpu_g4_is_not_taken_for_cpu_g4(tmp_path):
    """`--preset auto` named `cpu` on a CPU before `cpu_g4`: a run directory or a results
    file from then is resumed or reused for the sizes it had, not for the word."""
    from dataclasses import asdict

    recipe = _recipe("bc_metaworld")
    out = tmp_path / "run"
    argv = ["--tasks", "reach", "--out-dir", str(out), "--results", str(tmp_path / "r.json")]
    args = parse_dataclass(recipe.Args, argv)
    old = {k: v for k, v in asdict(args).items() if k not in recipe.RUN_INDEPENDENT}
    out.mkdir()
    (out / "run_settings.json").write_text(json.dumps({**old, "policy_revision": 1}))
    with pytest.raises(SystemExit, match="preset: 'auto' -> 'cpu_g4'"):
        recipe.main(argv)
    compare = _recipe("compare_metaworld")
    cargs = parse_dataclass(compare.Args, ["--tasks", "reach", "--preset", "cpu_g4"])
    shared = {k: getattr(cargs, k) for k in compare.SHARED_SETTINGS}
    legacy = dict(old, **shared, seed=0, tasks=["reach"], eval_seed_offset=0, obs="state")
    legacy["preset"] = "auto"
    legacy["num_steps"] = 0  # WIN only, the comparison's DISC today (None ran T = 1)
    path = tmp_path / "disc.json"
    path.write_text(json.dumps({"args": legacy, "policy": "disc", "machine": {"cuda": None}}))
    with pytest.raises(SystemExit, match="preset: 'cpu' there, 'cpu_g4' here"):
        compare.reused_record(cargs, "disc", 0, path)
    path.write_text(json.dumps({"args": legacy, "policy": "disc", "preset": "cpu_g4"}))
    assert compare.reused_record(cargs, "disc", 0, path)["policy"] == "disc"


def test_every_runner_reads_device_auto_as_the_device_it_resolves_to():
    """One rule for all runners: a record made with `--device cpu` on a CPU box is the run
    `--device auto` makes there (and a CUDA record is not), while other settings still count."""
    from disc_modules.experiments.cli import device_type, recipe_args, same_recipe_settings

    recipe = ROOT / "recipes" / "bc_metaworld.py"
    here = "cuda" if torch.cuda.is_available() else "cpu"
    other = "cpu" if here == "cuda" else "cuda"
    assert device_type("auto") == here and device_type("cuda:1") == "cuda"
    cmd = ["--device", "auto", "--steps", "500"]
    # a record of today's recipe holds its resolved T (WIN only on a CPU, T = 1 at paper)
    done = {**recipe_args(recipe, cmd), "num_steps": 0 if here == "cpu" else 1}
    assert same_recipe_settings(recipe, {**done, "device": here}, cmd)
    assert not same_recipe_settings(recipe, {**done, "device": other}, cmd)
    assert not same_recipe_settings(recipe, {**done, "device": here, "steps": 400}, cmd)
    assert same_recipe_settings(recipe, {**done, "device": other}, cmd, skip={"device"})
    # the comparison runner goes through the same rule
    compare = _recipe("compare_metaworld")
    cargs = parse_dataclass(compare.Args, [])
    full = ["python", "recipes/bc_metaworld.py", *cmd]
    record = {"args": {**done, "device": here}, "comparison_command": cmd}
    assert compare._same_run(cargs, record, full)
    assert not compare._same_run(cargs, {**record, "args": {**done, "device": other}}, full)


def test_runner_pairs_a_policy_with_disc_only_on_the_same_configurations():
    compare = _recipe("compare_metaworld")

    def record(wins: list[int], configurations: list[int]) -> dict:
        per_task = {"reach": {"outcomes": wins, "success": sum(wins) / len(wins)}}
        return {
            "per_task": per_task, "overall": sum(wins) / len(wins), "eval_seconds": 1.0,
            "per_category": {"others": {"success": sum(wins) / len(wins)}},
            "seeds": {"train_seed": 0, "eval_configurations": configurations},
        }  # fmt: skip

    disc = {0: record([1, 1, 0, 0], [0, 1, 2, 3])}
    row = compare.policy_summary({0: record([1, 1, 1, 0], [0, 1, 2, 3])}, disc)
    assert row["vs_disc"]["difference"] == pytest.approx(0.25)
    assert row["success"] == pytest.approx(0.75) and row["ci95"][0] <= 0.75 <= row["ci95"][1]
    with pytest.raises(ValueError, match="different configurations"):
        compare.policy_summary({0: record([1, 1, 1, 0], [4, 5, 6, 7])}, disc)


def test_hypernetwork_shape_flags_reach_the_win_and_are_disc_only(text_encoder):
    from disc_modules.guards import UsageError
    from disc_modules.hyper.win import WeightInitNetwork

    recipe = _recipe("bc_metaworld")
    flags = ["--preset", "cpu", "--rows-per-token", "4", "--win-layers", "1"]
    policy, _ = recipe.make_policy(
        parse_dataclass(recipe.Args, flags), text_encoder, torch.device("cpu")
    )
    (win,) = [m for m in policy.modules() if isinstance(m, WeightInitNetwork)]
    base, _ = recipe.make_policy(
        parse_dataclass(recipe.Args, ["--preset", "cpu"]), text_encoder, torch.device("cpu")
    )
    (base_win,) = [m for m in base.modules() if isinstance(m, WeightInitNetwork)]
    assert win.num_tokens == [-(-n // 4) for n in base_win.num_tokens]  # cpu is g = 1
    assert len(win.cross) == 1 and len(base_win.cross) == 2
    assert (policy.config.hyper.rows_per_token, policy.config.hyper.win_layers) == (4, 1)
    for bad in (["--policy", "film", "--rows-per-token", "4"], ["--win-layers", "0"]):
        with pytest.raises(UsageError, match="sets DISC's hypernetwork"):
            recipe.check_args(parse_dataclass(recipe.Args, bad), bad)


def test_hypernetwork_flags_come_from_the_policy_file_and_block_reuse(text_encoder, tmp_path):
    from disc_modules.guards import UsageError
    from disc_modules.io import save_policy

    recipe = _recipe("bc_metaworld")
    compare = _recipe("compare_metaworld")
    defaults = parse_dataclass(recipe.Args, [])
    assert compare._PRESET_HYPERNETWORK == {
        k: getattr(defaults, k) for k in recipe.HYPER_OVERRIDE_FLAGS
    }
    flags = ["--preset", "cpu", "--tasks", "reach", "--rows-per-token", "4", "--num-steps", "0"]
    policy, labels = recipe.make_policy(
        parse_dataclass(recipe.Args, flags), text_encoder, torch.device("cpu")
    )
    path = save_policy(policy, tmp_path / "g4.safetensors", labels)
    out = ["--results", str(tmp_path / "e.json"), "--out-dir", str(tmp_path / "run")]
    given = ["--tasks", "reach", "--eval-only", "--checkpoint", str(path), *out]
    args = parse_dataclass(recipe.Args, given)
    recipe.check_args(args, given)
    assert (args.rows_per_token, args.num_steps, args.win_layers) == (4, 0, None)
    contradicting = [*given, "--rows-per-token", "2"]
    with pytest.raises(UsageError, match="whose hypernetwork has rows_per_token = 4"):
        recipe.check_args(parse_dataclass(recipe.Args, contradicting), contradicting)
    # a result of that ablated DISC is not the comparison's DISC
    cargs = parse_dataclass(compare.Args, ["--tasks", "reach", "--preset", "cpu"])
    shared = {k: getattr(cargs, k) for k in compare.SHARED_SETTINGS}
    run = dict(_asdict_args(args), **shared, seed=0, tasks=["reach"], eval_seed_offset=0)
    record = tmp_path / "disc.json"
    record.write_text(json.dumps({"args": run, "policy": "disc", "preset": "cpu"}))
    with pytest.raises(SystemExit, match="rows_per_token: 4 there, None here"):
        compare.reused_record(cargs, "disc", 0, record)
    plain = {**run, "rows_per_token": None, "num_steps": 0}
    record.write_text(json.dumps({"args": plain, "policy": "disc", "preset": "cpu"}))
    assert compare.reused_record(cargs, "disc", 0, record)["policy"] == "disc"
    # a record without a count ran the earlier default T = 1: not today's WIN-only DISC
    before = {**plain, "num_steps": None}
    record.write_text(json.dumps({"args": before, "policy": "disc", "preset": "cpu"}))
    with pytest.raises(SystemExit, match="num_steps"):
        compare.reused_record(cargs, "disc", 0, record)


def _asdict_args(args) -> dict:
    from dataclasses import asdict

    return json.loads(json.dumps(asdict(args)))


def test_a_warm_up_of_steps_or_more_is_capped_said_and_recorded(tmp_path, capsys):
    """The README's ``--steps 300`` under the default 500-step warm-up: the warm-up is
    capped to 10% of the steps, one warning line says so, and the args (which the results
    record and the runners compare) hold the warm-up that runs."""
    from dataclasses import asdict

    from disc_modules.experiments.cli import recipe_args

    recipe = _recipe("bc_metaworld")
    args = parse_dataclass(recipe.Args, ["--steps", "300"])
    assert args.warmup_steps == 30 and asdict(args)["warmup_steps"] == 30
    assert parse_dataclass(recipe.Args, []).warmup_steps == 500  # below 20,000: as given
    assert (
        recipe_args(ROOT / "recipes" / "bc_metaworld.py", ["--steps", "300"])["warmup_steps"] == 30
    )
    with pytest.raises(SystemExit, match="no-such-task"):  # stops at the checks, before work
        recipe.main(["--steps", "300", "--tasks", "no-such-task", "--out-dir", str(tmp_path)])
    warning = [line for line in capsys.readouterr().err.splitlines() if "warm-up" in line]
    assert warning == [
        "warning: --warmup-steps 500 is not below --steps 300: warm-up capped to 30 steps "
        "(10% of --steps) so the learning rate reaches --lr"
    ]


def test_train_config_defaults_are_the_recipe_defaults():
    from disc_modules.experiments.train.trainer import TrainConfig

    recipe = _recipe("bc_metaworld")
    args = parse_dataclass(recipe.Args, [])
    cfg = TrainConfig()
    for name in (
        "lr",
        "warmup_steps",
        "grad_clip",
        "tasks_per_batch",
        "batch_size",
    ):
        assert getattr(cfg, name) == getattr(args, name), name
