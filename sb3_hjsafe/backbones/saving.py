"""Saving and loading a model's registry backbone: its spec in the data, its weights once, checks on the way in.

A frozen backbone's weights are one ``backbone`` entry of the saved zip; a fine-tuned one's are in the policy's
state dict, stored once (the networks share its tensors). ``load`` rebuilds the module from the saved
:class:`~sb3_hjsafe.backbones.spec.BackboneSpec` without fetching any weights, loads the saved ones and checks the
checksum; a request for another backbone, or parameters from another backbone, are refused.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING, Any, TypeVar

import torch as th
from stable_baselines3.common.save_util import load_from_zip_file

if TYPE_CHECKING:
    from sb3_hjsafe.backbones import Backbone
    from sb3_hjsafe.backbones.spec import BackboneSpec

#: the keys of a fine-tuned backbone inside a policy state dict
IN_POLICY = ".features_extractor.backbone."

SelfBackboneSaving = TypeVar("SelfBackboneSaving", bound="BackboneSaving")


def _mismatch(ours: Mapping[str, th.Tensor], theirs: Mapping[str, th.Tensor]) -> str | None:
    missing = sorted(set(ours) - set(theirs))
    unexpected = sorted(set(theirs) - set(ours))
    shapes = [
        f"{k} {tuple(theirs[k].shape)} vs {tuple(ours[k].shape)}"
        for k in ours
        if k in theirs and ours[k].shape != theirs[k].shape
    ]
    if not (missing or unexpected or shapes):
        return None

    def few(items: list[str]) -> str:
        return "[" + ", ".join(items[:6]) + (f", ... {len(items) - 6} more" if len(items) > 6 else "") + "]"

    return f"missing keys {few(missing)}; unexpected keys {few(unexpected)}; shape mismatches (file vs model) {few(shapes)}"


class BackboneSaving:
    """SB3's save / load / set_parameters for a model that holds a registry backbone (a base of ``BackboneMixin``)."""

    backbone: Backbone | None
    backbone_spec: BackboneSpec | None
    finetune: bool

    def _excluded_save_params(self) -> list[str]:
        excluded = ["backbone", "latent_encoder", "_sampling_from_latents", "_backbone_compiled"]
        return [*super()._excluded_save_params(), *excluded]  # type: ignore[misc]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        state_dicts, variables = super()._get_torch_save_params()  # type: ignore[misc]
        if self.backbone_spec is not None and not self.finetune:
            # A frozen backbone is outside the policy: its weights are saved once, as their own entry.
            state_dicts = [*state_dicts, "backbone"]
        return state_dicts, variables

    def save(self, path: Any, exclude: Any = None, include: Any = None) -> None:
        """SB3's ``save``, recording the checksum of the backbone's current weights in its spec.

        :param path: where to save (path or file-like).
        :param exclude: names of parameters to leave out, in addition to the defaults.
        :param include: names of parameters to keep, even if excluded by default.
        """
        spec = self.backbone_spec
        if self.backbone is None or spec is None:
            super().save(path, exclude, include)  # type: ignore[misc]
            return
        # Fine-tuning, or set_parameters from another file, changes the weights the checksum must describe.
        current = spec.with_weights_of(self.backbone)
        vars(self)["backbone_spec"] = current.to_dict()  # the saved data holds plain values, readable as JSON
        try:
            super().save(path, exclude, include)  # type: ignore[misc]
        finally:
            self.backbone_spec = current

    def _saved_backbone_state(self, params: Mapping[str, Any]) -> tuple[str, dict[str, th.Tensor]] | None:
        if "backbone" in params:
            return "frozen", dict(params["backbone"])
        policy = params.get("policy") or {}
        prefixes = sorted({key.split(IN_POLICY)[0] for key in policy if IN_POLICY in key})
        if not prefixes:
            return None
        head = prefixes[0] + IN_POLICY  # the networks share the module: one copy of the keys is its state
        return "fine-tuned", {key[len(head) :]: value for key, value in policy.items() if key.startswith(head)}

    def set_parameters(self, load_path_or_dict: Any, exact_match: bool = True, device: th.device | str = "auto") -> None:
        """SB3's ``set_parameters``, refusing parameters whose backbone is not this model's.

        :param load_path_or_dict: a saved model (path or file-like) or a dict of state dicts.
        :param exact_match: require every module of the model to be in the parameters.
        :param device: device to load the tensors on.
        """
        if isinstance(load_path_or_dict, dict):
            params = load_path_or_dict
        else:
            _, params, _ = load_from_zip_file(load_path_or_dict, device=device, load_data=False)
        saved = self._saved_backbone_state(params)
        where = "the parameters" if isinstance(load_path_or_dict, dict) else f"the parameters in {load_path_or_dict}"
        if self.backbone is None or self.backbone_spec is None:
            if saved is not None:
                raise ValueError(f"{where} hold a {saved[0]} backbone, but this model has backbone=None")
        elif saved is None:
            if exact_match:
                raise ValueError(f"{where} hold no backbone weights, but this model has a {self.backbone_spec.describe()}")
        else:
            mode = "fine-tuned" if self.finetune else "frozen"
            if saved[0] != mode:
                raise ValueError(f"{where} hold a {saved[0]} backbone, but this model has a {self.backbone_spec.describe()}")
            problem = _mismatch(self.backbone.state_dict(), saved[1])
            if problem is not None:
                raise ValueError(
                    f"{where} hold the weights of another backbone than this model's "
                    f"{self.backbone_spec.describe()}: {problem}"
                )
        super().set_parameters(params, exact_match, device)  # type: ignore[misc]

    @classmethod
    def load(
        cls: type[SelfBackboneSaving],
        path: Any,
        env: Any = None,
        device: th.device | str = "auto",
        custom_objects: dict[str, Any] | None = None,
        print_system_info: bool = False,
        force_reset: bool = True,
        **kwargs: Any,
    ) -> SelfBackboneSaving:
        """SB3's ``load``; the backbone is rebuilt from the saved spec and weights, with no download.

        ``backbone`` / ``backbone_kwargs`` / ``finetune`` / ``finetune_blocks`` / ``adapter_rank`` may be passed to
        assert what the file must hold: a saved model keeps the backbone it was trained with, so another one is refused.

        :param path: the saved model (path or file-like).
        :param env: the environment to run it on (raw observations); ``None`` to only predict.
        :param device: device to load it on.
        :param custom_objects: saved objects to replace instead of unpickling them.
        :param print_system_info: print the system info saved with the model and the current one.
        :param force_reset: reset ``env`` before training.
        :param kwargs: attributes to set on the loaded model.
        """
        requested = {
            key: kwargs.pop(key)
            for key in ("backbone", "backbone_kwargs", "finetune", "finetune_blocks", "adapter_rank")
            if key in kwargs
        }
        try:
            model = super().load(  # type: ignore[misc]
                path, env, device, custom_objects, print_system_info, force_reset, **kwargs
            )
        except KeyError as error:
            # SB3's load retries a failed set_parameters with a DQN-only patch, which turns our ValueError into a
            # KeyError for other algorithms: report the real cause.
            if isinstance(error.__context__, ValueError):
                raise error.__context__ from None
            raise
        model._check_loaded_backbone(path, requested)
        return model

    def _check_loaded_backbone(self, path: Any, requested: Mapping[str, Any]) -> None:
        spec = self.backbone_spec
        if spec is None:
            if requested.get("backbone") is not None:
                raise ValueError(f"{path} holds a model without a backbone; got backbone={requested['backbone']!r}")
            return
        from sb3_hjsafe.backbones import Backbone

        assert self.backbone is not None
        name = requested.get("backbone")
        name = name.cfg.name if isinstance(name, Backbone) else name
        kwargs = requested.get("backbone_kwargs") or {}
        wanted = {
            "name": name,
            "size": kwargs.get("size"),
            "image_size": kwargs.get("image_size"),
            "finetune": requested.get("finetune"),
            "finetune_blocks": requested.get("finetune_blocks"),
            "adapter_rank": requested.get("adapter_rank"),
        }
        clashes = [
            f"{key}={value!r} (saved: {spec[key]!r})"
            for key, value in wanted.items()
            if value is not None and value != spec[key]
        ]
        if clashes:
            raise ValueError(
                f"{path} holds a model trained with a {spec.describe()}; it cannot be loaded with {', '.join(clashes)}. "
                "A saved model keeps its backbone: load it without these arguments, or train a new model"
            )
        spec.verify(self.backbone, str(path))
