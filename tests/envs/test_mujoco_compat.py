"""The mujoco >= 3.12 shim for gymnasium-robotics 1.4.2 (torchrl_demo.envs.mujoco_compat).

On the pinned mujoco (3.11) the shim must do nothing, and its replacements must behave exactly like
gymnasium-robotics' own functions, which still work there: they are compared on every joint of the
Fetch and stacking models, and a whole Fetch episode run through the replacements must reproduce the
one run through the originals bit for bit. On mujoco >= 3.12 the originals fail (checked, so that
the shim is dropped once that stops) and the replacements are installed.
"""

import os
import types

import numpy as np
import pytest

mujoco = pytest.importorskip("mujoco")
gym = pytest.importorskip("gymnasium")
gymnasium_robotics = pytest.importorskip("gymnasium_robotics")
from gymnasium_robotics.utils import mujoco_utils  # noqa: E402

import envs  # noqa: E402,F401  (registers FetchStack*)
from envs.stack import build_stack_spec  # noqa: E402
from torchrl_demo.envs import mujoco_compat  # noqa: E402
from torchrl_demo.envs.fetch import register_fetch_envs  # noqa: E402
from torchrl_demo.envs.mujoco_compat import (  # noqa: E402
    FIRST_BROKEN_MUJOCO,
    PATCHED_FUNCTIONS,
    MujocoCompatError,
    apply_mujoco_compat,
    compat_plan,
)

pytestmark = pytest.mark.mujoco
AFFECTED = mujoco_compat._version(mujoco.__version__) >= FIRST_BROKEN_MUJOCO
FETCH_XML = os.path.join(os.path.dirname(gymnasium_robotics.__file__), "envs", "assets", "fetch")
# every joint type, to cover the widths the Fetch models do not use (ball)
ALL_TYPES_XML = """<mujoco><worldbody>
  <body><joint name="hinge" type="hinge"/><geom size="0.1"/>
    <body pos="0 0 1"><joint name="slide" type="slide"/><geom size="0.1"/>
      <body pos="0 0 1"><joint name="ball" type="ball"/><geom size="0.1"/></body></body></body>
  <body pos="2 0 0"><freejoint name="free"/><geom size="0.1"/></body>
</worldbody></mujoco>"""


def _models():
    """Every Fetch model (the four gymnasium-robotics tasks, stacking with 1..6 blocks) and one with all joint types."""
    models = {name: mujoco.MjModel.from_xml_path(os.path.join(FETCH_XML, f"{name}.xml"))
              for name in ("reach", "push", "slide", "pick_and_place")}  # fmt: skip
    models.update({f"stack{n}": build_stack_spec(n).compile() for n in range(1, 7)})
    models["all_types"] = mujoco.MjModel.from_xml_string(ALL_TYPES_XML)
    return models


MODELS = _models()


def _original(name):
    """gymnasium-robotics' own function ``name``, also after the shim replaced it."""
    return mujoco_compat._ORIGINALS.get(name, getattr(mujoco_utils, name))


def _joint_names(model):
    return [model.joint(i).name for i in range(model.njnt)]


def _random_data(model, rng):
    data = mujoco.MjData(model)
    data.qpos[:] = rng.normal(size=model.nq)
    data.qvel[:] = rng.normal(size=model.nv)
    return data


def _width(model, name, field):
    """Entries of joint ``name`` in qpos/qvel, from MuJoCo's own named accessor."""
    return getattr(mujoco.MjData(model).joint(name), field).size


# --- on the installed mujoco -------------------------------------------------------------------


@pytest.mark.skipif(AFFECTED, reason=f"mujoco {mujoco.__version__} needs the shim")
def test_no_op_on_unaffected_mujoco():
    before = {name: getattr(mujoco_utils, name) for name in PATCHED_FUNCTIONS}
    assert apply_mujoco_compat() is False
    register_fetch_envs()
    assert apply_mujoco_compat() is False
    assert {name: getattr(mujoco_utils, name) for name in PATCHED_FUNCTIONS} == before
    assert all(getattr(mujoco_utils, name) is not getattr(mujoco_compat, name) for name in PATCHED_FUNCTIONS)


@pytest.mark.skipif(not AFFECTED, reason=f"mujoco {mujoco.__version__} works without the shim")
def test_originals_fail_and_the_shim_is_installed_on_affected_mujoco():
    model = MODELS["pick_and_place"]
    with pytest.raises(AssertionError):  # the upstream bug; once this fails, the shim can go
        _original("get_joint_qpos")(model, mujoco.MjData(model), "robot0:slide0")
    register_fetch_envs()
    assert apply_mujoco_compat() is True and apply_mujoco_compat() is True
    for name in PATCHED_FUNCTIONS:
        assert getattr(mujoco_utils, name) is getattr(mujoco_compat, name)
    for task in ("FetchPickAndPlace-v4", "FetchStack2-v0"):
        env = gym.make(task)
        obs, _ = env.reset(seed=0)
        obs, *_ = env.step(env.action_space.sample())
        assert np.isfinite(obs["observation"]).all()
        env.close()


# --- the replacements against gymnasium-robotics' own functions --------------------------------


@pytest.mark.parametrize("model_name", sorted(MODELS))
def test_getters_match_the_originals_and_mujoco_on_every_joint(model_name):
    model = MODELS[model_name]
    data = _random_data(model, np.random.default_rng(0))
    for joint in _joint_names(model):
        qpos = mujoco_compat.get_joint_qpos(model, data, joint)
        qvel = mujoco_compat.get_joint_qvel(model, data, joint)
        np.testing.assert_array_equal(qpos, data.joint(joint).qpos, err_msg=joint)
        if model.joint(joint).type[0] == mujoco.mjtJoint.mjJNT_BALL:
            assert qvel.size == 4  # gymnasium-robotics 1.4.2 reads 4 entries for a ball joint's 3 dofs
            np.testing.assert_array_equal(qvel[:3], data.joint(joint).qvel, err_msg=joint)
        else:
            np.testing.assert_array_equal(qvel, data.joint(joint).qvel, err_msg=joint)
        if not AFFECTED:  # the originals fail on hinge and slide joints there
            np.testing.assert_array_equal(qpos, _original("get_joint_qpos")(model, data, joint), err_msg=joint)
            np.testing.assert_array_equal(qvel, _original("get_joint_qvel")(model, data, joint), err_msg=joint)
        qpos[:] = 123.0  # a copy, as the originals return
        assert not (data.qpos == 123.0).any()


@pytest.mark.parametrize("model_name", sorted(MODELS))
def test_setters_write_what_the_originals_write_on_every_joint(model_name):
    model = MODELS[model_name]
    rng = np.random.default_rng(1)
    for joint in _joint_names(model):
        ours = _random_data(model, rng)
        qpos0, qvel0 = ours.qpos.copy(), ours.qvel.copy()
        value_p = rng.normal(size=_width(model, joint, "qpos"))
        value_v = rng.normal(size=_width(model, joint, "qvel"))
        mujoco_compat.set_joint_qpos(model, ours, joint, value_p)
        mujoco_compat.set_joint_qvel(model, ours, joint, value_v)
        np.testing.assert_array_equal(ours.joint(joint).qpos, value_p, err_msg=joint)
        np.testing.assert_array_equal(ours.joint(joint).qvel, value_v, err_msg=joint)
        adr_p, adr_v = model.joint(joint).qposadr[0], model.joint(joint).dofadr[0]
        others_p = np.delete(np.arange(model.nq), np.arange(adr_p, adr_p + value_p.size))
        others_v = np.delete(np.arange(model.nv), np.arange(adr_v, adr_v + value_v.size))
        np.testing.assert_array_equal(ours.qpos[others_p], qpos0[others_p], err_msg=joint)  # nothing else written
        np.testing.assert_array_equal(ours.qvel[others_v], qvel0[others_v], err_msg=joint)
        if AFFECTED:
            continue
        ref = mujoco.MjData(model)
        ref.qpos[:], ref.qvel[:] = qpos0, qvel0
        _original("set_joint_qpos")(model, ref, joint, value_p)
        _original("set_joint_qvel")(model, ref, joint, value_v)
        np.testing.assert_array_equal(ours.qpos, ref.qpos, err_msg=joint)
        np.testing.assert_array_equal(ours.qvel, ref.qvel, err_msg=joint)


def test_errors_are_the_originals():
    model = MODELS["all_types"]
    data = mujoco.MjData(model)
    for fn in PATCHED_FUNCTIONS:
        args = (np.zeros(7),) if fn.startswith("set") else ()
        with pytest.raises(AssertionError, match="'nope' is not part of the model"):
            getattr(mujoco_compat, fn)(model, data, "nope", *args)
        if not AFFECTED:
            with pytest.raises(AssertionError, match="'nope' is not part of the model"):
                _original(fn)(model, data, "nope", *args)
    for fn, joint, bad in (("set_joint_qpos", "free", np.zeros(6)), ("set_joint_qvel", "ball", np.zeros(4))):
        with pytest.raises(AssertionError, match=f"incorrect shape {joint}"):
            getattr(mujoco_compat, fn)(model, data, joint, bad)
        if not AFFECTED:
            with pytest.raises(AssertionError, match=f"incorrect shape {joint}"):
                _original(fn)(model, data, joint, bad)


def _episode(task, steps=50):
    env = gym.make(task)
    obs, _ = env.reset(seed=7)
    rng = np.random.default_rng(7)
    out = [np.concatenate([obs["observation"], obs["desired_goal"]])]
    for _ in range(steps):
        obs, *_ = env.step(rng.uniform(-1, 1, 4).astype(np.float32))
        out.append(np.concatenate([obs["observation"], obs["desired_goal"]]))
    env.close()
    return np.stack(out)


@pytest.mark.skipif(AFFECTED, reason="compares against the originals, which fail on this mujoco")
@pytest.mark.parametrize("task", ["FetchPickAndPlace-v4", "FetchStack2-v0"])
def test_forced_patch_reproduces_episodes_exactly(task, monkeypatch):
    """apply_mujoco_compat as on mujoco 4 (version faked), on 3.11: the same episode bit for bit."""
    register_fetch_envs()
    reference = _episode(task)
    for name in PATCHED_FUNCTIONS:
        monkeypatch.setattr(mujoco_utils, name, getattr(mujoco_utils, name))  # restored after the test
    monkeypatch.setattr(mujoco, "__version__", "4.0.0")
    monkeypatch.setattr(gymnasium_robotics, "__version__", "1.4.2")
    assert apply_mujoco_compat() is True and apply_mujoco_compat() is True
    assert all(getattr(mujoco_utils, name) is getattr(mujoco_compat, name) for name in PATCHED_FUNCTIONS)
    np.testing.assert_array_equal(_episode(task), reference)


# --- when to patch -----------------------------------------------------------------------------


def _never():
    raise AssertionError("the upstream probe must not run for this case")


@pytest.mark.parametrize(
    "mujoco_version, robotics_version, expected",
    [
        ("3.3.7", "1.4.2", "none"),
        ("3.11.0", "1.4.2", "none"),
        ("3.11.0", "9.9.9", "none"),  # unaffected mujoco: any gymnasium-robotics is left alone
        ("3.12.0", "1.4.2", "patch"),
        ("3.12.1.dev123", "1.4.2", "patch"),
        ("4.0.0", "1.4.2", "patch"),
        ("10.0", "1.4.2", "patch"),
    ],
)
def test_plan_by_version(mujoco_version, robotics_version, expected):
    assert compat_plan(mujoco_version, robotics_version, _never) == expected


def test_unknown_gymnasium_robotics_on_affected_mujoco():
    assert compat_plan("4.0.0", "1.5.0", lambda: True) == "none"  # a release with the upstream fix
    with pytest.raises(MujocoCompatError, match=r"gymnasium-robotics 1\.5\.0 fails on mujoco 4\.0\.0.*mujoco<3\.12"):
        compat_plan("4.0.0", "1.5.0", lambda: False)


def test_unreadable_version_is_an_error():
    with pytest.raises(ValueError, match="'four'"):
        compat_plan("four", "1.4.2", _never)


def test_upstream_probe_sees_the_installed_behaviour():
    original = types.SimpleNamespace(get_joint_qpos=_original("get_joint_qpos"))
    assert mujoco_compat._upstream_handles_hinge(original) is (not AFFECTED)
    assert mujoco_compat._upstream_handles_hinge(mujoco_compat) is True
