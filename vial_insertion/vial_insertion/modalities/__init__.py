"""The insertion modalities, one module each, registered by name.

A modality is a ``base.Modality`` subclass decorated with ``base.register``; every module of
this package is imported here, so a new modality is a new module and nothing else: the
workflow (``vial_insertion.workflow``) finds it by its ``name``.

Modules: ``visual`` (the paper's baseline), ``force`` and ``tactile`` (the paper's multi-modal
methods), ``force_tactile`` (both stop signals at once, the paper's future work), ``compliant``
(force-mode descents, beyond the paper); ``guarded``
holds what the three guarded methods share (the descend, assess, search loop).
"""

import importlib
import pkgutil

from vial_insertion.modalities.base import create, Modality, names, register, REGISTRY

__all__ = ['create', 'Modality', 'names', 'register', 'REGISTRY']

for _info in pkgutil.iter_modules(__path__):
    if not _info.name.startswith('_'):
        importlib.import_module(f'{__name__}.{_info.name}')
