import functools
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase
from torchrl.envs.utils import check_env_specs

from disc_modules.ensemble import TemporalEnsemble
from disc_modules.experiments.envs.metaworld import config_seed, expert_policy, task_category
from disc_modules.experiments.envs.torchrl_metaworld import make_torchrl_env
from disc_modules.experiments.evaluate import (
    EvalConfig,
    evaluate_tasks,
    keep_thread_count,
    summarize,
)
from disc_modules.keys import ACTION_CHUNK_KEY, ACTION_KEY, INSTRUCTION_KEY, STATE_KEY

pytestmark = pytest.mark.metaworld
ROOT = Path(__file__).resolve().parent.parent


class ExpertChunkPolicy(TensorDictModuleBase):
    """The scripted expert as a batched TorchRL actor writing 1-step chunks."""

    def __init__(self, tasks):
        super().__init__()
        self.experts = [expert_policy(t) for t in tasks]
        self.in_keys, self.out_keys = [STATE_KEY, INSTRUCTION_KEY], [ACTION_CHUNK_KEY, ACTION_KEY]

    def forward(self, td):
        states = td.get(STATE_KEY).reshape(-1, 39).numpy()
        acts = np.stack([np.clip(e.get_action(s), -1, 1) for e, s in zip(self.experts, states)])
        chunk = torch.as_tensor(acts, dtype=torch.float32).reshape(*td.batch_size, 1, 4)
        td.set(ACTION_CHUNK_KEY, chunk)
        td.set(ACTION_KEY, chunk[..., 0, :])
        return td


def test_env_specs_and_keys():
    env = make_torchrl_env("drawer-open", [config_seed("drawer-open", 0, "eval")])
    check_env_specs(env)
    td = env.reset()
    assert td[STATE_KEY].shape == (39,) and td[INSTRUCTION_KEY] == "pull the drawer open"


@pytest.mark.parametrize("chunk_mode", ["first", "ensemble"])
def test_scripted_expert_succeeds_through_torchrl_evaluator(chunk_mode):
    tasks = ["drawer-open", "button-press"]
    fns = [lambda t=t: make_torchrl_env(t, [config_seed(t, 0, "eval")]) for t in tasks]
    result = evaluate_tasks(
        ExpertChunkPolicy(tasks),
        fns,
        tasks,
        EvalConfig(episodes_per_task=1, chunk_mode=chunk_mode),
        progress=False,
    )
    for task in tasks:
        assert result["per_task"][task]["success"] == 1.0
        assert result["per_task"][task]["mean_length"] < 500
    summary = summarize(result["per_task"], {t: task_category(t) for t in tasks})
    assert summary["overall"] == 1.0


def test_zero_policy_fails_and_is_counted_as_failure():
    class Still(ExpertChunkPolicy):
        def forward(self, td):
            chunk = torch.zeros(*td.batch_size, 1, 4)
            td.set(ACTION_CHUNK_KEY, chunk)
            td.set(ACTION_KEY, chunk[..., 0, :])
            return td

    fns = [lambda: make_torchrl_env("drawer-open", [config_seed("drawer-open", 0, "eval")])]
    result = evaluate_tasks(
        Still(["drawer-open"]),
        fns,
        ["drawer-open"],
        EvalConfig(episodes_per_task=1, max_steps=30),
        progress=False,
    )
    assert result["per_task"]["drawer-open"]["success"] == 0.0


class CountdownEnv(EnvBase):
    """A cheap task env: succeeds (terminates) at step ``length``, never if ``None``.

    Observes the id of the process stepping it (``"pid"``).
    """

    def __init__(self, length: int | None):
        super().__init__()
        self.length, self.t = length, 0
        self.observation_spec = Composite(pid=Unbounded((1,), dtype=torch.int64))
        self.action_spec = Bounded(-1.0, 1.0, (4,))
        self.reward_spec = Unbounded((1,))
        self.done_spec = Composite(
            done=Categorical(2, (1,), dtype=torch.bool),
            terminated=Categorical(2, (1,), dtype=torch.bool),
        )

    def _obs(self, done: bool) -> TensorDict:
        flag = torch.tensor([done])
        return TensorDict(pid=torch.tensor([os.getpid()]), done=flag, terminated=flag.clone())

    def _reset(self, tensordict=None):
        self.t = 0
        return self._obs(False)

    def _step(self, tensordict):
        self.t += 1
        out = self._obs(self.length is not None and self.t >= self.length)
        out.set("reward", torch.zeros(1))
        return out

    def _set_seed(self, seed):
        return seed


class PidRecorder(TensorDictModuleBase):
    """Zero 1-step chunks; records the worker pids and batch shape it is called with."""

    def __init__(self):
        super().__init__()
        self.in_keys, self.out_keys = ["pid"], [ACTION_CHUNK_KEY, ACTION_KEY]
        self.pids, self.batches = set(), set()

    def forward(self, td):
        self.pids.update(td.get("pid").reshape(-1).tolist())
        self.batches.add(tuple(td.batch_size))
        chunk = torch.zeros(*td.batch_size, 1, 4)
        td.set(ACTION_CHUNK_KEY, chunk)
        td.set(ACTION_KEY, chunk[..., 0, :])
        return td


def test_keep_thread_count_restores_the_count_as_a_decorator_and_on_error():
    @keep_thread_count()
    def changes_it(fail: bool):
        torch.set_num_threads(2)
        if fail:
            raise RuntimeError("boom")

    changes_it(False)
    assert torch.get_num_threads() == 1
    with pytest.raises(RuntimeError):
        changes_it(True)
    assert torch.get_num_threads() == 1


@pytest.mark.parametrize(
    "lengths, workers, batch",
    [
        ([3, None, 5, 2], 2, (2, 2)),  # 2 processes x 2 tasks
        ([4, None, 2], 2, (2, 2)),  # 2 x 2, the last worker topped up with a copy of task 2
    ],
)
def test_eval_workers_divide_the_tasks_among_processes(lengths, workers, batch):
    tasks = [f"task-{i}" for i in range(len(lengths))]
    fns = [functools.partial(CountdownEnv, n) for n in lengths]
    results = {}
    for num_workers in (workers, 1):
        policy = PidRecorder()
        cfg = EvalConfig(episodes_per_task=2, max_steps=8, chunk_mode="first")
        cfg.num_workers = num_workers
        results[num_workers] = evaluate_tasks(policy, fns, tasks, cfg, progress=False)
        assert torch.get_num_threads() == 1  # closing the batched env raised it; restored
        if num_workers > 1:
            assert len(policy.pids) == workers and os.getpid() not in policy.pids
            assert policy.batches == {batch}  # one policy call per step for every env
        else:
            assert policy.pids == {os.getpid()} and policy.batches == {(len(tasks),)}
    parallel, serial = results[workers]["per_task"], results[1]["per_task"]
    assert list(parallel) == tasks and parallel == serial
    for task, n in zip(tasks, lengths):
        assert parallel[task]["outcomes"] == [int(n is not None)] * 2
        assert parallel[task]["mean_length"] == (n or 8)


def test_task_env_builds_each_env_once_and_fresh_ones_after_close():
    """TorchRL's SerialEnv builds every env twice (once for its specs); ours once."""
    from torchrl.envs import SerialEnv

    from disc_modules.experiments.evaluate import make_task_env

    built = []

    def counted(length):
        built.append(length)
        return CountdownEnv(length)

    fns = [functools.partial(counted, n) for n in (2, 3)]
    SerialEnv(2, fns).rollout(1)
    assert built == [2, 3, 2, 3]  # what this guards against (TorchRL 0.15)
    built.clear()
    env = make_task_env(fns)
    assert built == [2, 3]  # specs read from the envs that will run
    first = env.rollout(5, break_when_any_done=False)
    assert built == [2, 3]
    assert first["next", "done"].squeeze(-1).tolist()[0][:3] == [False, True, False]
    env.close(raise_if_closed=False)
    env.start()  # a restart: new envs, since the old ones are closed
    assert built == [2, 3, 2, 3]
    again = env.rollout(5, break_when_any_done=False)
    assert torch.equal(again["next", "done"], first["next", "done"])
    env.close()


def test_evaluation_on_a_caller_built_env_reuses_it_and_leaves_it_open():
    """``env=``: no env is built, the same one serves many calls, and it stays open."""
    from disc_modules.experiments.evaluate import make_task_env

    built = []

    def counted(length):
        built.append(length)
        return CountdownEnv(length)

    fns = [functools.partial(counted, n) for n in (2, None, 3)]
    cfg = EvalConfig(episodes_per_task=2, max_steps=5, chunk_mode="first")
    fresh = evaluate_tasks(PidRecorder(), fns, ["a", "b", "c"], cfg, progress=False)
    assert built == [2, None, 3]
    env = make_task_env(fns)
    runs = [
        evaluate_tasks(PidRecorder(), fns, ["a", "b", "c"], cfg, progress=False, env=env)
        for _ in range(2)
    ]
    assert built == [2, None, 3] * 2  # the caller's env only, built once for both calls
    assert runs[0]["per_task"] == runs[1]["per_task"] == fresh["per_task"]
    assert not env.is_closed and torch.get_num_threads() == 1  # the caller's to close
    with keep_thread_count():  # closing changes the thread count
        env.close()
    with pytest.raises(ValueError, match="2 sub-envs for 3 tasks"):
        evaluate_tasks(PidRecorder(), fns, "abc", cfg, progress=False, env=make_task_env(fns[:2]))


class CountedUpdate(torch.nn.Module):
    """A weight parametrization that counts its evaluations (a stand-in for LoRA's)."""

    def __init__(self):
        super().__init__()
        self.calls = 0

    def forward(self, weight):
        self.calls += 1
        return weight + 1.0


class ParametrizedActor(TensorDictModuleBase):
    """Zero 1-step chunks, reading a parametrized weight at every call, ``reads`` times."""

    def __init__(self, reads: int):
        super().__init__()
        self.in_keys, self.out_keys = ["pid"], [ACTION_CHUNK_KEY, ACTION_KEY]
        self.layer, self.reads, self.steps = torch.nn.Linear(1, 1), reads, 0
        self.update = CountedUpdate()
        torch.nn.utils.parametrize.register_parametrization(self.layer, "weight", self.update)

    def forward(self, td):
        self.steps += 1
        for _ in range(self.reads):  # as Diffusion Policy reads its weights per DDIM step
            _ = self.layer.weight
        chunk = torch.zeros(*td.batch_size, 1, 4)
        td.set(ACTION_CHUNK_KEY, chunk)
        td.set(ACTION_KEY, chunk[..., 0, :])
        return td


def test_a_parametrized_weight_is_computed_once_per_evaluation_not_per_read():
    """LoRA-adapted baselines: ``W + BA`` is cached for the rollouts of one call."""
    actor = ParametrizedActor(reads=3)
    fns = [functools.partial(CountdownEnv, n) for n in (4, None)]
    cfg = EvalConfig(episodes_per_task=2, max_steps=6, chunk_mode="first")
    before = actor.update.calls  # registering the parametrization evaluates it once
    evaluate_tasks(actor, fns, ["a", "b"], cfg, progress=False)
    assert actor.steps >= 12  # two rounds of up to 6 steps
    assert actor.update.calls - before == 1, actor.update.calls - before
    _ = actor.layer.weight  # outside an evaluation the weight is computed at every read
    assert actor.update.calls - before == 2


class ScheduledEnv(CountdownEnv):
    """A :class:`CountdownEnv` whose ``k``-th episode lasts ``lengths[k % len(lengths)]``
    steps (``None``: never succeeds): a task whose configurations differ."""

    def __init__(self, lengths: list[int | None]):
        super().__init__(lengths[0])
        self.lengths, self.episode = list(lengths), 0

    def _reset(self, tensordict=None):
        self.length = self.lengths[self.episode % len(self.lengths)]
        self.episode += 1
        return super()._reset(tensordict)


@pytest.mark.parametrize("copies, workers", [(3, 1), (2, 2), (7, 1)])
def test_envs_per_task_return_each_configurations_outcome_in_order(copies, workers):
    """E envs per task, copy j on configurations j, j + E, ...: the same per-episode
    outcomes and lengths as one env per task, from E times fewer rounds of E times
    bigger policy calls; the last round's extra episodes (7 is no multiple of 2 or 3)
    are dropped."""
    from disc_modules.experiments.evaluate import configurations_of

    schedules = {  # per task: episode k's length (None: a failure, to the step limit)
        "a": [2, None, 3, 1, None, 4, 2],
        "b": [None, None, 5, 1, 1, 2, None],
    }
    episodes = 7
    cfg = EvalConfig(episodes_per_task=episodes, max_steps=6, chunk_mode="first")
    single = PidRecorder()
    one = evaluate_tasks(
        single,
        [functools.partial(ScheduledEnv, s) for s in schedules.values()],
        list(schedules),
        cfg,
        progress=False,
    )
    cfg.envs_per_task, cfg.num_workers = copies, workers
    batched = PidRecorder()
    fns = [
        functools.partial(ScheduledEnv, configurations_of(s, episodes, copies, j))
        for s in schedules.values()
        for j in range(copies)
    ]
    many = evaluate_tasks(batched, fns, list(schedules), cfg, progress=False)
    assert many["per_task"] == one["per_task"]
    for task, schedule in schedules.items():
        assert one["per_task"][task]["outcomes"] == [int(n is not None) for n in schedule]
        assert one["per_task"][task]["episodes"] == episodes
    assert single.batches == {(2,)}
    # every sub-env in one call (2 * E divides among the workers here: no padding env)
    assert {math.prod(b) for b in batched.batches} == {2 * copies}


def test_envs_per_task_refuse_a_factory_count_that_does_not_match():
    from disc_modules.experiments.evaluate import configurations_of

    fns = [functools.partial(CountdownEnv, 2)] * 4
    cfg = EvalConfig(episodes_per_task=3, max_steps=4, chunk_mode="first", envs_per_task=3)
    with pytest.raises(ValueError, match="4 env factories for 2 tasks at envs_per_task = 3"):
        evaluate_tasks(PidRecorder(), fns, ["a", "b"], cfg, progress=False)
    cfg.envs_per_task = 4
    with pytest.raises(ValueError, match=r"envs_per_task must be in \[1, episodes_per_task = 3\]"):
        evaluate_tasks(PidRecorder(), fns, ["a"], cfg, progress=False)
    assert configurations_of(["s0", "s1"], 5, 2, 0) == ["s0", "s0", "s0"]  # k = 0, 2, 4
    assert configurations_of(["s0", "s1", "s2"], 5, 2, 1) == ["s1", "s0"]  # k = 1, 3
    with pytest.raises(ValueError, match="copy must be in"):
        configurations_of(["s0"], 2, 3, 2)  # 2 episodes: copy 2 would run none


def test_evaluation_env_fns_keep_each_episodes_scene_and_wording_for_any_copy_count():
    """The library's factories (bc_metaworld.py's --eval-envs-per-task): the canonical set
    leaves the instruction to the env (its style), a paraphrase set is split like the
    seeds, and bad copy counts or set names are refused before any env is built."""
    from disc_modules.experiments.data.paraphrases import instruction_set
    from disc_modules.experiments.envs.torchrl_metaworld import evaluation_env_fns

    def episodes(copies, instructions):
        fns = evaluation_env_fns(
            ["reach", "door-lock"], 5, None, "name", envs_per_task=copies, seed_offset=3,
            instructions=instructions,
        )  # fmt: skip
        assert len(fns) == 2 * copies
        assert all(f.instruction_style == "name" for f in fns)
        per_task: dict = {}
        for i, f in enumerate(fns):
            wording = f.instructions
            for r, seed in enumerate(f.seeds):
                pair = (seed, None if wording is None else wording[r])
                per_task.setdefault(f.task, {})[r * copies + i % copies] = pair
        return {t: [e[k] for k in sorted(e)] for t, e in per_task.items()}

    canonical = episodes(1, "canonical")
    assert canonical["reach"] == [(config_seed("reach", k, "eval"), None) for k in range(3, 8)]
    assert episodes(2, "canonical") == canonical
    heldout = episodes(1, "heldout")
    assert [w for _, w in heldout["door-lock"]] == instruction_set("door-lock", "heldout")[:5]
    assert episodes(4, "heldout") == heldout == episodes(5, "heldout")
    for bad in (0, 6):
        with pytest.raises(ValueError, match=r"1 <= envs_per_task <= episodes"):
            evaluation_env_fns(["reach"], 5, envs_per_task=bad)
    with pytest.raises(ValueError, match="Unknown instruction set 'test'"):
        evaluation_env_fns(["reach"], 5, instructions="test")


@pytest.mark.parametrize("workers", [1, 2])  # 2: a ParallelEnv [2, 2] with one padding env
def test_eval_progress_advances_per_finished_episode(monkeypatch, workers):
    """Three tasks ending at steps 2, 4 and never: the bar moves as each one ends."""
    updates = []

    class Bar:
        def __init__(self, total=None, disable=False, **_):
            self.total = total

        def update(self, n=1):
            if n:
                updates.append(n)

        def close(self):
            pass

    monkeypatch.setattr("tqdm.auto.tqdm", Bar)
    fns = [functools.partial(CountdownEnv, n) for n in (2, 4, None)]
    cfg = EvalConfig(episodes_per_task=2, max_steps=6, chunk_mode="first")
    cfg.num_workers = workers
    result = evaluate_tasks(PidRecorder(), fns, ["a", "b", "c"], cfg, progress=True)
    assert [t["outcomes"] for t in result["per_task"].values()] == [[1, 1], [1, 1], [0, 0]]
    # per round: the two successes one by one, then the truncated one at the round's end
    assert updates == [1, 1, 1] * 2


def test_temporal_ensemble_averages_aligned_predictions():
    class Counter(TensorDictModuleBase):
        def __init__(self):
            super().__init__()
            self.t = 0
            self.in_keys, self.out_keys = [STATE_KEY], [ACTION_CHUNK_KEY, ACTION_KEY]

        def forward(self, td):
            # chunk predicted at time t proposes value t + 10 * k for step t + k
            chunk = (self.t + 10 * torch.arange(3.0)).reshape(1, 3, 1)
            self.t += 1
            td.set(ACTION_CHUNK_KEY, chunk)
            td.set(ACTION_KEY, chunk[:, 0])
            return td

    ens = TemporalEnsemble(Counter(), decay=0.0)

    def td(init):
        return TensorDict({STATE_KEY: torch.zeros(1, 1), "is_init": torch.tensor([[init]])}, [1])  # noqa: E731

    assert ens(td(True))[ACTION_KEY].item() == 0.0  # only the chunk of t=0
    # t=1: own chunk says 1, chunk of t=0 says 0 + 10 -> mean 5.5
    assert ens(td(False))[ACTION_KEY].item() == pytest.approx(5.5)
    # t=2: 2, 1 + 10, 0 + 20 -> 11
    assert ens(td(False))[ACTION_KEY].item() == pytest.approx(11.0)
    assert ens(td(True))[ACTION_KEY].item() == 3.0  # history cleared at a new episode


@pytest.mark.slow
def test_recipe_smoke_run_writes_results(tmp_path):
    results = tmp_path / "res.json"
    cmd = [
        sys.executable,
        str(ROOT / "recipes" / "bc_metaworld.py"),
        "--tasks",
        "drawer-open",
        "button-press",
        "--demos",
        "2",
        "--steps",
        "3",
        "--batch-size",
        "8",
        "--tasks-per-batch",
        "2",
        "--warmup-steps",
        "1",
        "--eval-episodes",
        "1",
        "--data-dir",
        str(tmp_path / "demos"),
        "--out-dir",
        str(tmp_path / "run"),
        "--results",
        str(results),
        "--no-progress",
        "--threads",
        "1",
        "--logger",
        "csv",
        "--seed",
        "3",
    ]
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=tmp_path, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    record = json.loads(results.read_text())
    assert set(record["per_task"]) == {"drawer-open", "button-press"}
    assert 0.0 <= record["overall"] <= 1.0 and record["episodes_per_task"] == 1
    for field in ("command", "git_commit", "machine", "seeds", "per_category"):
        assert field in record
    assert record["preset"] == "cpu_g4"  # --preset auto, resolved on a CPU
    # the whole run's time and its parts: demos collected here, then training, evaluation
    assert 0 < record["collect_seconds"] < record["train_seconds"] < record["wall_seconds"]
    assert record["eval_seconds"] < record["wall_seconds"]
    assert "whole run" in results.with_suffix(".md").read_text()
    assert (tmp_path / "run" / "policy.safetensors").exists()
    # the same command with the same --seed on the same demos: bit-identical weights
    twin = [tmp_path / "twin" if a == str(tmp_path / "run") else a for a in cmd]
    twin = [str(tmp_path / "twin.json") if a == str(results) else str(a) for a in twin]
    proc = subprocess.run(twin, capture_output=True, text=True, timeout=600, cwd=tmp_path, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert (tmp_path / "twin" / "policy.safetensors").read_bytes() == (
        tmp_path / "run" / "policy.safetensors"
    ).read_bytes()
    # rerunning into the same results file is refused before any work
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=tmp_path, env=env)
    assert proc.returncode != 0 and "--overwrite" in proc.stderr
    # --eval-only on the saved policy reproduces the same numbers
    proc = subprocess.run(
        cmd[:2]
        + [
            "--tasks",
            "drawer-open",
            "button-press",
            "--eval-only",
            "--checkpoint",
            str(tmp_path / "run" / "policy.safetensors"),
            "--eval-episodes",
            "1",
            "--results",
            str(tmp_path / "again.json"),
            "--no-progress",
            "--threads",
            "1",
            "--video-tasks",
            "button-press",
            "--out-dir",
            str(tmp_path / "again"),
        ],
        capture_output=True,
        text=True,
        timeout=600,
        cwd=tmp_path,
        env=env,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    again = json.loads((tmp_path / "again.json").read_text())
    assert again["per_task"] == record["per_task"]
    # it records the file's training seed, not its own --seed default (0)
    assert again["seeds"]["train_seed"] == record["seeds"]["train_seed"] == 3
    # the filmed episode is the first evaluation episode of that task: same length
    (video,) = again["videos"]
    assert video["task"] == "button-press" and Path(video["path"]).exists()
    assert video["steps"] == int(again["per_task"]["button-press"]["mean_length"])
    import av

    with av.open(video["path"]) as container:
        assert sum(1 for _ in container.decode(video=0)) == video["steps"] + 1
    # an --eval-only --seed that contradicts the file is refused before any work
    proc = subprocess.run(
        cmd[:2]
        + ["--eval-only", "--checkpoint", str(tmp_path / "run" / "policy.safetensors")]
        + ["--seed", "4", "--results", str(tmp_path / "seed4.json"), "--threads", "1"],
        capture_output=True,
        text=True,
        timeout=600,
        cwd=tmp_path,
        env=env,
    )
    assert proc.returncode != 0 and "trained with seed 3" in proc.stderr
