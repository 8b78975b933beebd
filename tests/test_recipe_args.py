"""Recipe flags reach the model they build (no simulator, no training)."""

import importlib.util
import json
import sys
from pathlib import Path

import pytest
import torch

from disc_modules.experiments.cli import parse_dataclass
from disc_modules.experiments.study import RunSpec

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
    # nor is a results record of it reused by a study cell
    cell = RunSpec("octo", "bc_metaworld", {"policy": "octo", "tasks": ["reach"]})
    record = {"args": {**old, "policy": "octo"}, "preset": "cpu_g4"}  # no revision: 1
    assert cell.differences(record) == [
        "policy_revision: 1 there, 2 here (the octo policy's definition changed)"
    ]
    assert cell.matches({**record, "policy_revision": 2})
    film = RunSpec("film", "bc_metaworld", {"policy": "film", "tasks": ["reach"]})
    assert film.matches({**record, "args": {**old, "policy": "film"}})  # FiLM's is unchanged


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
    # a results record that says `auto` is reused for the sizes it resolved to
    cell = RunSpec("disc", "bc_metaworld", {"tasks": ["reach"], "preset": "cpu_g4"})
    legacy = {**old, "preset": "auto", "num_steps": 0, "device": "cpu"}
    record = {"args": legacy, "policy_revision": 1, "machine": {"cuda": None}}
    assert cell.differences(record) == ["preset: 'cpu' there, 'cpu_g4' here"]
    assert cell.matches({**record, "preset": "cpu_g4"})  # recorded resolved since cpu_g4


def test_a_study_cell_reads_device_auto_as_the_device_it_resolves_to():
    """A record made with `--device cpu` on a CPU box is the run `--device auto` makes there
    (and a CUDA record is not), while other settings still count."""
    from disc_modules.experiments.cli import device_type

    here = "cuda" if torch.cuda.is_available() else "cpu"
    other = "cpu" if here == "cuda" else "cuda"
    assert device_type("auto") == here and device_type("cuda:1") == "cuda"
    cell = RunSpec("d", "bc_metaworld", {"device": "auto", "steps": 500})
    # a record of today's recipe holds its resolved T (WIN only on a CPU, T = 1 at paper)
    done = {**cell.result_settings(), "num_steps": 0 if here == "cpu" else 1,
            "preset": "cpu_g4" if here == "cpu" else "paper"}  # fmt: skip
    record = {"args": {**done, "device": here}, "policy_revision": 1}
    assert cell.matches(record)
    assert not cell.matches({**record, "args": {**done, "device": other}})
    assert not cell.matches({**record, "args": {**done, "device": here, "steps": 400}})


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
    # a record of that ablated DISC is not a study cell's plain DISC
    cell = RunSpec("disc", "bc_metaworld", {"tasks": ["reach"], "preset": "cpu", "num_steps": 0})
    run = {**_asdict_args(args), "eval_only": False, "steps": cell.defaults()["steps"]}
    record = {"args": run, "preset": "cpu", "policy_revision": 1}
    assert "rows_per_token: 4 there, None here" in cell.differences(record)
    assert cell.matches({**record, "args": {**run, "rows_per_token": None}})
    # a record without a count ran the earlier default T = 1: not today's WIN-only DISC
    before = {**run, "rows_per_token": None, "num_steps": None}
    assert any(d.startswith("num_steps") for d in cell.differences({**record, "args": before}))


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
