"""Few-shot adaptation of a generated target policy (the paper's Algorithm 2).

DISC adapts to a new task by fine-tuning only the parameters its hypernetwork
generates for the task's instruction: ``theta = H(instruction)`` is detached,
its leaves become trainable tensors, and Adam minimises the behaviour-cloning
loss of the target policy ``pi_theta`` on K demonstrations. The hypernetwork,
the observation encoder and every other weight of the policy stay frozen (they
receive no gradient and are not changed).

* :class:`AdaptConfig` - steps, Adam learning rate, batch size, evaluation
  steps, the starting point and the seed;
* :func:`initial_params` - the starting ``theta``: ``"generated"`` (the
  instruction's), ``"random"`` (the target's own default initialisation) or
  ``"unrelated"`` (generated from another instruction, e.g. the one
  :func:`least_similar_instruction` picks);
* :func:`select_demos` - a seeded subset of K whole demonstrations;
* :func:`adapt` - the fine-tuning loop, calling back at chosen steps;
* :func:`bc_loss` - the BC loss of parameters on demonstrations;
* :class:`AdaptedPolicy` - a TorchRL actor acting with the adapted parameters.

The loss is TorchRL's ``BCLoss`` (l2 on the action chunk, padded steps
masked), the loss the trainer uses (:mod:`disc_modules.experiments.train.trainer`), run on a
small actor whose only parameters are the target's. Observation features are
computed once, without gradients, with the policy in eval mode (no image
augmentation): the encoder is frozen, so they are the same at every step.

Example:
    >>> params = adapt(policy, "turn the lock on the door to lock it", demos,
    ...                AdaptConfig(steps=200, eval_at=(0, 200), shots=5, seed=0))
    >>> actor = AdaptedPolicy(policy, params)  # for evaluate_tasks / TemporalEnsemble

Entangled baselines (FiLM, Octo-style, Diffusion Policy) have no generated
parameters; they adapt with LoRA adapters on the same protocol
(:func:`disc_modules.experiments.adapt_lora.adapt_lora`).
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import TensorDictModuleBase
from torch import nn

from disc_modules.experiments.data.chunks import add_action_chunks
from disc_modules.keys import (
    ACTION_CHUNK_KEY,
    ACTION_IS_PAD_KEY,
    EPISODE_KEY,
    OBS_FEATURES_KEY,
)
from disc_modules.policy import DISCPolicy
from disc_modules.target import TargetSpec, apply_per_task

__all__ = [
    "INITS",
    "AdaptConfig",
    "AdaptedPolicy",
    "adapt",
    "bc_loss",
    "check_adaptable",
    "initial_params",
    "least_similar_instruction",
    "select_demos",
]

#: Starting points of the adaptation (see :func:`initial_params`).
INITS = ("generated", "random", "unrelated")

# Independent random streams drawn from one seed (see AdaptConfig.seed).
_STREAMS = {"demos": 0, "init": 1, "batches": 2}


def _generator(seed: int, stream: str) -> torch.Generator:
    return torch.Generator().manual_seed(len(_STREAMS) * seed + _STREAMS[stream])


@dataclass
class AdaptConfig:
    """Few-shot adaptation settings.

    Attributes:
        steps: Adam updates of the target parameters.
        lr: Adam learning rate (Adam as the paper's Algorithm 2). Default
            ``1e-4``, the paper's training rate: with one demonstration (~150
            transitions) 1000 steps of 64 are ~400 epochs, so a larger step
            mostly reaches the over-fitted regime sooner; every starting point
            gets the same rate, which keeps the comparison of ``init`` fair. Not
            tuned (``--lr`` in ``recipes/fewshot_metaworld.py``).
        batch_size: transitions per update; a batch holds ``min(batch_size, N)``
            distinct transitions of the N in the demonstrations ("batches of at
            most 64 transitions").
        eval_at: steps at which :func:`adapt` calls ``on_eval`` (``0``: before
            any update), each in ``[0, steps]``.
        init: starting point, one of :data:`INITS` (see :func:`initial_params`).
        shots: K, the number of demonstrations :func:`adapt` draws from the
            ones it is given (:func:`select_demos`); ``None`` uses them all.
        seed: one seed for the three random choices of a run, each from its own
            stream: which demonstrations (:func:`select_demos`), the ``"random"``
            initialisation, and the order of the batches. A seed's K-demo subset
            holds its smaller ones (the subsets are nested over K).
    """

    steps: int = 1000
    lr: float = 1e-4
    batch_size: int = 64
    eval_at: tuple[int, ...] = (0, 50, 200, 500, 1000)
    init: str = "generated"
    shots: int | None = None
    seed: int = 0

    def __post_init__(self):
        self.eval_at = tuple(self.eval_at)
        for name in ("steps", "batch_size"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"AdaptConfig.{name} must be a positive integer, got {value!r}.")
        if not self.lr > 0:
            raise ValueError(f"AdaptConfig.lr must be positive, got {self.lr!r}.")
        if self.init not in INITS:
            raise ValueError(f"AdaptConfig.init must be one of {INITS}, got {self.init!r}.")
        if self.shots is not None and (not isinstance(self.shots, int) or self.shots < 1):
            raise ValueError(f"AdaptConfig.shots must be None or >= 1, got {self.shots!r}.")
        bad = [s for s in self.eval_at if not isinstance(s, int) or not 0 <= s <= self.steps]
        if bad:
            raise ValueError(
                f"AdaptConfig.eval_at {list(bad)} lie outside [0, steps={self.steps}]; "
                "raise steps or drop those evaluation steps."
            )


def check_adaptable(policy: nn.Module) -> DISCPolicy:
    """Return ``policy`` if it generates target parameters; raise a clear error otherwise.

    Raises:
        TypeError: ``policy`` has no hypernetwork (an entangled baseline).
    """
    if not isinstance(policy, DISCPolicy):
        raise TypeError(
            f"{type(policy).__name__} has no hypernetwork: few-shot adaptation fine-tunes the "
            "target parameters a hypernetwork generates (DISC, HyperZero, HyPoGen). Entangled "
            "baselines (FiLM, Octo-style, Diffusion Policy) adapt with LoRA adapters: "
            "disc_modules.experiments.adapt_lora.adapt_lora (recipes/fewshot_metaworld.py --inits lora)."
        )
    return policy


def select_demos(demos: TensorDictBase, shots: int, seed: int = 0) -> TensorDictBase:
    """K whole demonstrations of ``demos``, chosen with a seeded generator.

    The episodes are the first ``shots`` of a seeded permutation, so for one seed
    the subsets are nested (the 3-demo set holds the 1-demo one). Transitions
    keep their order (episodes stay contiguous, as action chunks need).

    Args:
        demos: transitions ``[N]`` with ``"episode"`` ``(N,)``.
        shots: K.
        seed: the adaptation seed (:attr:`AdaptConfig.seed`).

    Returns:
        The transitions of the chosen episodes, ``[N_K]``.

    Raises:
        ValueError: ``shots`` < 1, or more than the episodes ``demos`` holds.
    """
    episode = demos.get(EPISODE_KEY)
    ids = list(dict.fromkeys(episode.tolist()))  # first-seen order
    if shots < 1:
        raise ValueError(f"shots (K) must be >= 1, got {shots}.")
    if shots > len(ids):
        raise ValueError(
            f"K = {shots} demonstrations asked for, but only {len(ids)} are available; collect "
            f"at least {shots} (--demos-pool in recipes/fewshot_metaworld.py) or lower K."
        )
    order = torch.randperm(len(ids), generator=_generator(seed, "demos"))[:shots]
    chosen = torch.tensor([ids[i] for i in order.tolist()], dtype=episode.dtype)
    return demos[torch.isin(episode, chosen)]


def _with_chunks(policy: DISCPolicy, demos: TensorDictBase) -> TensorDictBase:
    """``demos`` with action chunks of the policy's horizon (added when missing)."""
    if demos.batch_dims != 1 or demos.batch_size[0] == 0:
        raise ValueError(
            f"demos must be a non-empty flat TensorDict [N], got batch_size={demos.batch_size}."
        )
    if ACTION_CHUNK_KEY not in demos.keys(include_nested=True):
        return add_action_chunks(demos.copy(), policy.horizon)  # copy: the caller's is untouched
    chunk = demos.get(ACTION_CHUNK_KEY)
    expected = (demos.batch_size[0], policy.horizon, policy.action_dim)
    if tuple(chunk.shape) != expected:
        raise ValueError(
            f"demos hold action chunks of shape {tuple(chunk.shape)}, the policy predicts "
            f"{expected} (horizon {policy.horizon}, {policy.action_dim} actions); rebuild them "
            f"with add_action_chunks(data, {policy.horizon}) or drop {ACTION_CHUNK_KEY}."
        )
    return demos


@torch.no_grad()
def _features(policy: DISCPolicy, demos: TensorDictBase) -> TensorDictBase:
    """The BC data of the target: frozen features ``(N, D_in)``, chunks ``(N, H, A)``, pad mask."""
    demos = _with_chunks(policy, demos)
    was_training = policy.training
    policy.eval()  # no augmentation: the frozen encoder gives the features it acts on
    try:
        device = policy.device
        obs = demos.select(*policy.obs_encoder.in_keys).to(device)
        features = policy.obs_encoder(obs).float()
    finally:
        policy.train(was_training)
    return TensorDict(
        {
            OBS_FEATURES_KEY: features,
            ACTION_CHUNK_KEY: demos.get(ACTION_CHUNK_KEY).to(device).float(),
            ACTION_IS_PAD_KEY: demos.get(ACTION_IS_PAD_KEY).to(device),
        },
        batch_size=demos.batch_size,
        device=device,
    )


@torch.no_grad()
def initial_params(
    policy: DISCPolicy,
    instruction: str,
    init: str = "generated",
    unrelated_instruction: str | None = None,
    seed: int = 0,
) -> TensorDict:
    """The target parameters adaptation starts from, TensorDict ``[1]``.

    Args:
        policy: a policy with a hypernetwork (:func:`check_adaptable`).
        instruction: the new task's instruction.
        init: ``"generated"``: the frozen hypernetwork's ``theta`` for
            ``instruction``; ``"random"``: the target network's own default
            initialisation (``reset_parameters`` of each layer of the policy's
            :class:`~disc_modules.target.TargetSpec` module), drawn from ``seed``;
            ``"unrelated"``: generated for ``unrelated_instruction``.
        unrelated_instruction: required for ``"unrelated"``.
        seed: the adaptation seed (used by ``"random"`` only).

    Returns:
        Detached parameters laid out as ``TensorDict.from_module(target)``, batch ``[1]``,
        on the policy's device.

    Raises:
        TypeError: ``policy`` has no hypernetwork.
        ValueError: unknown ``init``, or ``"unrelated"`` without an instruction.
    """
    check_adaptable(policy)
    if init not in INITS:
        raise ValueError(f"init must be one of {INITS}, got {init!r}.")
    if init == "random":
        return _random_params(policy.spec, seed).to(policy.device)
    if init == "unrelated":
        if unrelated_instruction is None:
            raise ValueError(
                "init='unrelated' needs unrelated_instruction (e.g. from "
                "least_similar_instruction(policy.text_encoder, instruction, candidates))."
            )
        instruction = unrelated_instruction
    was_training = policy.training
    policy.eval()
    try:
        params = policy.generate([instruction])
    finally:
        policy.train(was_training)
    return params.detach().clone()


def _random_params(spec: TargetSpec, seed: int) -> TensorDict:
    """The target module's default initialisation, drawn from ``seed`` (global RNG untouched)."""
    module = copy.deepcopy(spec.module)
    generator = _generator(seed, "init")
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(int(torch.randint(2**62, (), generator=generator)))
        for layer in module.modules():
            if isinstance(layer, nn.Linear):
                layer.reset_parameters()
    return TensorDict.from_module(module).detach().clone().unsqueeze(0)


def least_similar_instruction(text_encoder, instruction: str, candidates: Sequence[str]) -> str:
    """The candidate whose embedding is least similar to ``instruction``'s (cosine).

    An instruction's embedding is the mean of its real text tokens (the frozen
    encoder's token features, padding excluded).

    Args:
        text_encoder: a :class:`~disc_modules.language.FrozenTextEncoder`.
        instruction: the new task's instruction.
        candidates: e.g. the ML45 training tasks' instructions; ``instruction``
            itself is skipped if present.

    Returns:
        The least similar candidate.

    Raises:
        ValueError: no candidate other than ``instruction``.
    """
    from disc_modules.baselines.common import masked_mean

    pool = [c for c in dict.fromkeys(candidates) if c != instruction]
    if not pool:
        raise ValueError("least_similar_instruction needs a candidate other than the instruction.")
    tokens, mask = text_encoder.encode([instruction, *pool])
    embedding = masked_mean(tokens, mask)  # (1 + C, D)
    similarity = nn.functional.cosine_similarity(embedding[:1], embedding[1:], dim=-1)  # (C,)
    return pool[int(similarity.argmin())]


class _TargetActor(TensorDictModuleBase):
    """The target alone as a TensorDict actor: features in, action chunk out.

    Its only parameters are the leaves of ``params`` (a ``TensorDictParams``),
    so TorchRL's ``BCLoss`` built on it, and Adam over its parameters, reach
    nothing of the policy.
    """

    def __init__(self, spec: TargetSpec, params: TensorDictBase, horizon: int, action_dim: int):
        super().__init__()
        self.__dict__["spec"] = spec  # the spec's function module stays outside the tree
        self.params = TensorDictParams(params.detach().clone())
        self.horizon, self.action_dim = horizon, action_dim
        self.in_keys = [OBS_FEATURES_KEY]
        self.out_keys = [ACTION_CHUNK_KEY]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        out = apply_per_task(self.spec, self.params, tensordict.get(OBS_FEATURES_KEY))  # (N, H*A)
        tensordict.set(ACTION_CHUNK_KEY, out.unflatten(-1, (self.horizon, self.action_dim)))
        return tensordict


def _bc_loss_module(actor: _TargetActor):
    """TorchRL's ``BCLoss`` as the trainer builds it: l2 on the chunk, pad mask excluded."""
    from disc_modules.experiments.train.trainer import make_loss_module

    return make_loss_module(actor)


@torch.no_grad()
def bc_loss(policy: DISCPolicy, params: TensorDictBase, demos: TensorDictBase) -> float:
    """The BC loss of target parameters on all of ``demos`` (the loss :func:`adapt` minimises).

    Args:
        policy: the frozen policy (its encoder gives the features).
        params: target parameters, TensorDict ``[1]``.
        demos: transitions ``[N]`` (action chunks added when missing).
    """
    check_adaptable(policy)
    data = _features(policy, demos)
    actor = _TargetActor(policy.spec, params.to(data.device), policy.horizon, policy.action_dim)
    return float(_bc_loss_module(actor)(data)["loss_bc"])


def adapt(
    policy: DISCPolicy,
    instruction: str,
    demos: TensorDictBase,
    config: AdaptConfig | None = None,
    on_eval: Callable[[int, TensorDictBase], None] | None = None,
    *,
    unrelated_instruction: str | None = None,
    params: TensorDictBase | None = None,
) -> TensorDict:
    """Fine-tune the target parameters for ``instruction`` on demonstrations (Algorithm 2).

    Starts from :func:`initial_params` (``config.init``), or from ``params``,
    and runs ``config.steps`` Adam updates of the target parameters only, each
    on ``min(batch_size, N)`` distinct transitions drawn with a seeded
    generator. ``policy`` is left as it was: no gradient reaches it, its weights
    and its train/eval mode are unchanged.

    Args:
        policy: a policy with a hypernetwork (:func:`check_adaptable`).
        instruction: the new task's instruction.
        demos: transitions ``[N]`` with the policy's observation keys, ``"action"``
            ``(N, A)`` and ``"episode"`` ``(N,)``; action chunks of the policy's
            horizon (``("vla_action","chunk")`` ``(N, H, A)`` and ``"action_is_pad"``
            ``(N, H)``) are added when missing. With ``config.shots = K`` only K of
            its demonstrations are used (:func:`select_demos`).
        config: :class:`AdaptConfig`.
        on_eval: called as ``on_eval(step, params)`` at every step of
            ``config.eval_at`` (step 0 before any update) with a detached copy of
            the current parameters, TensorDict ``[1]``.
        unrelated_instruction: the instruction ``init="unrelated"`` generates from.
        params: start from these parameters (TensorDict ``[1]``) instead of ``config.init``.

    Returns:
        The adapted parameters, detached, TensorDict ``[1]`` (use with :class:`AdaptedPolicy`).

    Raises:
        TypeError: ``policy`` has no hypernetwork (an entangled baseline).
        ValueError: ``config.shots`` exceeds the demonstrations given (naming both),
            or the demonstrations do not fit the policy.
    """
    config = config or AdaptConfig()
    check_adaptable(policy)
    if config.shots is not None:
        demos = select_demos(demos, config.shots, config.seed)
    data = _features(policy, demos)
    if params is None:
        params = initial_params(
            policy, instruction, config.init, unrelated_instruction, config.seed
        )
    _check_layout(policy.spec, params)
    actor = _TargetActor(policy.spec, params.to(data.device), policy.horizon, policy.action_dim)
    loss_module = _bc_loss_module(actor)
    optimizer = torch.optim.Adam(actor.parameters(), lr=config.lr)
    generator = _generator(config.seed, "batches")
    n = data.batch_size[0]
    batch = min(config.batch_size, n)
    eval_at = set(config.eval_at)
    was_training = policy.training
    policy.eval()  # the target's own mode-dependent layers (Dropout) follow the policy's
    try:
        for step in range(config.steps + 1):
            if on_eval is not None and step in eval_at:
                on_eval(step, actor.params.data.clone())
            if step == config.steps:
                break
            index = torch.randperm(n, generator=generator)[:batch].to(data.device)
            loss = loss_module(data[index])["loss_bc"]
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
    finally:
        policy.train(was_training)
    return actor.params.data.clone()


def _check_layout(spec: TargetSpec, params: TensorDictBase) -> None:
    """Raise when ``params`` is not one parameter set of ``spec``'s target."""
    expected = TensorDict.from_module(spec.module)
    if params.batch_size != torch.Size([1]):
        raise ValueError(
            f"params must hold one parameter set, batch_size [1]; got {list(params.batch_size)} "
            "(index a [K] TensorDict as params[k : k + 1])."
        )
    want = {k: tuple(v.shape) for k, v in expected.items(include_nested=True, leaves_only=True)}
    got = {k: tuple(v.shape[1:]) for k, v in params.items(include_nested=True, leaves_only=True)}
    if want != got:
        raise ValueError(
            f"params do not fit the policy's target {spec!r}: expected {want}, got {got}."
        )


class AdaptedPolicy(TensorDictModuleBase):
    """A :class:`~disc_modules.policy.DISCPolicy` acting with fixed target parameters.

    Same keys as the policy: reads its ``in_keys`` (the instruction is ignored:
    every row uses ``params``) and writes ``("vla_action","chunk")`` ``(*B, H, A)``
    and ``"action"`` ``(*B, A)``, so :func:`~disc_modules.experiments.evaluate.evaluate_tasks`
    and :class:`~disc_modules.ensemble.TemporalEnsemble` take it unchanged. The
    frozen policy is a submodule (``eval()`` / ``to()`` reach it).

    Args:
        policy: the policy whose encoder and target are used.
        params: target parameters, TensorDict ``[1]`` (from :func:`adapt`).
        fast_inference: with gradients off, run a plain-MLP target by the
            ``baddbmm`` fast path (:func:`~disc_modules.target.apply_mlp_fast`,
            the same function as ``vmap(functional_call)``, ``tests/test_target.py``).
            One call on one observation took 0.96 ms this way against 2.9 ms
            (the ``cpu`` preset's target, one thread of a busy 2-core machine).
    """

    def __init__(self, policy: DISCPolicy, params: TensorDictBase, fast_inference: bool = True):
        super().__init__()
        self.policy = check_adaptable(policy)
        _check_layout(policy.spec, params)
        self.params = params.detach()
        self.fast_inference = fast_inference
        self.in_keys = list(policy.in_keys)
        self.out_keys = list(policy.out_keys)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        policy = self.policy
        batch = tensordict.batch_size
        flat = tensordict.reshape(-1) if len(batch) != 1 else tensordict
        if self.params.device != policy.device:
            self.params = self.params.to(policy.device)
        features = policy.obs_encoder(flat.select(*policy.obs_encoder.in_keys))  # (N, D_in)
        fast = self.fast_inference and not torch.is_grad_enabled()
        chunk = apply_per_task(policy.spec, self.params, features, None, fast)  # (N, H*A)
        chunk = chunk.reshape(*batch, policy.horizon, policy.action_dim)
        tensordict.set(self.out_keys[0], chunk)
        tensordict.set(self.out_keys[1], chunk[..., 0, :])
        return tensordict
