import pytest
import torch
from tensordict import TensorDict

from disc_modules.experiments.data.chunks import add_action_chunks
from disc_modules.experiments.train.trainer import BCTrainer, TrainConfig, make_replay_buffer
from disc_modules.hyper import HyperConfig
from disc_modules.keys import ACTION_KEY, EPISODE_KEY, STATE_KEY, TASK_ID_KEY
from disc_modules.policy import TargetMLPConfig
from disc_modules.presets import Preset, build_disc_policy, metaworld_obs_config

TINY = Preset(
    HyperConfig(d_model=16, num_heads=2, win_layers=1, num_steps=1, win_self_attention=False),
    TargetMLPConfig(32, 3),
)


def toy_data(n_tasks=2, episodes=4, length=12):
    """Each task's action is a fixed linear function of the state: learnable."""
    g = torch.Generator().manual_seed(0)
    rows = []
    for t in range(n_tasks):
        w = torch.randn(39, 4, generator=g) * 0.2
        for e in range(episodes):
            s = torch.randn(length, 39, generator=g)
            rows.append(
                TensorDict(
                    {
                        STATE_KEY: s,
                        ACTION_KEY: (s @ w).tanh(),
                        TASK_ID_KEY: torch.full((length,), t),
                        EPISODE_KEY: torch.full((length,), t * episodes + e),
                    },
                    [length],
                )
            )
    return add_action_chunks(torch.cat(rows), horizon=2)


def make_trainer(text_encoder, out_dir, steps, **kw):
    torch.manual_seed(0)
    policy = build_disc_policy(TINY, text_encoder, metaworld_obs_config(), action_dim=4, horizon=2)
    data = toy_data()
    buffer = make_replay_buffer(data, 16, kw.pop("sampling", "grouped"), 2)
    cfg = TrainConfig(
        steps=steps,
        batch_size=16,
        lr=3e-3,
        log_every=5,
        checkpoint_every=1000,
        logger="none",
        progress=kw.pop("progress", False),
        **kw,
    )
    return BCTrainer(policy, buffer, ["open the drawer", "push the puck"], cfg, out_dir)


def interrupted_at(trainer, step: int) -> float:
    """Train until a Ctrl-C at ``step`` (which writes checkpoints/last); the loop seconds."""
    real_step = trainer.train_step

    def ctrl_c(batch):
        if trainer.progress.step == step:
            raise KeyboardInterrupt
        return real_step(batch)

    trainer.train_step = ctrl_c
    with pytest.raises(KeyboardInterrupt):
        trainer.train()
    return trainer.progress.seconds


@pytest.mark.parametrize("sampling", ["grouped", "uniform"])
def test_loss_decreases(text_encoder, tmp_path, sampling):
    trainer = make_trainer(text_encoder, tmp_path, steps=120, sampling=sampling)
    first = torch.stack([trainer.train_step(trainer.sample()) for _ in range(5)]).mean()
    last = trainer.train()["loss"]
    assert last < 0.6 * float(first)


def test_exact_resume_from_checkpoint(text_encoder, tmp_path):
    straight = make_trainer(text_encoder, tmp_path / "a", steps=8)
    straight.train()
    reference = {k: v.clone() for k, v in straight.policy.state_dict().items()}

    interrupted_at(make_trainer(text_encoder, tmp_path / "b", steps=8), 4)
    resumed = make_trainer(text_encoder, tmp_path / "b", steps=8)
    torch.manual_seed(123)  # unrelated RNG use before resuming must not matter
    stats = resumed.train()
    assert stats["resumed"] and resumed.progress.step == 8
    for key, value in resumed.policy.state_dict().items():
        torch.testing.assert_close(value, reference[key], rtol=0, atol=0, msg=key)


def test_diagnostics_and_training_time_carry_over_a_resume(text_encoder, tmp_path):
    """The update-ratio windows logged before a Ctrl-C, and the loop time, are part of the
    checkpoint: a resumed run reports the whole run's, also one resumed at its last step."""
    straight = make_trainer(text_encoder, tmp_path / "a", steps=12)
    straight.train()
    assert [d["step"] for d in straight.diagnostics] == [5, 10]

    # the step-5 window is logged, then the checkpoint at step 7
    seconds_before = interrupted_at(make_trainer(text_encoder, tmp_path / "b", steps=12), 7)
    resumed = make_trainer(text_encoder, tmp_path / "b", steps=12)
    resumed.train()
    assert [d["step"] for d in resumed.diagnostics] == [5, 10]
    for mine, theirs in zip(resumed.diagnostics, straight.diagnostics, strict=True):
        assert mine == pytest.approx(theirs)
    assert resumed.progress.seconds > seconds_before > 0
    finished = make_trainer(text_encoder, tmp_path / "b", steps=12)
    finished.train()  # resumed at its last step: no step runs, nothing is forgotten
    assert finished.diagnostics == resumed.diagnostics
    assert finished.progress.seconds == pytest.approx(resumed.progress.seconds)


@pytest.mark.slow
def test_a_compiled_policy_trains_like_the_eager_one(text_encoder, tmp_path):
    """``TrainConfig(compile=True)`` (``compile_policy``: each child module compiled, tens
    of seconds on a CPU): the same losses and parameters as the eager policy over three
    steps on the same batches, within float tolerance, and the same state-dict keys."""
    eager = make_trainer(text_encoder, tmp_path / "eager", steps=3)
    compiled = make_trainer(text_encoder, tmp_path / "compiled", steps=3, compile=True)
    assert compiled.policy.state_dict().keys() == eager.policy.state_dict().keys()
    torch.manual_seed(1)
    batches = [eager.sample() for _ in range(3)]
    for batch in batches:
        want = eager.train_step(batch.clone())
        got = compiled.train_step(batch.clone())
        assert torch.allclose(got, want, rtol=1e-4, atol=1e-6), (got, want)
    for (name, a), b in zip(
        eager.policy.named_parameters(), compiled.policy.parameters(), strict=True
    ):
        assert torch.allclose(a, b, rtol=1e-3, atol=1e-5), name


def test_training_updates_the_policy_module_itself(text_encoder, tmp_path):
    trainer = make_trainer(text_encoder, tmp_path, steps=2)
    before = trainer.policy.hyper.win.base[0].detach().clone()
    trainer.train()
    assert not torch.equal(before, trainer.policy.hyper.win.base[0])


@pytest.mark.slow
def test_ddp_two_cpu_processes(tmp_path):
    import os
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parent.parent
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--nproc-per-node",
        "2",
        "--master-port",
        "29517",
        str(root / "tests" / "ddp_worker.py"),
        str(tmp_path),
    ]
    proc = subprocess.run(
        cmd,
        capture_output=True,
        text=True,
        timeout=300,
        cwd=root,
        env=dict(os.environ, PYTHONPATH=str(root), OMP_NUM_THREADS="1"),
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    a = torch.load(tmp_path / "params_rank0.pt", weights_only=True)
    b = torch.load(tmp_path / "params_rank1.pt", weights_only=True)
    torch.testing.assert_close(a, b, rtol=0, atol=0)  # DDP keeps the replicas identical
    assert (tmp_path / "checkpoints" / "last").exists()  # rank 0 wrote the checkpoint


def test_a_finished_run_resumed_keeps_its_training_stats(text_encoder, tmp_path):
    """Re-running a finished training (to export or evaluate again) takes no step: its
    train_stats.json keeps the last loss window and names the run that trained it."""
    import json

    from disc_modules.experiments.train.trainer import fit_and_save

    def run(command: str):
        torch.manual_seed(0)
        policy = build_disc_policy(TINY, text_encoder, metaworld_obs_config(), 4, horizon=2)
        cfg = TrainConfig(steps=6, batch_size=16, log_every=3, logger="none", progress=False)
        build = {"note": command}
        fit_and_save(policy, toy_data(), ["open the drawer", "push the puck"], cfg, tmp_path, build)
        return json.loads((tmp_path / "train_stats.json").read_text())

    trained = run("train")
    assert trained["steps_run"] == 6 and trained["loss"] == trained["loss"]  # not NaN
    again = run("again")
    assert again["steps_run"] == 0 and again["loss"] == trained["loss"]
    assert again["samples_per_s"] == trained["samples_per_s"] > 0
    assert again["trained_by"]["utc_time"] == trained["utc_time"]
    assert run("third")["trained_by"] == again["trained_by"]  # the trainer, not the last re-run


def test_the_bar_writes_plain_lines_to_a_log_file(text_encoder, tmp_path, capsys):
    """Off a terminal (pytest's capture, a log file) the bar is no stream of tqdm updates."""
    make_trainer(text_encoder, tmp_path, steps=30, progress=True).train()
    err = capsys.readouterr().err
    assert "\r" not in err and "\x1b" not in err
    lines = [line for line in err.splitlines() if line.startswith("train ")]
    assert len(lines) == 1 and lines[0].startswith("train 30/30 (100%)")  # well under 10 s
    assert "ETA" in lines[0] and "loss=" in lines[0]


def test_no_progress_line_before_the_first_logging_window(text_encoder, tmp_path, capsys):
    """``--no-progress``: a line per 10% of the steps, but none without a window's loss."""
    make_trainer(text_encoder, tmp_path, steps=12).train()  # a window every 5 steps
    out = [line for line in capsys.readouterr().out.splitlines() if line.startswith("train step")]
    assert "nan" not in "".join(out) and "samples_per_s=0," not in "".join(out)
    assert out[0].startswith("train step 5/12") and out[-1].startswith("train step 12/12")


def test_a_warm_up_past_the_last_step_is_capped():
    with pytest.warns(UserWarning, match="capped to 30 steps"):
        config = TrainConfig(steps=300, warmup_steps=500)
    assert config.warmup_steps == 30
    assert TrainConfig(steps=300, warmup_steps=299).warmup_steps == 299
