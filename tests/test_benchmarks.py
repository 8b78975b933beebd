"""The benchmarks run in a tiny mode and write valid JSON with every field present (no timing asserted)."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
pytestmark = pytest.mark.slow


def run(script: str, out: Path, *extra: str) -> dict:
    proc = subprocess.run(
        [
            sys.executable,
            str(ROOT / "benchmarks" / script),
            "--tiny",
            "--device",
            "cpu",
            "--output",
            str(out),
            *extra,
        ],
        capture_output=True,
        text=True,
        timeout=600,
        cwd=ROOT,
        env={**__import__("os").environ, "OMP_NUM_THREADS": "1"},
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(out.read_text())


def test_latency_generation_rounds_tiny(tmp_path):
    r = run("latency.py", tmp_path / "gen.json", "--generation-only", "--runs", "3")
    keys = ("per_instruction_one_at_a_time", "per_instruction_chunked", "per_instruction_one_batch")
    for key in keys:
        assert r[key]["median_ms"] > 0 and r[key]["runs"] == 3
    alone, chunked = (r[k]["median_ms"] for k in keys[:2])
    assert r["chunked_over_alone"] == chunked / alone
    assert r["instructions"] == 10 and r[keys[0]]["unit"].endswith("10 instructions")
    assert "relative to one at a time" in (tmp_path / "gen.md").read_text()


@pytest.fixture(scope="module")
def gpu_check_tiny(tmp_path_factory):
    """One ``benchmarks/gpu_check.sh --tiny`` run (~1.5 min) whose throughput and latency
    files the tiny-benchmark tests below read: the same commands they used to run apart."""
    out = tmp_path_factory.mktemp("gpu_check")
    proc = subprocess.run(
        ["bash", str(ROOT / "benchmarks" / "gpu_check.sh"), "--tiny", str(out)],
        capture_output=True,
        text=True,
        timeout=600,
        cwd=ROOT,
        env={**__import__("os").environ, "OMP_NUM_THREADS": "1"},
    )
    return out, proc


def test_latency_tiny(gpu_check_tiny):
    # the cpu preset (gpu_check --tiny): its generation is ~4x cheaper than the paper's
    out, proc = gpu_check_tiny
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-2000:]
    r = json.loads((out / "latency.json").read_text())
    for key in (
        "generation_1",
        "generation_90",
        "target_step_b1",
        "control_step_disc",
        "control_step_octo",
        "control_step_dp",
        "text_encoding_1_ms",
        "obs_encoding_b1",
        "head_disc",
        "head_octo",
        "head_dp",
    ):
        assert r[key]["median_ms"] > 0 and r[key]["iqr_ms"] >= 0 and r[key]["runs"] >= 3
    assert set(r["sizes"]) == {"disc", "octo", "dp"} and set(r["ratios"]) == {
        "disc_over_octo",
        "disc_over_dp",
        "head_disc_over_octo",
        "head_disc_over_dp",
    }
    for key in ("command", "git_commit", "machine"):
        assert key in r
    assert r["preset"] == "cpu" and (out / "latency.md").exists()


# The parent process measured in a subprocess per configuration; these four cover its
# table fields (the grouped/per-sample ratio, saved activations, inference time). The
# other configurations are measured in this process by the next test: a child's imports
# cost ~12 s each here, and 11 of them made this the suite's second-slowest test.
PARENT_CONFIGS = ("disc/per_sample", "disc/grouped_k8", "octo", "target/baddbmm")


def test_throughput_tiny(gpu_check_tiny):
    # gpu_check --tiny runs throughput.py --tiny --configs PARENT_CONFIGS --dtype bf16
    out, proc = gpu_check_tiny
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-2000:]
    r = json.loads((out / "throughput.json").read_text())
    assert tuple(r["rows"]) == PARENT_CONFIGS
    assert r["dtype"] == "bf16"  # asked for; a CPU step runs fp32 all the same (the trainer's rule)
    for name, row in r["rows"].items():
        assert row["samples_per_s"] > 0 and row["trainable_params"] > 0, name
        assert row["gflop_per_step"] > 0 and row["matmul_gflops"] > 0, name
        assert 0 < row["fraction_of_matmul_rate"], name
        assert row["peak_memory_mb"] > 0, name  # each configuration in its own process
        assert row["matmul_n"] == 512, name  # --tiny's size for the machine's rate
        assert row["autocast"] == row["matmul_dtype"] == "float32", name
    for name in ("disc/per_sample", "disc/grouped_k8", "octo"):
        assert r["rows"][name]["saved_for_backward_mb"] > 0, name
    assert r["rows"]["target/baddbmm"]["inference_ms"] > 0
    assert r["grouped_over_per_sample"] > 0 and "command" in r
    assert "disc/grouped_k8" in (out / "throughput.md").read_text()
    # the default DISC row runs the entry points' default T (WIN only at the CPU presets)
    assert r["rows"]["disc/grouped_k8"]["num_steps"] == 0
    octo, disc = r["rows"]["octo"], r["rows"]["disc/grouped_k8"]
    ratio = r["step_over_disc"]["octo"]
    assert ratio["measured"] == pytest.approx(octo["step_ms"] / disc["step_ms"])
    rates = octo["matmul_gflops"] / disc["matmul_gflops"]
    assert ratio["rate_scaled"] == pytest.approx(ratio["measured"] * rates)


def _throughput_module():
    import importlib.util

    spec = importlib.util.spec_from_file_location(
        "throughput", ROOT / "benchmarks" / "throughput.py"
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_every_throughput_configuration_measures(capsys):
    """Each configuration the parent does not cover above, run as its child would be."""
    module = _throughput_module()
    widths = json.dumps(module.matched_widths(type("Args", (), {"tiny": True})()))
    for name in module.CONFIGS:
        if name in PARENT_CONFIGS:
            continue
        capsys.readouterr()
        module.main(["--tiny", "--device", "cpu", "--one", name, "--widths-json", widths])
        row = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
        assert row["samples_per_s"] > 0 and row["trainable_params"] > 0, name
        assert row["gflop_per_step"] > 0 and 0 < row["fraction_of_matmul_rate"], name
    # a --refinement-steps row: the grouped step with T refinement steps (0 = WIN only)
    flops = {}
    for steps in (0, 1):
        module.main(["--tiny", "--device", "cpu", "--one", "disc/grouped_k8", "--widths-json",
                     widths, "--num-steps", str(steps)])  # fmt: skip
        flops[steps] = json.loads(capsys.readouterr().out.strip().splitlines()[-1])[
            "gflop_per_step"
        ]
    assert 0 < flops[0] < flops[1]  # a refinement step adds work


def test_throughput_dtype_is_bf16_autocast_on_cuda_only_and_recorded_per_row(capsys):
    import torch

    module = _throughput_module()
    args = lambda dtype: type("Args", (), {"dtype": dtype})()  # noqa: E731
    assert module.autocast_dtype(args("bf16"), torch.device("cuda")) == torch.bfloat16
    assert module.autocast_dtype(args("fp32"), torch.device("cuda")) == torch.float32
    assert module.autocast_dtype(args("bf16"), torch.device("cpu")) == torch.float32
    widths = json.dumps(module.matched_widths(type("Args", (), {"tiny": True})()))
    argv = ["--tiny", "--device", "cpu", "--one", "target/baddbmm", "--widths-json", widths]
    capsys.readouterr()
    module.main([*argv, "--dtype", "fp32"])
    row = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert row["autocast"] == "float32" and row["inference_ms"] > 0
    with pytest.raises(SystemExit):
        module.main([*argv, "--dtype", "fp16"])  # argparse refuses it before any work


def test_gpu_check_tiny_runs_every_step_on_the_cpu_and_writes_its_summary(gpu_check_tiny):
    """``benchmarks/gpu_check.sh --tiny``: the GPU check's steps at CPU size, in order,
    each PASS, and at most the 8 files a device run can bring back."""
    tmp_path, proc = gpu_check_tiny
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-2000:]
    summary = json.loads((tmp_path / "summary.json").read_text())
    names = [step["name"] for step in summary["steps"]]
    assert names == ["env", "cuda_tests", "throughput", "latency", "pixel_fit"]
    assert summary["mode"] == "tiny" and summary["passed"]
    for step in summary["steps"]:
        assert step["status"] == "PASS" and step["wall_s"] > 0, step
    latency = next(s for s in summary["steps"] if s["name"] == "latency")["details"]
    assert set(latency["measured_over_paper"]) >= {"control_step_disc", "generation_1"}
    fit = json.loads((tmp_path / "pixel_fit.json").read_text())
    assert fit["went_down"] and len(fit["losses"]) >= 2
    files = sorted(p.name for p in tmp_path.iterdir())
    assert len(files) <= 8 and "gpu_check.log" in files and "throughput.json" in files
    assert "=== [pixel_fit] PASS" in proc.stdout


def test_attention_flops_follow_the_op_signatures():
    module = _throughput_module()

    class Event:
        def __init__(self, name, shapes):
            self.name, self.input_shapes = name, shapes

    q, k = [2, 4, 10, 16], [2, 4, 30, 16]
    fwd = module._sdpa_flops(Event("aten::_scaled_dot_product_flash_attention_for_cpu", [q, k, k]))
    assert fwd == 4 * 2 * 4 * 10 * 30 * 16
    bwd = module._sdpa_flops(
        Event("aten::_scaled_dot_product_flash_attention_for_cpu_backward", [q, q, k, k])
    )
    assert bwd == 2 * fwd


def test_demo_fit_measures_the_chunk_error_on_valid_steps_only():
    import importlib.util

    import torch
    from tensordict import TensorDict

    from disc_modules.keys import ACTION_CHUNK_KEY, ACTION_IS_PAD_KEY, STATE_KEY

    spec = importlib.util.spec_from_file_location("_demo_fit", ROOT / "benchmarks" / "demo_fit.py")
    demo_fit = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(demo_fit)
    chunk = torch.ones(3, 2, 4)
    pad = torch.tensor([[False, False], [False, True], [False, True]])
    batch = TensorDict(
        {STATE_KEY: torch.zeros(3, 5), ACTION_CHUNK_KEY: chunk, ACTION_IS_PAD_KEY: pad}, [3]
    )

    def predicts(value):
        def policy(td):
            out = torch.full((3, 2, 4), float(value))
            out[1, 1] = 100.0  # a padded step: must not count
            return td.set(ACTION_CHUNK_KEY, out)

        return policy

    exact = demo_fit.chunk_errors(predicts(1.0), batch, ["a"] * 3)
    assert exact == {"chunk_mse": 0.0, "first_action_mse": 0.0}
    zero = demo_fit.chunk_errors(predicts(0.0), batch, ["a"] * 3)
    assert zero == {"chunk_mse": 1.0, "first_action_mse": 1.0}
    pad[1, 1] = False  # now the 100 counts: one of 5 valid steps, 99**2 each of 4 dims
    wrong = demo_fit.chunk_errors(predicts(1.0), batch, ["a"] * 3)
    assert wrong["chunk_mse"] == pytest.approx(99.0**2 / 5)


@pytest.mark.metaworld
def test_near_misses_reads_distances_from_rollouts_and_summarises_the_failed_ones():
    import importlib.util

    import numpy as np
    import torch

    spec = importlib.util.spec_from_file_location("_near", ROOT / "benchmarks" / "near_misses.py")
    near = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(near)
    from disc_modules.experiments.envs.metaworld import MetaWorldConfig, config_seed, make_gym_env
    from disc_modules.experiments.envs.torchrl_metaworld import make_torchrl_env

    seed = config_seed("reach", 0, "eval")
    (expert,) = near.expert_episodes("reach", [seed], 200)
    assert expert["success"] and expert["final_obj_to_target"] <= 0.05  # reach's threshold

    def still(td):  # the arm does not move
        return td.set("action", torch.zeros(4))

    env = make_torchrl_env("reach", [seed], MetaWorldConfig(max_steps=10), diagnostics=True)
    (stopped,) = near.rollouts(env, still, 1, 10)
    assert not env.is_closed  # the caller owns the env
    env.close()
    assert not stopped["success"] and stopped["steps"] == 10
    assert stopped["min_hand_to_goal"] == pytest.approx(stopped["final_hand_to_goal"], abs=1e-3)
    # the env's distance is Meta-World's own: the plain gym env's info on the same steps
    gym_env = make_gym_env("reach", MetaWorldConfig(max_steps=10))
    gym_env.seed(seed)
    gym_env.reset()
    for _ in range(10):
        *_, info = gym_env.step(np.zeros(4))
    gym_env.close()
    assert stopped["final_obj_to_target"] == pytest.approx(info["obj_to_target"], rel=1e-5)
    # the gripper centre (reach's test point) is a few cm from the hand the observation reports
    assert 0.03 < expert["gripper_to_hand"] < 0.06
    summary = near.summarise([expert, stopped, {**stopped, "min_obj_to_target": 1.0}])
    assert summary["success"] == pytest.approx(1 / 3) and summary["failed"] == 2
    assert summary["failed_median_min_obj_to_target"] == pytest.approx(
        (stopped["min_obj_to_target"] + 1.0) / 2
    )
    # the offset is summarised over every episode, failed or not
    offsets = [expert["gripper_to_hand"], stopped["gripper_to_hand"], stopped["gripper_to_hand"]]
    assert summary["median_gripper_to_hand"] == pytest.approx(sorted(offsets)[1])
    from disc_modules.experiments.provenance import provenance

    record = {**provenance(), "episodes": 3, "ensemble_decay": -0.5,
              "tasks": {"reach": {"disc": summary}}}  # fmt: skip
    assert f"sits {100 * summary['median_gripper_to_hand']:.1f} cm" in near.markdown(record)


@pytest.mark.metaworld
def test_env_reuse_times_fresh_and_reused_envs_and_refuses_differing_outcomes():
    import functools
    import importlib.util

    from disc_modules.experiments.evaluate import EvalConfig
    from tests.test_eval import CountdownEnv, PidRecorder

    spec = importlib.util.spec_from_file_location(
        "_env_reuse", ROOT / "benchmarks" / "env_reuse.py"
    )
    env_reuse = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(env_reuse)
    cfg = EvalConfig(episodes_per_task=1, max_steps=4, chunk_mode="first")
    fns = [functools.partial(CountdownEnv, n) for n in (2, None, 3)]
    out = env_reuse.time_repeats(PidRecorder(), fns, 2, cfg)
    assert len(out["fresh_seconds"]) == len(out["reused_seconds"]) == 2
    assert out["successes"] == 2

    class FirstEpisodeOnly(CountdownEnv):
        """Succeeds in its first episode only: a reused env would change the outcome."""

        episodes = 0

        def _reset(self, tensordict=None):
            self.episodes += 1
            self.length = 2 if self.episodes == 1 else None
            return super()._reset(tensordict)

    with pytest.raises(SystemExit, match="other outcomes"):
        env_reuse.time_repeats(PidRecorder(), [functools.partial(FirstEpisodeOnly, 2)], 2, cfg)


def test_eval_batch_times_each_envs_per_task_and_refuses_differing_outcomes(tmp_path, monkeypatch):
    """A deterministic policy gives the same episodes at E = 1 and E = 2 (the benchmark
    says so and records both timings); outcomes that differ stop it with an error."""
    import importlib.util

    spec = importlib.util.spec_from_file_location(
        "_eval_batch", ROOT / "benchmarks" / "eval_batch.py"
    )
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    tasks = ["red-block-in-yellow-bowl", "green-block-in-white-bowl"]
    argv = ["--policy", "film", "--tasks", *tasks, "--episodes", "3", "--max-steps", "4",
            "--envs-per-task", "1", "2", "--repeats", "1", "--threads", "1"]  # fmt: skip
    record = bench.main([*argv, "--results", str(tmp_path / "b.json")])
    assert record["outcomes_equal"] and set(record["median_seconds"]) == {"1", "2"}
    assert json.loads((tmp_path / "b.json").read_text())["episodes_per_task"] == 3
    assert "speed-up over E = 1" in (tmp_path / "b.md").read_text()
    real = bench.evaluate_tasks

    def other_at_two(policy, fns, names, config, **kw):
        out = real(policy, fns, names, config, **kw)
        if config.envs_per_task == 2:
            out["per_task"][names[0]]["outcomes"][0] ^= 1
        return out

    monkeypatch.setattr(bench, "evaluate_tasks", other_at_two)
    with pytest.raises(SystemExit, match="other outcomes at another E"):
        bench.main([*argv, "--results", str(tmp_path / "c.json")])


def test_env_batch_times_both_envs_and_refuses_differing_outcomes(tmp_path, monkeypatch):
    """The packaged ML45 DISC release gives the same episodes on the SerialEnv and the batch
    env (the benchmark records both timings); outcomes that differ stop it."""
    import importlib.util

    spec = importlib.util.spec_from_file_location(
        "_env_batch", ROOT / "benchmarks" / "env_batch.py"
    )
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    argv = ["--tasks", "reach", "door-lock", "--episodes", "2", "--max-steps", "30",
            "--repeats", "1", "--threads", "1"]  # fmt: skip
    record = bench.main([*argv, "--results", str(tmp_path / "b.json")])
    assert set(record["median_seconds"]) == {"serial", "batch"} and record["ratio"] > 0
    assert record["env_steps"] > 0 and set(record["outcomes"]) == {"reach", "door-lock"}
    assert "`MetaWorldBatchEnv` (default)" in (tmp_path / "b.md").read_text()
    real = bench.evaluate_tasks

    def other_on_the_batch_env(policy, fns, names, config, env=None, **kw):
        out = real(policy, fns, names, config, env=env, **kw)
        if type(env).__name__ == "MetaWorldBatchEnv":
            out["per_task"][names[0]]["outcomes"][0] ^= 1
        return out

    monkeypatch.setattr(bench, "evaluate_tasks", other_on_the_batch_env)
    with pytest.raises(SystemExit, match="the batch env gave other outcomes"):
        bench.main([*argv, "--results", str(tmp_path / "c.json")])


def test_shared_run_options_refuse_bad_values_before_any_work(tmp_path, monkeypatch):
    import argparse

    import torch

    monkeypatch.syspath_prepend(str(ROOT))  # undone after the test
    from benchmarks._cli import add_run_options, apply_run_options

    existing = tmp_path / "done.json"
    existing.write_text("{}")
    parser = argparse.ArgumentParser()
    add_run_options(parser, results=str(existing), repeats=3)
    with pytest.raises(SystemExit) as stop:
        apply_run_options(parser, parser.parse_args([]))  # a result exists, no --overwrite
    assert stop.value.code == 2
    with pytest.raises(SystemExit):
        apply_run_options(parser, parser.parse_args(["--overwrite", "--repeats", "0"]))
    threads = torch.get_num_threads()
    try:
        args = parser.parse_args(["--overwrite", "--threads", "1"])
        apply_run_options(parser, args)
        assert torch.get_num_threads() == 1 and args.checkpoint == "metaworld-ml45-state"
    finally:
        torch.set_num_threads(threads)
    assert existing.read_text() == "{}"


def test_lora_eval_times_the_three_variants_and_refuses_differing_actions(tmp_path, monkeypatch):
    """On a small Diffusion Policy file: the adapters change the actions, caching them
    does not (the benchmark checks both); cached actions that differ stop it."""
    import torch

    from disc_modules.io import save_policy
    from disc_modules.language import FrozenTextEncoder
    from disc_modules.policies import build_policy
    from disc_modules.presets import metaworld_obs_config

    dp = build_policy(
        "dp", FrozenTextEncoder.from_config(), metaworld_obs_config(), 4, 8, "cpu", 16
    )
    with torch.no_grad():  # a trained-looking file: no zero-initialised output layer
        g = torch.Generator().manual_seed(0)
        for p in dp.parameters():
            p.add_(0.05 * torch.randn(p.shape, generator=g))
    checkpoint = save_policy(dp, tmp_path / "dp.safetensors", {"preset": "cpu", "width": 16})
    import importlib.util

    spec = importlib.util.spec_from_file_location(
        "_lora_eval", ROOT / "benchmarks" / "lora_eval.py"
    )
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    argv = ["--batch", "2", "--inference-steps", "2", "--repeats", "1", "--threads", "1",
            "--checkpoint", str(checkpoint)]  # fmt: skip
    record = bench.main([*argv, "--results", str(tmp_path / "b.json")])
    assert set(record["median_ms"]) == set(bench.VARIANTS) and record["lora_rank"] >= 1
    assert record["policy"] == "DiffusionPolicy" and record["inference_steps"] == 2
    md = (tmp_path / "b.md").read_text()
    assert "same actions" in md and "Batch 2, 2 DDIM steps, LoRA rank" in md
    real = bench.act

    def off_when_cached(policy, td, cached):
        chunk = real(policy, td, cached)
        return chunk + 1 if cached else chunk

    monkeypatch.setattr(bench, "act", off_when_cached)
    with pytest.raises(SystemExit, match="cached LoRA weights gave other actions"):
        bench.main([*argv, "--results", str(tmp_path / "c.json")])


def test_a_compiled_row_is_timed_alternately_with_its_eager_twin():
    """``_timed_pair`` (the ``--compile`` rows): one warm-up each, then ``steps`` pairs whose
    order alternates, and the ratio is the median of the per-pair ratios."""
    import torch

    module = _throughput_module()
    calls = []
    fast = lambda: calls.append("fast")  # noqa: E731
    slow = lambda: calls.append("slow") or sum(range(300_000))  # noqa: E731
    fn_s, other_s, ratio = module._timed_pair(fast, slow, 6, torch.device("cpu"))
    assert calls[:2] == ["fast", "slow"]  # the warm-up
    pairs = [tuple(calls[i : i + 2]) for i in range(2, len(calls), 2)]
    assert pairs == [("slow", "fast"), ("fast", "slow")] * 3
    assert 0 < fn_s < other_s and 0 < ratio < 1
