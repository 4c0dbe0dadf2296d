"""Helpers without a subject of their own (files, CPU, actions as vectors), and the earlier module paths.

The HJ core now lives in :mod:`sb3_hjsafe.hj` and the backbone glue in :mod:`sb3_hjsafe.backbones`. A model saved
before names its replay buffer, margin and gamma schedule by their earlier modules (``sb3_hjsafe.common.buffers``
...), and unpickling imports those: :data:`MOVED` maps each earlier path to its module, so the earlier names import
the same module objects (one class each, wherever it is named from) and such models load as they did.
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.machinery
import importlib.util
import sys
from types import ModuleType

#: earlier module path -> where it is now
MOVED = {
    "sb3_hjsafe.common.reach_avoid": "sb3_hjsafe.hj.reach_avoid",
    "sb3_hjsafe.common.hj_mixin": "sb3_hjsafe.hj.mixin",
    "sb3_hjsafe.common.margins": "sb3_hjsafe.hj.margins",
    "sb3_hjsafe.common.buffers": "sb3_hjsafe.hj.buffers",
    "sb3_hjsafe.common.compact_buffers": "sb3_hjsafe.hj.compact_buffers",
    "sb3_hjsafe.common.algorithms": "sb3_hjsafe.hj.algorithms",
    "sb3_hjsafe.common.augmentation": "sb3_hjsafe.hj.augmentation",
    "sb3_hjsafe.common.backbone_setup": "sb3_hjsafe.backbones.setup",
    "sb3_hjsafe.common.backbone_saving": "sb3_hjsafe.backbones.saving",
}


class MovedModules(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """Finds each earlier path of :data:`MOVED` and gives the module it moved to."""

    def find_spec(self, name: str, path: object = None, target: object = None) -> importlib.machinery.ModuleSpec | None:
        return importlib.util.spec_from_loader(name, self) if name in MOVED else None

    def create_module(self, spec: importlib.machinery.ModuleSpec) -> ModuleType:
        return importlib.import_module(MOVED[spec.name])

    def exec_module(self, module: ModuleType) -> None:  # the module it moved to is imported already
        pass


if not any(isinstance(finder, MovedModules) for finder in sys.meta_path):
    sys.meta_path.append(MovedModules())
