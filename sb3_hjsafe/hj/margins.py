"""Where the safety margin ``h(s)`` of a state comes from: the env's ``info``, its reward, or a function.

A margin source turns what a ``VecEnv`` returns into one margin per environment, for the first state of an
episode (``reset_margins``) and for the state each step returns (``step_margins``). ``h > 0`` is safe.
"""

from __future__ import annotations

import importlib
import inspect
import warnings
from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping, Sequence
from typing import Any, Protocol, runtime_checkable

import numpy as np
from torch import nn

from sb3_hjsafe.common.utils import import_user_module

MarginFn = Callable[[Any, dict[str, Any]], float]

#: ``margin: {KIND: PATH}`` in a config: the class (as ``"module:Class"``) whose ``load(PATH)`` gives an object
#: that offers itself as a margin source. Named, not imported, so that this module needs none of them.
MARGIN_FILES: dict[str, str] = {"classifier": "sb3_hjsafe.classifier:FailureClassifier"}


@runtime_checkable
class ProvidesMargin(Protocol):
    """Anything that can serve as the margin source of an HJ model (a trained failure classifier does)."""

    def as_margin_source(self) -> MarginSource:
        """The margin source that reads ``h`` from this object."""
        ...


class MarginSource(ABC):
    """Base class: one margin per environment, ``NaN`` where the source cannot tell (see :class:`RewardMargin`)."""

    #: a short description used in error messages
    name: str = "margin source"
    #: whether it is saved inside the HJ model: a declarative source (an info key, the reward, a classifier's
    #: weights) is; a function is code of the caller's, which a saved model must not depend on
    saved_with_model: bool = True

    @abstractmethod
    def reset_margins(self, observations: Any, infos: Sequence[dict[str, Any]]) -> np.ndarray:
        """Margins of the first states of episodes, shape ``(n_envs,)``."""

    @abstractmethod
    def step_margins(self, observations: Any, rewards: np.ndarray, infos: Sequence[dict[str, Any]]) -> np.ndarray:
        """Margins of the states a step returned (terminal states for finished episodes), shape ``(n_envs,)``."""

    def bind(self, model: Any) -> None:
        """Check that this source suits ``model`` (called when the HJ model is set up; a no-op by default).

        :param model: the HJ model that reads margins from this source.
        """
        return None


class InfoMargin(MarginSource):
    """The margin the environment reports in ``info[key]`` with every state (the package's env convention)."""

    def __init__(self, key: str = "margin") -> None:
        self.key = key
        self.name = f"info[{key!r}]"

    def _read(self, infos: Sequence[dict[str, Any]]) -> np.ndarray:
        values = []
        for index, info in enumerate(infos):
            if self.key not in info:
                raise ValueError(
                    f"env {index} returned no {self.name} (its info keys: {sorted(info)}). Use an environment that "
                    f"reports the safety margin there, set margin_key to the right key, or pass margin='reward' "
                    f"or a callable margin=lambda obs, info: ..."
                )
            values.append(info[self.key])
        return np.asarray(values, dtype=np.float32)

    def reset_margins(self, observations: Any, infos: Sequence[dict[str, Any]]) -> np.ndarray:
        return self._read(infos)

    def step_margins(self, observations: Any, rewards: np.ndarray, infos: Sequence[dict[str, Any]]) -> np.ndarray:
        return self._read(infos)


class RewardMargin(MarginSource):
    """The reward of a step is the margin of the state it returns (``DubinsCarEnv(reward="margin")`` does so).

    The first state of an episode has no reward; it takes the margin of its successor (one time step away).
    A reward that is never negative (highway-env's lie in ``[0, 1]``) marks no state as a failure, and the critic
    then learns nothing about safety: after :data:`NEVER_NEGATIVE_STEPS` non-negative margins a warning says so.
    """

    name = "reward"

    def __init__(self) -> None:
        self.seen = 0
        self.warned = False

    def reset_margins(self, observations: Any, infos: Sequence[dict[str, Any]]) -> np.ndarray:
        return np.full(len(infos), np.nan, dtype=np.float32)

    def step_margins(self, observations: Any, rewards: np.ndarray, infos: Sequence[dict[str, Any]]) -> np.ndarray:
        margins = np.asarray(rewards, dtype=np.float32).reshape(-1)
        if not self.warned:
            if np.any(margins < 0):
                self.warned = True  # a failure was seen: the rewards are margins, nothing to say
            else:
                self.seen += len(margins)
                if self.seen >= NEVER_NEGATIVE_STEPS:
                    self.warned = True
                    warnings.warn(
                        f"margin='reward': none of the first {self.seen} rewards was negative, so no state counts as "
                        "a failure (h < 0) and the critic learns no unsafe set. If the reward is not a signed "
                        "margin, pass margin='info' with the env's margin key, or a margin function",
                        UserWarning,
                        stacklevel=2,
                    )
        return margins


class CostMargin(MarginSource):
    """Failure labels as a margin: ``info[key]``, a cost that is positive in unsafe states (Safety-Gymnasium's and
    OmniSafe's ``info["cost"]``), gives ``h = -1`` where the cost is positive and ``h = +1`` where it is not.

    A label says which side of the failure set a state is on, not how far from it: the critic's values then lie in
    ``[-1, 1]`` and grow from the labels alone, as a failure classifier's ``h`` would let them grow more smoothly. A
    first state whose ``info`` carries no cost (Safety-Gymnasium's ``reset`` gives none) takes the label of its
    successor, as :class:`RewardMargin` does.
    """

    def __init__(self, key: str = "cost") -> None:
        self.key = key
        self.name = f"cost info[{key!r}]"

    def _labels(self, infos: Sequence[dict[str, Any]], at_reset: bool) -> np.ndarray:
        labels = []
        for index, info in enumerate(infos):
            if self.key not in info:
                if at_reset:
                    labels.append(np.nan)
                    continue
                raise ValueError(
                    f"env {index} returned no info[{self.key!r}] with a step (its info keys: {sorted(info)}): margin="
                    "'cost' reads a cost there; give the key with margin_key=..."
                )
            labels.append(-1.0 if float(info[self.key]) > 0 else 1.0)
        return np.asarray(labels, dtype=np.float32)

    def reset_margins(self, observations: Any, infos: Sequence[dict[str, Any]]) -> np.ndarray:
        return self._labels(infos, at_reset=True)

    def step_margins(self, observations: Any, rewards: np.ndarray, infos: Sequence[dict[str, Any]]) -> np.ndarray:
        return self._labels(infos, at_reset=False)


#: how many non-negative reward margins :class:`RewardMargin` sees before it warns that no state is a failure
NEVER_NEGATIVE_STEPS = 1_000


class CallableMargin(MarginSource):
    """``fn(observation, info) -> float`` for the observation of one environment and the info returned with it.

    The observation is the one SB3 stores: image observations arrive channel-first (SB3's ``VecTransposeImage``),
    under ``VecNormalize`` the original one, and with a frozen backbone encoded, as latents. When an episode ends,
    ``fn`` gets its terminal observation and the info of that last step (SB3 has already reset the env, so read
    the state from them, not from the env). A function of three arguments, ``fn(observation, info, env_index)``,
    also gets the index of the environment in the VecEnv. A margin that needs the simulator's own state is best
    computed inside the env, by a wrapper that writes ``info["margin"]`` (then ``margin="info"``, which is saved).
    """

    saved_with_model = False
    #: whether ``fn`` takes the env index as a third argument
    takes_index = False

    @property
    def reads_trunk_outputs(self) -> bool:
        """Whether it reads the frozen trunk's outputs of a partially fine-tuned backbone (a failure classifier on
        that backbone can); an ordinary function reads images or latents, and is refused there."""
        return False

    def __init__(self, fn: MarginFn) -> None:
        self.fn = fn
        self.name = f"margin function {getattr(fn, '__name__', type(fn).__name__)}"
        self.takes_index = _positional_arity(fn) >= 3

    def _apply(self, observations: Any, infos: Sequence[dict[str, Any]]) -> np.ndarray:
        def one(index: int) -> Any:
            if isinstance(observations, dict):
                return {key: value[index] for key, value in observations.items()}
            return observations[index]

        fn: Callable[..., Any] = self.fn
        values = [fn(one(i), info, i) if self.takes_index else fn(one(i), info) for i, info in enumerate(infos)]
        return np.asarray([self._checked(value, i) for i, value in enumerate(values)], dtype=np.float32)

    def _checked(self, value: Any, index: int) -> float:
        """``value`` as a float, or a ``TypeError`` naming this source and the env (``None``, a bool, an array)."""
        try:
            # np.asarray(None, float) is NaN, and a bool is no signed distance: both are refused here
            number = None if value is None or isinstance(value, bool | np.bool_) else np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError):
            number = None
        if number is None or number.ndim != 0:
            raise TypeError(f"{self.name} returned {value!r} for env {index}: a margin function must return one number")
        return float(number)

    def reset_margins(self, observations: Any, infos: Sequence[dict[str, Any]]) -> np.ndarray:
        return self._apply(observations, infos)

    def step_margins(self, observations: Any, rewards: np.ndarray, infos: Sequence[dict[str, Any]]) -> np.ndarray:
        return self._apply(observations, infos)


class NamedMargin(CallableMargin):
    """A margin function named ``"module:function"`` (as configs and the command line give it): saved by name.

    The model keeps the reference, not the code: it loads anywhere, and the function is imported when the model
    next reads a margin.

    :param reference: ``"package.module:function"``.
    """

    saved_with_model = True

    def __init__(self, reference: str) -> None:
        module, _, function = reference.partition(":")
        if not (module and function) or ":" in function:
            raise ValueError(f"a margin function is named 'module:function', got {reference!r}")
        self.reference = reference
        self.name = f"margin function {reference}"
        self._fn: MarginFn | None = None

    @property
    def fn(self) -> MarginFn:  # type: ignore[override]
        if self._fn is None:
            module, _, function = self.reference.partition(":")
            try:
                found = getattr(import_user_module(module), function)  # a module in the current folder too
            except (ImportError, AttributeError) as error:
                raise ValueError(f"cannot import the {self.name}: {error}") from error
            if not callable(found):
                raise TypeError(f"{self.reference} is a {type(found).__name__}, not a margin function")
            self._fn, self.takes_index = found, _positional_arity(found) >= 3
        return self._fn

    def __getstate__(self) -> dict[str, Any]:
        return {"reference": self.reference}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__init__(state["reference"])  # type: ignore[misc]


def _positional_arity(fn: Callable[..., Any]) -> int:
    """How many positional arguments ``fn`` takes (2, as documented, for ``fn(*args)`` or where it cannot be told)."""
    try:
        parameters = inspect.signature(fn).parameters.values()
    except (TypeError, ValueError):  # some builtins and extension callables have no signature
        return 2
    kinds = [p.kind for p in parameters]
    if inspect.Parameter.VAR_POSITIONAL in kinds:
        return 2  # fn(*args): called as documented, with the observation and the info
    return sum(kind in (inspect.Parameter.POSITIONAL_ONLY, inspect.Parameter.POSITIONAL_OR_KEYWORD) for kind in kinds)


class UnsavedMargin(MarginSource):
    """Stands in, in a loaded model, for a margin function that was not saved with it: using it says what to do.

    :param name: the description of the margin the model was trained with.
    """

    saved_with_model = False

    def __init__(self, name: str) -> None:
        self.name = name

    def _refuse(self) -> np.ndarray:
        raise ValueError(
            f"this model was trained with a {self.name}, which is code of its own and not saved with the model: "
            "pass it again to train on, as load(path, env, margin=fn) or model.set_margin(fn)"
        )

    def reset_margins(self, observations: Any, infos: Sequence[dict[str, Any]]) -> np.ndarray:
        return self._refuse()

    def step_margins(self, observations: Any, rewards: np.ndarray, infos: Sequence[dict[str, Any]]) -> np.ndarray:
        return self._refuse()


def make_margin_source(spec: Any, key: str = "margin") -> MarginSource:
    """The one resolver of margin specs, for the Python API and for configs alike.

    :param spec: ``"info"`` (``info[key]``), ``"reward"``, ``"cost"`` (failure labels from ``info["cost"]``, or
        ``info[key]``: :class:`CostMargin`), ``"module:function"`` (a margin function by name, as
        configs give one), a callable ``fn(obs, info) -> float``, a
        :class:`MarginSource`, an object offering one (:class:`ProvidesMargin`, such as a trained
        :class:`~sb3_hjsafe.classifier.FailureClassifier`: its ``h(z)``), or a config's mapping
        ``{classifier: PATH}`` (a saved classifier; kinds in :data:`MARGIN_FILES`).
    :param key: the ``info`` key read by ``"info"``.
    """
    if isinstance(spec, MarginSource):
        return spec
    if isinstance(spec, ProvidesMargin):
        return spec.as_margin_source()
    if isinstance(spec, nn.Module):  # callable, but not a margin function: forward() takes a batch of tensors
        raise TypeError(f"a module as margin must offer as_margin_source() (a FailureClassifier), not {type(spec).__name__}")
    if isinstance(spec, Mapping):
        return make_margin_source(load_margin_file(spec), key)
    if isinstance(spec, str):
        if spec == "info":
            return InfoMargin(key)
        if spec == "reward":
            return RewardMargin()
        if spec == "cost":  # the key defaults to the cost's own, not the margin's
            return CostMargin("cost" if key == "margin" else key)
        if ":" in spec:
            return NamedMargin(spec)
        raise ValueError(f"unknown margin source {spec!r}; valid: {VALID_SPECS}")
    if callable(spec):
        return CallableMargin(spec)
    raise TypeError(f"margin must be {VALID_SPECS}, got {type(spec).__name__}")


#: the margin specs :func:`make_margin_source` takes, in words
VALID_SPECS = (
    "'info', 'reward', 'cost', 'module:function', a callable, a MarginSource, a FailureClassifier, or {classifier: PATH}"
)


def load_margin_file(spec: Mapping[str, Any]) -> ProvidesMargin:
    """The object a config's ``{KIND: PATH}`` names, loaded (``{classifier: PATH}``: a saved failure classifier).

    :param spec: a one-entry mapping from a kind in :data:`MARGIN_FILES` to a path.
    """
    if len(spec) != 1 or next(iter(spec)) not in MARGIN_FILES:
        raise ValueError(
            f"margin as a mapping must be one of {[f'{{{kind}: PATH}}' for kind in MARGIN_FILES]}, got {dict(spec)!r}"
        )
    kind, path = next(iter(spec.items()))
    module, name = MARGIN_FILES[kind].split(":")
    loaded = getattr(importlib.import_module(module), name).load(path)
    if not isinstance(loaded, ProvidesMargin):
        raise TypeError(f"{MARGIN_FILES[kind]}.load({path!r}) gave a {type(loaded).__name__}, which offers no margin source")
    return loaded


def check_finite_margins(margins: np.ndarray, source: MarginSource, allow_nan: bool = False) -> None:
    """Raise a ``ValueError`` naming the environments whose margin is NaN or infinite."""
    bad = ~np.isfinite(margins)
    if allow_nan:
        bad &= ~np.isnan(margins)
    if bad.any():
        envs = np.flatnonzero(bad).tolist()
        raise ValueError(f"{source.name} gave non-finite margin(s) {margins[bad].tolist()} for env(s) {envs}")
