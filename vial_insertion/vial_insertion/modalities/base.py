"""The modality interface and its registry.

The workflow calls, in this order: ``before_pick(ctx)`` with the gripper open and nothing in
it, ``after_grasp(ctx)`` with the vial just grasped and not yet moved, and ``insert(ctx)``
with the vial held at the transit height over the detected target. ``ctx`` is the trial's
``workflow.InsertContext``: its steps (``go_above``, ``descend``, ``detect``, ``new_search``,
``phase``...) carry the safety checks, so a modality only decides. ``insert`` returns a
``workflow.InsertOutcome``: release here, or the failure reason (or it raises
``workflow.TrialAbort``). The workflow opens the gripper, and only where the release rule
allows.

One instance serves one trial (``create`` makes a fresh one), so a modality may keep per-trial
state on itself.
"""

REGISTRY = {}


class Modality:
    """One way of inserting the vial; subclasses set ``name`` and implement ``insert``."""

    name = ''
    # The fingertips it runs with (the paper: rubber pads for visual and force, DIGIT
    # sensors for the tactile method); the DIGIT grasp sits higher (TrialConfig.for_fingertips).
    fingertips = 'rubber'

    def before_pick(self, ctx):
        """Run before the pick, with the gripper open and empty (nothing by default)."""

    def after_grasp(self, ctx):
        """Run once the vial is grasped, before it moves (nothing by default)."""

    def insert(self, ctx):
        """Insert the vial held over the target; return a workflow.InsertOutcome."""
        raise NotImplementedError


def register(cls):
    """Register a Modality subclass under its ``name`` (a class decorator)."""
    name = getattr(cls, 'name', '')
    if not isinstance(name, str) or not name:
        raise ValueError(f'{cls.__name__} has no modality name')
    if name in REGISTRY and REGISTRY[name] is not cls:
        raise ValueError(f'modality {name!r} is already registered')
    REGISTRY[name] = cls
    return cls


def names():
    """Return the registered modality names, sorted."""
    return sorted(REGISTRY)


def create(name):
    """Return a fresh instance of the modality ``name``; ValueError for an unknown name."""
    if not isinstance(name, str) or name not in REGISTRY:
        raise ValueError(f'unknown modality {name!r}; known: {", ".join(names())}')
    return REGISTRY[name]()
