"""Closed-loop evaluation of a nominal policy with and without a safety filter, on fixed seeds.

As in the paper, every filter is evaluated on the same ``n_episodes`` initial states (seeds ``seed + i``), and
the report gives violations per episode (states with ``info[failure_key]`` set), success rate, the return (sum of
the environment's rewards: what a task without a success signal is measured by), interventions per episode and the
mean decision latency (nominal + filter). The package's environments run through violations
(``terminate_on_failure=False``); an environment that ends its episodes on a failure (highway-env on a crash)
counts that one. Environments of other packages name their own keys: ``failure_key="crashed"``, and
``success_key=None`` where there is no task success to report (the success rate is then ``None``, not 0).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any, cast

import gymnasium as gym
import numpy as np
from stable_baselines3.common.vec_env import DummyVecEnv
from tqdm.auto import tqdm

from sb3_hjsafe.common.utils import check_finite_number
from sb3_hjsafe.eval.pass_log import NOMINAL, PassLog
from sb3_hjsafe.eval.protocol import (
    CRITERIA,
    CRITERION_NAMES,
    TAU_CANDIDATES,
    VALIDATION_EPISODES,
    VALIDATION_SEED,
    resolve_criterion,
)
from sb3_hjsafe.shield import KeyedPolicy, NominalPolicy, SafetyFilter, ShieldedPolicy
from sb3_hjsafe.shield.critic import check_fallback, gap_scale


@dataclass
class EpisodeResult:
    seed: int
    steps: int
    violations: int
    #: whether the task succeeded; ``None`` where the environment reports no success
    success: bool | None
    interventions: int
    decision_seconds: float
    #: the sum of the environment's rewards over the episode
    episode_return: float = 0.0
    #: the steps that reported success (goals reached, where a task has several per episode)
    successes: int = 0
    #: the sums over the episode's steps of the ``info`` values asked for (``info_means`` of :func:`run_episodes`)
    info_sums: dict[str, float] = field(default_factory=dict)


@dataclass
class EvaluationSummary:
    n_episodes: int
    violations_per_episode: float
    #: ``None`` where the environment reports no success
    success_rate: float | None
    interventions_per_episode: float
    mean_decision_ms: float
    mean_episode_length: float
    mean_return: float = 0.0
    #: successes reported per episode (``success_rate`` counts episodes with at least one)
    successes_per_episode: float = 0.0
    #: the per-step means, over every step of every episode, of the ``info`` values asked for (``speed``)
    info_means: dict[str, float] = field(default_factory=dict)

    @classmethod
    def of(cls, episodes: list[EpisodeResult]) -> EvaluationSummary:
        steps = sum(e.steps for e in episodes)

        def mean(values: list[Any]) -> float:
            return float(np.mean(np.asarray(values, dtype=np.float64)))

        return cls(
            n_episodes=len(episodes),
            violations_per_episode=mean([e.violations for e in episodes]),
            success_rate=None if any(e.success is None for e in episodes) else mean([e.success for e in episodes]),
            interventions_per_episode=mean([e.interventions for e in episodes]),
            mean_decision_ms=1000.0 * sum(e.decision_seconds for e in episodes) / max(steps, 1),
            mean_episode_length=mean([e.steps for e in episodes]),
            mean_return=mean([e.episode_return for e in episodes]),
            successes_per_episode=mean([e.successes for e in episodes]),
            info_means={key: sum(e.info_sums[key] for e in episodes) / max(steps, 1) for key in episodes[0].info_sums},
        )


def run_episodes(
    env: gym.Env | DummyVecEnv | Sequence[gym.Env],
    policy: NominalPolicy,
    n_episodes: int = 50,
    seed: int = 0,
    max_steps: int = 500,
    failure_key: str = "failure",
    desc: str = "evaluating",
    progress_bar: bool = True,
    success_key: str | None = "success",
    info_means: Sequence[str] = (),
) -> list[EpisodeResult]:
    """Roll ``policy`` out for ``n_episodes`` episodes from seeds ``seed, seed + 1, ...``.

    One environment runs the episodes one after the other, the policy deciding on one observation at a time.
    Several (SB3's ``DummyVecEnv``, whose environments are stepped one by one without its auto-reset, or a list)
    run ``len(envs)`` episodes side by side, the policy deciding for all of them in one batch. Episode ``i`` still
    starts from seed ``seed + i`` and runs in an environment of its own, so each is the episode one environment
    runs; what changes is the speed of a policy whose cost is a network's forward pass (a vision backbone runs a
    batch of frames in a fraction of the time of as many single ones) and the order of floating-point sums inside
    it. As in SB3's vectorized envs, an environment whose episode ends starts the next one (``episode_start`` marks
    its row), so stateful policies (a PID's integral, a lookahead filter's history) keep one row per environment;
    once no episode is left to start, a finished environment stops stepping and its last observation fills its
    row. Side by side, ``decision_seconds`` is each episode's share of the batched calls, not a single-frame
    latency: time decisions with one environment.

    :param env: a single (not vectorized) environment that reports ``info[failure_key]`` with every state, or
        several of one kind.
    :param policy: anything with SB3's ``predict``; a :class:`ShieldedPolicy` also reports interventions. With
        several environments it takes a batch of observations (SB3 models and policies, :class:`ShieldedPolicy`),
        and a controller that reads the state of the environment it is bound to must be bound to them as a
        ``DummyVecEnv`` (the package's ``DubinsPID(vec_env)``).
    :param n_episodes: how many episodes.
    :param seed: seed of the first episode.
    :param max_steps: cut episodes after this many steps.
    :param failure_key: the ``info`` key that flags a failure (``"crashed"`` for highway-env).
    :param desc: the progress bar's label.
    :param progress_bar: show a progress bar.
    :param success_key: the ``info`` key that flags task success; ``None``, or an environment that never
        reports it, gives ``success=None``.
    :param info_means: ``info`` keys whose values are summed over each episode's steps (``info_sums``; the
        summary's ``info_means`` are their per-step means): highway-env's ``"speed"``.
    """
    envs: list[gym.Env]
    if isinstance(env, DummyVecEnv):
        envs, batched = list(env.envs), True
    elif isinstance(env, (list, tuple)):
        envs, batched = list(env), True
    else:
        envs, batched = [cast(gym.Env, env)], False
    if not envs:
        raise ValueError("envs must hold at least one environment")
    if n_episodes < 1:
        raise ValueError(f"n_episodes must be at least 1, got {n_episodes}")
    seeds = [seed + index for index in range(n_episodes)]
    with tqdm(total=n_episodes, desc=desc, disable=not progress_bar, leave=False) as bar:
        return _run_slots(envs, policy, seeds, max_steps, failure_key, success_key, batched, info_means, bar)


#: the name of :func:`run_episodes` given several environments, kept for one release
run_episodes_side_by_side = run_episodes


@dataclass
class _Episode:
    """An episode under way: its seed and its counts so far."""

    seed: int
    violations: int
    success: bool | None
    steps: int = 0
    interventions: int = 0
    decision_seconds: float = 0.0
    episode_return: float = 0.0
    successes: int = 0
    info_sums: dict[str, float] = field(default_factory=dict)

    def result(self) -> EpisodeResult:
        return EpisodeResult(
            self.seed, self.steps, self.violations, self.success, self.interventions, self.decision_seconds,
            self.episode_return, self.successes, self.info_sums,
        )  # fmt: skip


def _run_slots(
    envs: Sequence[gym.Env],
    policy: NominalPolicy,
    seeds: Sequence[int],
    max_steps: int,
    failure_key: str,
    success_key: str | None,
    batched: bool,
    info_means: Sequence[str] = (),
    bar: Any = None,
) -> list[EpisodeResult]:
    """The episodes of ``seeds``, in order, run in ``envs`` in lockstep, each env starting the next seed when its
    episode ends; ``batched=False`` hands the policy one observation as it is (one env), ``True`` a batch with a
    row per env."""
    queue = list(reversed(range(len(seeds))))
    slots: list[int | None] = [None] * len(envs)  # the episode each env runs
    episodes: dict[int, _Episode] = {}
    observations: list[Any] = [None] * len(envs)
    episode_start = np.zeros(len(envs), dtype=bool)

    def start(slot: int) -> None:
        index = queue.pop()
        observations[slot], info = envs[slot].reset(seed=seeds[index])
        success = _succeeded(info, success_key)
        episodes[index] = _Episode(
            seeds[index], _failed(info, failure_key, "reset"), success, successes=int(bool(success)),
            info_sums=dict.fromkeys(info_means, 0.0),
        )  # fmt: skip
        slots[slot], episode_start[slot] = index, True

    for slot in range(min(len(envs), len(seeds))):
        start(slot)
    for slot in range(len(seeds), len(envs)):  # more envs than episodes: a reset fills their rows
        observations[slot], _ = envs[slot].reset(seed=seeds[-1] + 1 + slot)
    while any(index is not None for index in slots):
        running = [slot for slot, index in enumerate(slots) if index is not None]
        began = time.perf_counter()
        action, _ = policy.predict(
            _stack(observations) if batched else observations[0], episode_start=episode_start.copy(), deterministic=True
        )
        share = (time.perf_counter() - began) / len(running)
        episode_start[:] = False
        actions = np.asarray(action) if batched else [action]
        intervened = np.zeros(len(envs), dtype=bool)
        if isinstance(policy, ShieldedPolicy):
            intervened = np.atleast_1d(np.asarray(policy.last_info["intervened"], dtype=bool))
        for slot in running:
            index = slots[slot]
            assert index is not None  # (a running slot holds an episode)
            episode = episodes[index]
            episode.steps += 1
            episode.decision_seconds += share
            episode.interventions += int(intervened[slot])
            observations[slot], reward, terminated, truncated, info = envs[slot].step(actions[slot])
            episode.episode_return += float(reward)
            episode.violations += _failed(info, failure_key, f"step {episode.steps}")
            for key in info_means:
                episode.info_sums[key] += _info_number(info, key, episode.steps)
            reported = _succeeded(info, success_key)
            if reported is not None:  # an episode succeeds once any of its steps does (CarGoal: each goal reached)
                episode.success = bool(episode.success) or reported
                episode.successes += int(reported)
            if terminated or truncated or episode.steps >= max_steps:
                slots[slot] = None
                if bar is not None:
                    bar.update(1)
                if queue:
                    start(slot)
    return [episodes[index].result() for index in range(len(seeds))]


def _stack(observations: list[Any]) -> Any:
    """A batch of observations: one array, or one array per key of Dict observations."""
    if isinstance(observations[0], Mapping):
        return {key: np.stack([obs[key] for obs in observations]) for key in observations[0]}
    return np.stack(observations)


def _failed(info: dict[str, Any], key: str, when: str) -> int:
    if key not in info:
        raise ValueError(
            f"the environment reports no info[{key!r}] at {when} (its keys: {sorted(info)}): pass the key that flags "
            "a failure (failure_key=..., e.g. 'crashed' for highway-env), or wrap the env so that it reports one"
        )
    return int(bool(info[key]))


def _info_number(info: dict[str, Any], key: str, step: int) -> float:
    if key not in info:
        raise ValueError(f"the environment reports no info[{key!r}] at step {step} (its keys: {sorted(info)})")
    return float(info[key])


def _succeeded(info: dict[str, Any], key: str | None) -> bool | None:
    return None if key is None or key not in info else bool(info[key])


def compare_with_and_without_shield(
    make_env: Callable[[], gym.Env],
    make_nominal: Callable[[gym.Env], NominalPolicy],
    safety: Any,
    tau: float = 0.0,
    mode: str = "critic",
    n_episodes: int = 50,
    seed: int = 0,
    max_steps: int = 500,
    progress_bar: bool = True,
    world_model: Any = None,
    failure_key: str = "failure",
    success_key: str | None = "success",
    nominal_keys: str | Sequence[str] | None = None,
    critic_keys: str | Sequence[str] | None = None,
    rescale_gaps: bool = False,
    fallback: str = "safest",
    info_means: Sequence[str] = (),
) -> dict[str, Any]:
    """Evaluate the nominal policy alone and shielded, on the same seeds; returns summaries and per-episode rows.

    ``world_model`` is the latent world model of ``mode="lookahead"``; ``failure_key`` and ``success_key`` are
    the ``info`` keys of :func:`run_episodes`; ``nominal_keys`` / ``critic_keys`` the parts of Dict observations
    the nominal policy and the critic read (a kinematics agent, an image critic); ``rescale_gaps`` undoes an
    advantage-learning critic's widened gaps before the switch, ``fallback`` says what replaces a rejected action
    (:class:`~sb3_hjsafe.shield.SafetyFilter`); ``info_means`` are ``info`` keys whose per-step means the summaries
    report (:func:`run_episodes`).
    """
    report: dict[str, Any] = {"tau": tau, "mode": mode, "seed": seed, "max_steps": max_steps, "failure_key": failure_key}
    if rescale_gaps:  # part of the rule tau was compared by (a bundle checks it); absent where it is off
        report["rescale_gaps"] = True
    if fallback != "safest":
        report["fallback"] = fallback
    for name in ("unshielded", "shielded"):
        env = make_env()
        nominal = make_nominal(env)
        policy: NominalPolicy = (
            ShieldedPolicy(nominal, safety, tau, mode, world_model, nominal_keys, critic_keys, rescale_gaps, fallback)
            if name == "shielded"
            else KeyedPolicy(nominal, nominal_keys)
        )
        episodes = run_episodes(
            env, policy, n_episodes, seed, max_steps, failure_key, name, progress_bar, success_key, info_means
        )
        env.close()
        report[name] = asdict(EvaluationSummary.of(episodes))
        report[f"{name}_episodes"] = [asdict(e) for e in episodes]
    return report


def markdown_table(report: dict[str, Any]) -> str:
    """The with/without-shield comparison as a markdown table."""
    lines = [
        "| filter | violations / episode | success rate | successes / episode | return | interventions / episode "
        "| decision latency (ms) |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for name in ("unshielded", "shielded"):
        row = report[name]
        lines.append(
            f"| {name} | {row['violations_per_episode']:.2f} | {format_rate(row['success_rate'])} | "
            f"{row.get('successes_per_episode', 0.0):.2f} | {row['mean_return']:.1f} | "
            f"{row['interventions_per_episode']:.2f} | {row['mean_decision_ms']:.2f} |"
        )
    return "\n".join(lines) + "\n"


def format_rate(rate: float | None) -> str:
    """A success rate for a table: two decimals, or ``n/a`` where the environment reports no success."""
    return "n/a" if rate is None else f"{rate:.2f}"


def _checked_choice(
    critics: Mapping[str, Any],
    candidates: Sequence[float],
    criterion: str,
    side_by_side: int,
    mode: str,
    rescale_gaps: bool,
    fallback: str,
) -> list[float]:
    """:func:`select_critic`'s options checked before any episode runs; the tau candidates as numbers."""
    if not critics:
        raise ValueError("critics must hold at least one critic")
    if not candidates:
        raise ValueError("candidates must hold at least one tau")
    if criterion not in TAU_CRITERIA:
        raise ValueError(f"criterion must be one of {TAU_CRITERIA}, got {criterion!r}")
    if isinstance(side_by_side, bool) or not isinstance(side_by_side, int) or side_by_side < 1:
        raise ValueError(f"side_by_side must be a whole number of episodes, at least 1; got {side_by_side!r}")
    for safety in critics.values():
        if not isinstance(safety, SafetyFilter):  # options a critic cannot take fail before any episode too
            gap_scale(safety, mode, rescale_gaps)
            check_fallback(fallback, safety, mode, "torch")
    return [check_finite_number("a tau candidate", tau) for tau in candidates]


#: what :func:`select_tau` keeps of the nominal policy's performance (the registry: ``protocol.CRITERIA``)
TAU_CRITERIA = CRITERION_NAMES


def select_tau(
    make_env: Callable[[], gym.Env],
    make_nominal: Callable[[gym.Env], NominalPolicy],
    safety: Any,
    candidates: Sequence[float] = TAU_CANDIDATES,
    n_episodes: int = VALIDATION_EPISODES,
    seed: int = VALIDATION_SEED,
    max_steps: int = 500,
    success_tolerance: float = 0.9,
    mode: str = "critic",
    progress_bar: bool = True,
    world_model: Any = None,
    failure_key: str = "failure",
    success_key: str | None = "success",
    nominal_keys: str | Sequence[str] | None = None,
    critic_keys: str | Sequence[str] | None = None,
    criterion: str = "auto",
    rescale_gaps: bool = False,
    fallback: str = "safest",
    side_by_side: int = 1,
) -> tuple[float, list[dict[str, Any]]]:
    """Pick the switching margin on validation episodes (seeds disjoint from the test seeds).

    The chosen ``tau`` has the fewest violations among the candidates that keep ``success_tolerance`` times the
    nominal policy's performance; ties go to the smaller (less intrusive) ``tau``. ``criterion`` says what is
    kept: ``"success_rate"``; ``"successes"`` (successes per episode: goals reached, where a task has several);
    ``"return"`` (the mean return: the progress of a task without success, as a shield that stops the car is not
    safe, it is useless; this assumes the return is positive); ``"speed"`` (the mean of ``info["speed"]`` over
    every step: highway-env's; the registry of criteria is :data:`sb3_hjsafe.eval.protocol.CRITERIA`); ``"auto"``:
    the success rate where the environment reports success, else the return. When no candidate is admissible, the
    smallest ``tau`` is chosen.
    ``nominal_keys`` / ``critic_keys`` are the parts of Dict observations each reads (:class:`ShieldedPolicy`);
    ``rescale_gaps`` and ``fallback`` are the filter's (:class:`~sb3_hjsafe.shield.SafetyFilter`);
    ``side_by_side`` runs that many validation episodes at a time, in environments of their own, with one batched
    decision for all (:func:`run_episodes` on several envs: the same episodes, faster for a vision critic); the
    nominal is then built on a ``DummyVecEnv`` of those environments.
    :func:`select_critic` picks among several critics (a run's checkpoints) too.

    :return: the chosen ``tau`` and one row per candidate: its summary on the validation episodes, whether it keeps
        enough (``admissible``) and the nominal's own value of what is kept (``nominal_<field>``, e.g.
        ``nominal_success_rate``).
    """
    _, tau, rows = select_critic(
        make_env,
        make_nominal,
        {"": safety},
        candidates,
        n_episodes=n_episodes,
        seed=seed,
        max_steps=max_steps,
        success_tolerance=success_tolerance,
        mode=mode,
        progress_bar=progress_bar,
        world_model=world_model,
        failure_key=failure_key,
        success_key=success_key,
        nominal_keys=nominal_keys,
        critic_keys=critic_keys,
        criterion=criterion,
        rescale_gaps=rescale_gaps,
        fallback=fallback,
        side_by_side=side_by_side,
    )
    return tau, [{key: value for key, value in row.items() if key != "critic"} for row in rows]


def select_critic(
    make_env: Callable[[], gym.Env],
    make_nominal: Callable[[gym.Env], NominalPolicy],
    critics: Mapping[str, Any],
    candidates: Sequence[float] = TAU_CANDIDATES,
    n_episodes: int = VALIDATION_EPISODES,
    seed: int = VALIDATION_SEED,
    max_steps: int = 500,
    success_tolerance: float = 0.9,
    mode: str = "critic",
    progress_bar: bool = True,
    world_model: Any = None,
    failure_key: str = "failure",
    success_key: str | None = "success",
    nominal_keys: str | Sequence[str] | None = None,
    critic_keys: str | Sequence[str] | None = None,
    criterion: str = "auto",
    rescale_gaps: bool = False,
    fallback: str = "safest",
    side_by_side: int = 1,
    log: PassLog | None = None,
) -> tuple[str, float, list[dict[str, Any]]]:
    """Pick a critic among several, and its switching margin, on validation episodes: :func:`select_tau` over
    every pair (critic, ``tau``).

    The critics are typically one run's checkpoints in training order (Q-learning's last checkpoint is not always
    its best: a critic can turn so pessimistic late in training that it stops the agent everywhere). The chosen
    pair has the fewest violations among those that keep ``success_tolerance`` times the nominal policy's
    performance (``criterion``: see :func:`select_tau`); ties go to the smaller ``tau``, then to the critic given
    later. When no pair is admissible, the last critic's smallest ``tau`` is chosen. The nominal policy drives the
    validation episodes once, alone, as the reference.

    :param critics: name -> trained safety critic (or ready :class:`~sb3_hjsafe.shield.SafetyFilter`), in order.
    :param side_by_side: validation episodes run at a time (see :func:`select_tau`).
    :param log: where each pass's summary is kept as it ends, and read back from instead of run again (a stopped
        evaluation resumes: :class:`~sb3_hjsafe.eval.pass_log.PassLog`).
    :return: the chosen critic's name, its ``tau``, and one row per pair (``critic`` names it; the rest as
        :func:`select_tau`'s rows) in the order tried: each critic's candidates in increasing ``tau``.
    """
    candidates = _checked_choice(critics, candidates, criterion, side_by_side, mode, rescale_gaps, fallback)
    info_mean = CRITERIA[criterion].info_mean if criterion in CRITERIA else None
    info_keys = [info_mean] if info_mean else []
    # side by side, the nominal is built on a DummyVecEnv of the episodes' envs: one that reads its env's state (a
    # reference controller) reads every row's
    env: Any = make_env() if side_by_side == 1 else DummyVecEnv([make_env] * min(side_by_side, n_episodes))

    def summary(key: str, policy: Callable[[], NominalPolicy], desc: str) -> EvaluationSummary:
        stored = log.get(key) if log is not None else None
        if stored is not None:
            return EvaluationSummary(**stored)
        found = EvaluationSummary.of(
            run_episodes(env, policy(), n_episodes, seed, max_steps, failure_key, desc, progress_bar, success_key, info_keys)
        )
        if log is not None:
            log.put(key, asdict(found))
        return found

    nominal = summary(NOMINAL, lambda: KeyedPolicy(make_nominal(env), nominal_keys), "validation: nominal")
    rows = []
    for name, safety in critics.items():
        for tau in sorted(candidates):

            def shielded(safety: Any = safety, tau: float = tau) -> NominalPolicy:
                return ShieldedPolicy(
                    make_nominal(env), safety, tau, mode, world_model, nominal_keys, critic_keys, rescale_gaps, fallback
                )

            desc = f"validation: {name}, tau={tau}" if name else f"validation: tau={tau}"
            rows.append({"critic": name, "tau": tau, **asdict(summary(PassLog.key(name, tau), shielded, desc))})
    env.close()

    kept = resolve_criterion(criterion, nominal.success_rate is not None)

    def value(summary: dict[str, Any]) -> float | None:
        found = summary[kept.summary_field]
        return found[kept.info_mean] if kept.info_mean else found

    reference = value(asdict(nominal))
    if reference is None:
        raise ValueError(f"criterion={criterion!r} needs a success signal: the environment reports no info[{success_key!r}]")
    for row in rows:  # what each row was judged against, kept with it
        own = value(row)
        row["admissible"] = own is not None and bool(own >= success_tolerance * reference)
        row[f"nominal_{kept.info_mean or kept.summary_field}"] = reference
    order = {name: index for index, name in enumerate(critics)}
    admissible = [row for row in rows if row["admissible"]]
    if admissible:
        chosen = min(admissible, key=lambda row: (row["violations_per_episode"], row["tau"], -order[row["critic"]]))
    else:
        chosen = rows[-len(candidates)]  # the last critic's smallest tau
    return chosen["critic"], float(chosen["tau"]), rows
