"""What HJDQN and HJDDPG add to their SB3 parents, written once.

* the margins ``h(s)``, ``h(s')`` of every transition go into the replay buffer beside it; a margin function
  sees the observation SB3 stores (the original one under ``VecNormalize``);
* the margin of the state the agent is in is saved with the model, so that ``load(..., force_reset=False)``
  continues with it;
* the reach-avoid target replaces the reward target (one call, :meth:`HJMixin.hj_target`);
* the discount follows an optional :class:`~sb3_hjsafe.hj.reach_avoid.GammaSchedule`;
* the logger records the discount and the fractions of sampled states and next states inside the failure set.
"""

from __future__ import annotations

import io
import math
import pathlib
from collections.abc import Callable
from copy import deepcopy
from typing import TYPE_CHECKING, Any, ClassVar, TypeVar

import cloudpickle
import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import NStepReplayBuffer, ReplayBuffer
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.vec_env import VecEnv, VecNormalize
from stable_baselines3.her.her_replay_buffer import HerReplayBuffer

from sb3_hjsafe.common.torch_layers import resolve_class_names
from sb3_hjsafe.common.utils import atomic_path
from sb3_hjsafe.hj.augmentation import Samples, image_keys, shift_samples
from sb3_hjsafe.hj.buffers import MarginDictReplayBuffer, MarginReplayBuffer, MarginReplayBufferSamples, MarginStorage
from sb3_hjsafe.hj.compact_buffers import CompactMarginDictReplayBuffer, CompactMarginReplayBuffer, CompactStorage
from sb3_hjsafe.hj.counterfactual import check_counterfactual_env, counterfactual_batches, stored_observations
from sb3_hjsafe.hj.margins import (
    CallableMargin,
    MarginFn,
    MarginSource,
    UnsavedMargin,
    check_finite_margins,
    make_margin_source,
)
from sb3_hjsafe.hj.reach_avoid import GammaSchedule, reach_avoid_target

SelfHJMixin = TypeVar("SelfHJMixin", bound="HJMixin")


class HJMixin:
    """Reach-avoid learning on top of an SB3 off-policy algorithm (place it before the algorithm in the bases)."""

    # Provided by the SB3 algorithm this mixin is combined with.
    env: VecEnv | None
    gamma: float
    observation_space: spaces.Space
    replay_buffer_class: type[ReplayBuffer] | None
    replay_buffer: ReplayBuffer | None
    n_steps: int
    policy_kwargs: dict[str, Any]
    _n_updates: int
    _last_obs: Any
    _vec_normalize_env: VecNormalize | None
    _last_original_obs: Any
    replay_buffer_kwargs: dict[str, Any]
    logger: Logger

    if TYPE_CHECKING:  # provided by BackboneMixin, the other base of the HJ algorithms

        def _caches_latents(self) -> bool: ...

    #: entries the parent algorithm adds to ``policy_kwargs`` when they are missing (DDPG: ``n_critics=1``)
    _policy_kwargs_defaults: ClassVar[dict[str, Any]] = {}

    def _init_hj(
        self,
        margin: str | MarginFn | MarginSource,
        margin_key: str,
        gamma_schedule: GammaSchedule | dict | None,
        ignore_done: bool,
        margin_scale: float,
        random_shift: int = 0,
        counterfactual_actions: bool = False,
    ) -> None:
        if not isinstance(counterfactual_actions, bool):
            raise ValueError(f"counterfactual_actions must be True or False, got {counterfactual_actions!r}")
        self.counterfactual_actions = counterfactual_actions
        if not (isinstance(margin_scale, int | float) and math.isfinite(margin_scale) and margin_scale > 0):
            raise ValueError(f"margin_scale must be a positive finite number, got {margin_scale!r}")
        if isinstance(random_shift, bool) or not isinstance(random_shift, int) or random_shift < 0:
            raise ValueError(f"random_shift must be an int >= 0 (pixels), got {random_shift!r}")
        self.random_shift = random_shift
        self.margin_source = make_margin_source(margin, margin_key)
        self._record_margin()
        self.gamma_schedule = GammaSchedule.from_spec(gamma_schedule)
        self.ignore_done = bool(ignore_done)
        self.margin_scale = float(margin_scale)
        self._current_margins: np.ndarray | None = None

    def _setup_margin_buffer(self) -> None:
        """Pick the margin-keeping replay buffer (call before the parent's ``_setup_model``)."""
        if self.n_steps != 1 or "n_steps" in (self.replay_buffer_kwargs or {}):
            n_steps = self.n_steps if self.n_steps != 1 else self.replay_buffer_kwargs["n_steps"]
            raise ValueError(
                f"n_steps={n_steps}: the reach-avoid target is one-step (y = (1 - gamma) h(s) + gamma min(h(s), V(s'))), "
                "n-step returns do not apply to it; use n_steps=1"
            )
        self.policy_kwargs = resolve_class_names(self.policy_kwargs) or {}
        refused = {
            HerReplayBuffer: "HER relabels goals and recomputes rewards, never the margins h(s), h(s') of the target",
            NStepReplayBuffer: "the reach-avoid target is one-step: n-step returns do not apply to it",
        }
        for buffer_class, reason in refused.items():
            if self.replay_buffer_class is not None and issubclass(self.replay_buffer_class, buffer_class):
                raise ValueError(
                    f"replay_buffer_class={self.replay_buffer_class.__name__} is not supported: {reason}. Leave "
                    "replay_buffer_class=None for the margin buffers of sb3_hjsafe.hj.buffers"
                )
        if self.replay_buffer_class is None:
            is_dict = isinstance(self.observation_space, spaces.Dict)
            if self._caches_latents():  # latents are the largest arrays of a run: each is stored once
                self.replay_buffer_class = CompactMarginDictReplayBuffer if is_dict else CompactMarginReplayBuffer
            else:
                self.replay_buffer_class = MarginDictReplayBuffer if is_dict else MarginReplayBuffer
        elif not issubclass(self.replay_buffer_class, MarginStorage):
            raise ValueError(
                f"replay_buffer_class={self.replay_buffer_class.__name__} does not keep safety margins; use "
                f"MarginReplayBuffer or MarginDictReplayBuffer from sb3_hjsafe.hj.buffers (or a subclass)"
            )
        if self.gamma_schedule is not None:
            self.gamma = self.gamma_schedule(0)
        if not isinstance(self.margin_source, MarginSource):  # load(custom_objects={"margin_source": None})
            self.margin_source = UnsavedMargin(self.margin_description)
        # a failure classifier checks it was trained on this model's backbone, and learns what it will be handed
        self.margin_source.bind(self)
        if (
            getattr(self, "finetune_blocks", None)
            and isinstance(self.margin_source, CallableMargin)
            and not self.margin_source.reads_trunk_outputs
        ):
            raise ValueError(
                f"margin={self.margin_source.name} would receive the outputs of the frozen trunk of a partially "
                "fine-tuned backbone (finetune_blocks), which are neither the images nor the latents it reads. Give "
                "the margin through info (margin='info', e.g. a wrapper that writes h into info['margin']), use a "
                "failure classifier on the same pre-trained backbone (it runs its own last blocks on the trunk's "
                "outputs), or use a frozen or fully fine-tuned backbone"
            )
        self._shift_keys = image_keys(self.observation_space) if self.random_shift else []
        if self.random_shift and (self._caches_latents() or not self._shift_keys):
            held = "latents of a frozen backbone" if self._caches_latents() else f"no image ({self.observation_space})"
            raise ValueError(
                f"random_shift={self.random_shift} shifts the images of a gradient step, but the replay buffer holds "
                f"{held}; use it with images in the buffer (finetune=True, or SB3's own CNN), or random_shift=0"
            )

    def _augmented(self, data: Samples) -> Samples:
        """The sampled batch with its images randomly shifted (``random_shift``, DrQ), else as it is."""
        return shift_samples(data, self._shift_keys, self.random_shift) if self.random_shift else data

    # ------------------------------------------------------------------ the margin, saved or not
    def _record_margin(self) -> None:
        #: what the margin source was, in words; saved whether or not the source itself is
        self.margin_description = self.margin_source.name
        self.margin_saved = self.margin_source.saved_with_model

    def set_margin(self, margin: str | MarginFn | MarginSource | Any, margin_key: str = "margin") -> None:
        """Give the model a margin source, e.g. after loading one trained with a margin function (never saved).

        :param margin: any margin :func:`~sb3_hjsafe.hj.margins.make_margin_source` takes.
        :param margin_key: the ``info`` key read by ``margin="info"``.
        """
        source = make_margin_source(margin, margin_key)
        source.bind(self)
        self.margin_source = source
        self._record_margin()
        self._current_margins = None  # the next learn() reads the current states' margins from the new source

    def _excluded_save_params(self) -> list[str]:
        excluded = super()._excluded_save_params()  # type: ignore[misc]
        # A margin function is the caller's code: pickling it would tie the saved model to that code (or fail on
        # what it closes over); the model saves what it was, and load() asks for it again.
        return excluded if self.margin_source.saved_with_model else [*excluded, "margin_source"]

    def save(self, path: Any, exclude: Any = None, include: Any = None) -> None:
        """SB3's ``save``; a margin function is left out (see :meth:`set_margin`), and nothing half-written is left.

        :param path: where to save (path or file-like; ``.zip`` is added to a path without a suffix, as SB3 does).
        :param exclude: names of parameters to leave out, in addition to the defaults.
        :param include: names of parameters to keep, even if excluded by default (``"margin_source"`` keeps a
            margin function, which must then pickle).
        """
        if self.margin_source.saved_with_model or "margin_source" in (include or []):
            try:
                cloudpickle.dumps(self.margin_source)
            except Exception as error:
                raise ValueError(
                    f"the {self.margin_source.name} cannot be saved with the model ({type(error).__name__}: {error}); "
                    "leave margin_source out of include= (load(path, margin=...) takes it back)"
                ) from error
        if not isinstance(path, str | pathlib.Path):
            super().save(path, exclude, include)  # type: ignore[misc]
            return
        final = pathlib.Path(path)
        final = final if final.suffix else final.with_suffix(".zip")
        with atomic_path(final) as tmp:
            super().save(tmp, exclude, include)  # type: ignore[misc]

    @classmethod
    def load(
        cls: type[SelfHJMixin],
        path: Any,
        env: Any = None,
        device: th.device | str = "auto",
        custom_objects: dict[str, Any] | None = None,
        print_system_info: bool = False,
        force_reset: bool = True,
        **kwargs: Any,
    ) -> SelfHJMixin:
        """SB3's ``load``; ``policy_kwargs`` given to check against the saved ones are completed as at construction.

        The model stores its ``policy_kwargs`` with class names resolved and the parent's defaults filled in
        (DDPG's ``n_critics=1``), without changing the caller's dict: the same dict is completed here before SB3
        compares it with the saved one.

        :param path: the saved model (path or file-like).
        :param env: the environment to run it on; ``None`` to only predict.
        :param device: device to load it on.
        :param custom_objects: saved objects to replace instead of unpickling them.
        :param print_system_info: print the system info saved with the model and the current one.
        :param force_reset: reset ``env`` before training (``False`` continues from the saved last observation and
            its margin).
        :param kwargs: attributes to set on the loaded model; ``margin`` (and ``margin_key``) give it a margin
            source (:meth:`set_margin`), as a model trained with a margin function needs to train on.
        """
        if kwargs.get("policy_kwargs") is not None:
            kwargs["policy_kwargs"] = {**cls._policy_kwargs_defaults, **(resolve_class_names(kwargs["policy_kwargs"]) or {})}
        margin = kwargs.pop("margin", None)
        margin_key = kwargs.pop("margin_key", "margin")
        model = super().load(  # type: ignore[misc]
            path, env, device, custom_objects, print_system_info, force_reset, **kwargs
        )
        if margin is not None:
            model.set_margin(margin, margin_key)
        elif not model.margin_saved:  # the constructor's default source is not the one the model was trained with
            model.margin_source = UnsavedMargin(model.margin_description)
        else:
            model._record_margin()  # the saved source itself
        return model

    def load_replay_buffer(self, path: str | pathlib.Path | io.BufferedIOBase, truncate_last_traj: bool = True) -> None:
        """SB3's ``load_replay_buffer``, refusing a buffer that keeps no margins (the current buffer then stays).

        :param path: the pickled replay buffer (from ``save_replay_buffer`` of an HJDQN / HJDDPG model).
        :param truncate_last_traj: as in SB3 (``HerReplayBuffer`` only).
        """
        previous = self.replay_buffer
        try:
            super().load_replay_buffer(path, truncate_last_traj)  # type: ignore[misc]
        except AssertionError:  # SB3 asserts that it unpickled a ReplayBuffer; the reason is given below
            pass
        loaded = self.replay_buffer
        if not isinstance(loaded, MarginStorage):
            self.replay_buffer = previous
            raise TypeError(
                f"{path} holds a {type(loaded).__name__}, which keeps no safety margins: {type(self).__name__} trains on "
                "the margins h(s), h(s') stored with each transition. Load a buffer saved by an HJDQN/HJDDPG model's "
                "save_replay_buffer, or copy the transitions into model.replay_buffer with "
                "extend(..., margins=..., next_margins=...)"
            )

    # ------------------------------------------------------------------ collecting margins
    def _setup_learn(self, *args: Any, **kwargs: Any) -> Any:
        previous_obs = self._last_obs
        result = super()._setup_learn(*args, **kwargs)  # type: ignore[misc]
        if self._last_obs is not previous_obs and isinstance(self.replay_buffer, CompactStorage):
            self.replay_buffer.detach_last_transitions()  # the envs were reset: the stored episodes end here
        if self._last_obs is not previous_obs or self._current_margins is None:
            assert self.env is not None  # set by _setup_learn
            # SB3 keeps the original observation beside the normalized one under VecNormalize
            raw_obs = self._last_obs if self._vec_normalize_env is None else self._last_original_obs
            margins = self.margin_source.reset_margins(raw_obs, self.env.unwrapped.reset_infos)
            self._current_margins = self._checked(margins, allow_nan=True)
        if self.counterfactual_actions:
            self._check_counterfactual_setup()
        return result

    def _check_counterfactual_setup(self) -> None:
        assert self.env is not None and self.replay_buffer is not None
        if not isinstance(self.env.action_space, spaces.Discrete):
            raise ValueError(
                f"counterfactual_actions=True stores the outcome of every other action, which needs a Discrete action "
                f"space; got {self.env.action_space}"
            )
        n_actions = int(self.env.action_space.n)
        if getattr(self, "samples_whole_states", False) and self.replay_buffer.buffer_size % n_actions:  # HJDQN's
            raise ValueError(
                f"action_gap_weight and counterfactual_advantage sample whole states, {n_actions} rows each: buffer_size "
                f"({self.replay_buffer.buffer_size * self.env.num_envs}) must be a multiple of {n_actions} per env"
            )
        if getattr(self.replay_buffer, "optimize_memory_usage", False):
            raise ValueError(
                "counterfactual_actions=True cannot use optimize_memory_usage=True: that buffer reads each next "
                "observation from the following row, which holds another action's transition"
            )
        if not getattr(self.replay_buffer, "handle_timeout_termination", True):
            raise ValueError(
                "counterfactual_actions=True stores each counterfactual transition as a time-limit truncation (so that "
                "its next observation is kept apart), which a buffer with handle_timeout_termination=False would take "
                "for a termination: leave replay_buffer_kwargs['handle_timeout_termination'] at True"
            )
        latent_encoder = getattr(self, "latent_encoder", None)

        def is_latent_env(layer: Any) -> bool:
            return latent_encoder is not None and getattr(layer, "encoder", None) is latent_encoder

        check_counterfactual_env(self.env, is_latent_env)

    def _store_transition(
        self,
        replay_buffer: ReplayBuffer,
        buffer_action: np.ndarray,
        new_obs: np.ndarray | dict[str, np.ndarray],
        reward: np.ndarray,
        dones: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        assert isinstance(replay_buffer, MarginStorage) and self._current_margins is not None and self.env is not None
        # Margins are those of the observations and rewards SB3 stores: the original ones under VecNormalize.
        normalizer = self._vec_normalize_env
        original_reward = normalizer.get_original_reward() if normalizer is not None else reward
        raw_obs = normalizer.get_original_obs() if normalizer is not None else new_obs
        unnormalize = normalizer.unnormalize_obs if normalizer is not None else None
        next_obs = (
            _with_terminal_observations(raw_obs, dones, infos, unnormalize)
            if isinstance(self.margin_source, CallableMargin)
            else raw_obs
        )
        next_margins = self._checked(self.margin_source.step_margins(next_obs, original_reward, infos))
        margins = np.where(np.isnan(self._current_margins), next_margins, self._current_margins)
        if self.counterfactual_actions:
            # before the real transition: the compact buffers chain it to the next step's first transition
            self._store_counterfactuals(replay_buffer, buffer_action, margins, infos)
        replay_buffer.stage_margins(margins, next_margins)
        super()._store_transition(replay_buffer, buffer_action, new_obs, reward, dones, infos)  # type: ignore[misc]
        # The agent is now in the returned states, or in the first states of new episodes where one ended.
        current = next_margins.copy()
        if np.any(dones):
            reset = self._checked(self.margin_source.reset_margins(raw_obs, self.env.unwrapped.reset_infos), allow_nan=True)
            current[dones] = reset[dones]
        self._current_margins = current

    def _store_counterfactuals(
        self, replay_buffer: ReplayBuffer, taken: np.ndarray, margins: np.ndarray, infos: list[dict[str, Any]]
    ) -> None:
        """Store the outcome of each action not taken (``info["counterfactuals"]``) as a transition from ``s``."""
        assert isinstance(replay_buffer, MarginStorage) and self.env is not None
        encoder = getattr(self, "latent_encoder", None) if self._caches_latents() else None
        ends = np.ones(self.env.num_envs, dtype=bool)  # each next observation is kept apart from the chain of steps
        for batch in counterfactual_batches(infos, taken):
            next_obs = stored_observations(self.env, batch.observations, None if encoder is None else encoder.encode_batch)
            next_margins = self._checked(self.margin_source.step_margins(next_obs, batch.rewards, batch.infos))
            replay_buffer.stage_margins(margins, next_margins)
            replay_buffer.add(self._last_obs, next_obs, batch.actions, batch.rewards, ends, batch.end_infos())  # type: ignore[arg-type]

    def _checked(self, margins: np.ndarray, allow_nan: bool = False) -> np.ndarray:
        check_finite_margins(margins, self.margin_source, allow_nan=allow_nan)
        return margins * self.margin_scale

    # ------------------------------------------------------------------ training
    def _update_gamma(self) -> None:
        if self.gamma_schedule is not None:
            self.gamma = self.gamma_schedule(self._n_updates)
        self.logger.record("train/gamma", self.gamma)

    def hj_target(self, data: MarginReplayBufferSamples, next_values: th.Tensor) -> th.Tensor:
        """The reach-avoid target of a sampled batch, given ``V_target(s')``."""
        return reach_avoid_target(data.margins, next_values, data.next_margins, data.dones, self.gamma, self.ignore_done)

    @staticmethod
    def _unsafe_fractions(data: MarginReplayBufferSamples) -> tuple[float, float]:
        """The shares of a sampled batch's states, and of its next states, inside the failure set (``h < 0``).

        An environment that ends its episodes at a failure (a crash, lava) has its failures as next states only: the
        first share stays 0 there, and the second says how often the critic sees one.
        """
        return (data.margins < 0).float().mean().item(), (data.next_margins < 0).float().mean().item()

    def _record_hj(self, critic_losses: list[float], unsafe_fractions: list[tuple[float, float]]) -> None:
        self.logger.record("train/critic_loss", float(np.mean(critic_losses)))
        states, next_states = np.mean(np.asarray(unsafe_fractions, dtype=np.float64), axis=0)
        self.logger.record("train/unsafe_fraction", float(states))
        self.logger.record("train/unsafe_next_fraction", float(next_states))


def _with_terminal_observations(
    new_obs: Any, dones: np.ndarray, infos: list[dict[str, Any]], unnormalize: Callable[[Any], Any] | None = None
) -> Any:
    """``new_obs`` with the terminal observation in place of the reset one for each finished episode.

    :param new_obs: the observations a step returned (reset ones for finished episodes).
    :param dones: which episodes finished.
    :param infos: the infos of the step (``terminal_observation``).
    :param unnormalize: maps a terminal observation back to the original one (``VecNormalize`` normalizes them).
    """
    if not np.any(dones):
        return new_obs
    next_obs = deepcopy(new_obs)
    for index in np.flatnonzero(dones):
        terminal = infos[index].get("terminal_observation")
        if terminal is None:
            continue
        if unnormalize is not None:
            terminal = unnormalize(terminal)
        if isinstance(next_obs, dict):
            for key in next_obs:
                next_obs[key][index] = terminal[key]
        else:
            next_obs[index] = terminal
    return next_obs
