"""Runs gymnasium-robotics 1.4.2's Fetch envs (and our stacking envs built on them) on mujoco >= 3.12.

What breaks: gymnasium-robotics 1.4.2's ``utils/mujoco_utils.py`` sizes a joint's slice of
``qpos``/``qvel`` in ``set_joint_qpos``, ``set_joint_qvel``, ``get_joint_qpos`` and
``get_joint_qvel`` with ``assert joint_type in (mjtJoint.mjJNT_HINGE, mjtJoint.mjJNT_SLIDE)``,
where ``joint_type = model.jnt_type[i]`` is a ``numpy.int32``. mujoco 3.12 moved its Python
bindings to pybind11 3, whose enums compare unequal to numpy integers when the enum is on the
left (``mjJNT_HINGE == np.int32(3)`` is ``False``; ``np.int32(3) == mjJNT_HINGE`` is still
``True``). ``x in (a, b)`` evaluates ``a == x``, so the assertion fails for every hinge and slide
joint, and every Fetch env raises ``AssertionError`` in ``_env_setup`` at construction; mujoco
3.3.7 to 3.11.0 are unaffected, and the upstream fix is not in gymnasium-robotics 1.4.2
(docs/performance.md, "mujoco 4"). Nothing else on the Fetch path compares an enum that way (its other
comparisons put the numpy value on the left), and our own code (``envs/stack.py``,
:mod:`~torchrl_demo.envs.sim_state`, ``demos/``) needs no change: the integration state that
:mod:`~torchrl_demo.envs.sim_state` records has the same size and layout on 3.11 and 4.0 for
these models (4.0 adds ``mjSTATE_PLASTIC``, empty here).

The patch: those four module attributes of ``gymnasium_robotics.utils.mujoco_utils`` are
replaced by functions with 1.4.2's behaviour whose joint-type test compares plain ints. Every
Fetch caller reaches them through the module (``self._utils.set_joint_qpos``, and
``robot_get_obs`` through the module's globals), so replacing the attributes is enough. The
replacements keep 1.4.2's semantics exactly, including its errors (``AssertionError`` for an
unknown joint name or a value of the wrong shape) and its quirk that ``get_joint_qvel`` reads 4
entries for a ball joint (no Fetch model has one).

:func:`apply_mujoco_compat` (called by :func:`~torchrl_demo.envs.fetch.register_fetch_envs`,
which every process that builds a Fetch env calls):

- mujoco < 3.12: does nothing;
- mujoco >= 3.12 and a gymnasium-robotics version whose code was checked
  (:data:`KNOWN_GYMNASIUM_ROBOTICS`): installs the replacements, once (idempotent);
- mujoco >= 3.12 and any other gymnasium-robotics: if that version's own helpers already handle
  a hinge joint (a fixed release), does nothing; otherwise raises :class:`MujocoCompatError`,
  since replacing functions of a version nobody read could change what they do.

The replacements must be in place before a process constructs its first Fetch env. A process
that builds one without calling ``register_fetch_envs`` (``import envs; gym.make("FetchStack3-v0")``,
or a spawned worker that unpickles an env) does not get them.
"""

from __future__ import annotations

import re

import mujoco
import numpy as np

__all__ = [
    "FIRST_BROKEN_MUJOCO",
    "KNOWN_GYMNASIUM_ROBOTICS",
    "PATCHED_FUNCTIONS",
    "MujocoCompatError",
    "apply_mujoco_compat",
    "compat_plan",
    "get_joint_qpos",
    "get_joint_qvel",
    "set_joint_qpos",
    "set_joint_qvel",
]

#: The first mujoco release whose enums compare unequal to numpy integers from the enum's side.
FIRST_BROKEN_MUJOCO = (3, 12)
#: gymnasium-robotics releases whose ``utils/mujoco_utils.py`` the replacements were checked against.
KNOWN_GYMNASIUM_ROBOTICS = ("1.4.2",)
#: The attributes of ``gymnasium_robotics.utils.mujoco_utils`` that the patch replaces.
PATCHED_FUNCTIONS = ("set_joint_qpos", "set_joint_qvel", "get_joint_qpos", "get_joint_qvel")

_J = mujoco.mjtJoint
_FREE, _BALL, _SLIDE, _HINGE = (int(t) for t in (_J.mjJNT_FREE, _J.mjJNT_BALL, _J.mjJNT_SLIDE, _J.mjJNT_HINGE))
# entries of qpos / qvel per joint type, as gymnasium-robotics 1.4.2 sizes them
_QPOS_WIDTH = {_FREE: 7, _BALL: 4, _SLIDE: 1, _HINGE: 1}
_SET_QVEL_WIDTH = {_FREE: 6, _BALL: 3, _SLIDE: 1, _HINGE: 1}
_GET_QVEL_WIDTH = {_FREE: 6, _BALL: 4, _SLIDE: 1, _HINGE: 1}  # 1.4.2 reads 4 for a ball joint (upstream quirk, kept)


class MujocoCompatError(RuntimeError):
    """gymnasium-robotics' joint helpers fail on this mujoco and the shim does not know that release.

    Args:
        *args: as ``RuntimeError``: the message, naming both versions and the fixes.

    Examples:
        >>> from torchrl_demo.envs.mujoco_compat import MujocoCompatError, compat_plan
        >>> try:
        ...     compat_plan("4.0.0", "1.9.0", lambda: False)
        ... except MujocoCompatError:
        ...     print("unknown release")
        unknown release
    """


def _version(text: str) -> tuple[int, int]:
    """``(major, minor)`` of a version string such as ``"4.0.0"`` or ``"3.12.1.dev5"``."""
    match = re.match(r"(\d+)\.(\d+)", text)
    if match is None:
        raise ValueError(f"mujoco_compat: cannot read a major.minor version from {text!r}.")
    return int(match[1]), int(match[2])


def _joint(model, name: str, widths: dict[int, int]) -> tuple[int, int]:
    """The id of joint ``name`` and its number of entries; the joint type is compared as an int."""
    joint_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)
    if joint_id == -1:
        raise AssertionError(f"Joint with name '{name}' is not part of the model!")
    return joint_id, widths[int(model.jnt_type[joint_id])]  # every mjtJoint value has an entry


def _check_value(name: str, value, ndim: int) -> np.ndarray:
    value = np.array(value)
    if ndim > 1 and value.shape != (ndim,):
        raise AssertionError(f"Value has incorrect shape {name}: {value}")
    return value


def set_joint_qpos(model, data, name, value):
    """gymnasium-robotics 1.4.2 ``mujoco_utils.set_joint_qpos``, joint type compared as an int.

    Args:
        model, data: the ``mujoco.MjModel`` and its ``mujoco.MjData``.
        name: the joint's name (``AssertionError`` if the model has none of that name).
        value: the joint's ``qpos`` entries (``AssertionError`` for a wrong shape).
    """
    joint_id, ndim = _joint(model, name, _QPOS_WIDTH)
    start = model.jnt_qposadr[joint_id]
    data.qpos[start : start + ndim] = _check_value(name, value, ndim)


def set_joint_qvel(model, data, name, value):
    """gymnasium-robotics 1.4.2 ``mujoco_utils.set_joint_qvel``, joint type compared as an int.

    Args:
        model, data: the ``mujoco.MjModel`` and its ``mujoco.MjData``.
        name: the joint's name (``AssertionError`` if the model has none of that name).
        value: the joint's ``qvel`` entries (``AssertionError`` for a wrong shape).
    """
    joint_id, ndim = _joint(model, name, _SET_QVEL_WIDTH)
    start = model.jnt_dofadr[joint_id]
    data.qvel[start : start + ndim] = _check_value(name, value, ndim)


def get_joint_qpos(model, data, name):
    """gymnasium-robotics 1.4.2 ``mujoco_utils.get_joint_qpos`` (a copy), joint type compared as an int.

    Args:
        model, data: the ``mujoco.MjModel`` and its ``mujoco.MjData``.
        name: the joint's name (``AssertionError`` if the model has none of that name).

    Returns:
        A copy of the joint's ``qpos`` entries.
    """
    joint_id, ndim = _joint(model, name, _QPOS_WIDTH)
    start = model.jnt_qposadr[joint_id]
    return data.qpos[start : start + ndim].copy()


def get_joint_qvel(model, data, name):
    """gymnasium-robotics 1.4.2 ``mujoco_utils.get_joint_qvel`` (a copy), joint type compared as an int.

    Args:
        model, data: the ``mujoco.MjModel`` and its ``mujoco.MjData``.
        name: the joint's name (``AssertionError`` if the model has none of that name).

    Returns:
        A copy of the joint's ``qvel`` entries.
    """
    joint_id, ndim = _joint(model, name, _GET_QVEL_WIDTH)
    start = model.jnt_dofadr[joint_id]
    return data.qvel[start : start + ndim].copy()


_REPLACEMENTS = {
    "set_joint_qpos": set_joint_qpos,
    "set_joint_qvel": set_joint_qvel,
    "get_joint_qpos": get_joint_qpos,
    "get_joint_qvel": get_joint_qvel,
}
# gymnasium-robotics' own functions, kept when they are replaced (the tests compare against them)
_ORIGINALS: dict = {}


def _upstream_handles_hinge(utils) -> bool:
    """Whether ``utils.get_joint_qpos`` (gymnasium-robotics' own) reads a hinge joint on this mujoco."""
    model = mujoco.MjModel.from_xml_string(
        '<mujoco><worldbody><body><joint name="h" type="hinge"/><geom size="0.1"/></body></worldbody></mujoco>'
    )
    try:
        utils.get_joint_qpos(model, mujoco.MjData(model), "h")
    except AssertionError:
        return False
    return True


def compat_plan(mujoco_version: str, robotics_version: str, upstream_handles_hinge) -> str:
    """What :func:`apply_mujoco_compat` does for these versions: ``"none"`` or ``"patch"``, or
    :class:`MujocoCompatError`.

    Args:
        mujoco_version: e.g. ``mujoco.__version__``.
        robotics_version: e.g. ``gymnasium_robotics.__version__``.
        upstream_handles_hinge: a callable, asked only for an unknown gymnasium-robotics on an affected
            mujoco: whether that release's own helpers read a hinge joint.

    Returns:
        ``"none"`` or ``"patch"``.

    Examples:
        >>> from torchrl_demo.envs.mujoco_compat import compat_plan
        >>> compat_plan("3.11.0", "1.4.2", None), compat_plan("4.0.0", "1.4.2", None)
        ('none', 'patch')
    """
    if _version(mujoco_version) < FIRST_BROKEN_MUJOCO:
        return "none"
    if robotics_version in KNOWN_GYMNASIUM_ROBOTICS:
        return "patch"
    if upstream_handles_hinge():
        return "none"  # a release with the upstream fix
    raise MujocoCompatError(
        f"gymnasium-robotics {robotics_version} fails on mujoco {mujoco_version} (its utils/mujoco_utils.py joint "
        f"helpers reject hinge and slide joints on mujoco >= {'.'.join(map(str, FIRST_BROKEN_MUJOCO))}), and "
        "torchrl_demo.envs.mujoco_compat was checked only against gymnasium-robotics "
        f"{', '.join(KNOWN_GYMNASIUM_ROBOTICS)}. "
        "Install mujoco<3.12 (constraints.txt pins a working one), or compare that release's "
        f"{', '.join(PATCHED_FUNCTIONS)} with 1.4.2's and add it to KNOWN_GYMNASIUM_ROBOTICS."
    )


def apply_mujoco_compat() -> bool:
    """Makes gymnasium-robotics' Fetch envs work on this mujoco (see the module docstring).

    Idempotent. Raises :class:`MujocoCompatError` for an unknown gymnasium-robotics release that fails
    here.

    Returns:
        Whether the replacements are installed (``False`` where none is needed).
    """
    import gymnasium_robotics  # noqa: PLC0415 (loaded only to patch it)
    from gymnasium_robotics.utils import mujoco_utils  # noqa: PLC0415 (loaded only to patch it)

    if all(getattr(mujoco_utils, name) is fn for name, fn in _REPLACEMENTS.items()):
        return True
    versions = (mujoco.__version__, gymnasium_robotics.__version__)
    plan = compat_plan(*versions, lambda: _upstream_handles_hinge(mujoco_utils))
    if plan == "none":
        return False
    for name, fn in _REPLACEMENTS.items():
        _ORIGINALS.setdefault(name, getattr(mujoco_utils, name))
        setattr(mujoco_utils, name, fn)
    return True
