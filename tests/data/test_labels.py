"""Contact labels agree with the sim: stage against the task's own contact force and the pad loads,
"loose" without pad contact, "holding" while grasped in the air, slip risk rising when the gripper
opens slightly and the plug slides, visibility by ray cast (a seated plug tip is hidden)."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from tests.data import synth_fixtures as fx
from tests.sim.plug_pose import plug_at_depth
from unitac_jax.data.labels import LabelConfig, make_labeler
from unitac_jax.schema import DOMINANT_MODALITIES, SLIP_RISKS, STAGES
from unitac_jax.sim import make_env

LOOSE, HOLDING, CONTACT = (STAGES.index(s) for s in ("loose", "holding", "contact"))
CFG = LabelConfig()


def _expected_stage(pad_fn, world_force):
    loaded = pad_fn >= CFG.touch_force
    in_world = world_force >= CFG.touch_force
    return np.where(loaded.any(-1) & in_world, CONTACT, np.where(loaded.all(-1) & ~in_world, HOLDING, LOOSE))


def _check_stage_against_sim(out):
    eps = out.batch.episodes
    pad_fn = eps.pad_wrench[..., 2]
    expected = _expected_stage(pad_fn, out.trace["task_force"])
    # The label decodes contacts itself; the task's privileged force is an independent sum.
    agree = (eps.labels.stage == expected).mean()
    assert agree > 0.99, agree
    loose = eps.labels.stage == LOOSE
    assert (pad_fn[loose] < CFG.touch_force).any(-1).all(), "loose never has both pads loaded"


def test_insert_stage_matches_sim():
    out = fx.insert_run()
    _check_stage_against_sim(out)
    stage = out.batch.episodes.labels.stage
    assert (stage[:, 0] == HOLDING).all(), "the plug starts grasped in the air"


def test_wipe_stage_matches_sim_and_has_contact():
    out = fx.wipe_run()
    _check_stage_against_sim(out)
    stage = out.batch.episodes.labels.stage
    assert ((stage == CONTACT).mean(axis=1) > 0.25).all(), "wiping presses the sponge on the board"
    contact = stage == CONTACT
    lv = out.batch.episodes.labels.intensity
    np.testing.assert_allclose(
        lv[contact], np.clip(out.trace["task_force"][contact] / CFG.force_scale, 0, 1), rtol=0.05, atol=0.01
    )


def test_seated_plug_tip_is_hidden_from_both_cameras():
    # A tip on the socket floor is behind the walls for both cameras. (A pin pressed on a wall is not
    # hidden: box-box contacts lie on the wall's top edge at the mouth too, which both cameras can see.)
    # The first-person camera's ray meets a wall 3.3 mm before the tip's corner contacts: the rule once let
    # any geom within 4 mm count as the point itself.
    env = fx.insert_env()
    labeler = make_labeler(env, CFG)
    # The tip 0.05 mm into the socket floor (MuJoCo C forward, so its contact force is solved).
    d = mjx.put_data(env.mj_model, plug_at_depth(env, env.task.socket_depth + 0.00005))
    _, fn = labeler._contacts(env.mjx_model, d)
    assert float(jnp.max(fn)) > 0.0, "the tip presses on the floor"
    assert not np.asarray(jax.jit(labeler._contact_visible)(env.mjx_model, d)).any()


def test_held_plug_is_seen_and_hidden_contacts_make_touch_dominant():
    out = fx.insert_run()
    lab = out.batch.episodes.labels
    seated_contact = (out.trace["phase"] == 2) & (lab.stage == CONTACT)
    holding = lab.stage == HOLDING
    # In the air the wrist camera, looking down between the fingers, sees the held plug.
    assert lab.visible[holding][:, 0].mean() > 0.5
    dom = lab.dominant[seated_contact & ~lab.visible.any(-1)]
    assert (dom == DOMINANT_MODALITIES.index("tactile")).all()


PUSH_STEPS = (10, 18)  # control steps of a downward push on the plug
PUSH_N = 7.5  # N: more than a 2 mm squeeze holds (measured: the plug slides at ≈ 5 cm/s)


@functools.cache
def _push_trace():
    """insert_usb held still in a light grasp (2 mm squeeze) while the plug is pushed down with PUSH_N."""
    # The creeping grasp (no stick-slip element): this tests the labels on a plug that slides in a light grasp,
    # and without the element the 2 mm squeeze lets the push slide it at a steady rate the label must report.
    env = make_env("insert_usb", episode_steps=60, tactile=False, cameras=False, **{"physics.stiction": False})
    labeler = make_labeler(env)
    steps = 40
    width = env.task.grasp_width
    action = np.concatenate([env.home_ctrl[:7], [width - 0.002]]).astype(np.float32)
    dt = 1.0 / 30

    def run(key):
        state = env.reset(key)
        p = state.perturb
        t0, t1 = PUSH_STEPS
        wrench = jnp.zeros_like(p.schedule_wrench).at[0, 0, 2].set(-PUSH_N)  # object, first event, -z
        push = p.replace(
            onset=jnp.full_like(p.onset, t0 * dt),
            duration=jnp.full_like(p.duration, (t1 - t0) * dt),
            schedule_wrench=wrench,
        )
        state = state.replace(perturb=push)
        carry = labeler.init(state)

        def body(c, _):
            state, carry = c
            carry, lab = labeler(carry, state)
            return (env.step(state, jnp.asarray(action)), carry), (lab, state.info["pad_wrench"], carry)

        _, out = jax.lax.scan(body, (state, carry), None, length=steps)
        return out

    lab, pad, rel = jax.jit(run)(jax.random.PRNGKey(0))
    return jax.tree.map(np.asarray, (lab, pad, rel))


def test_slip_risk_rises_when_the_object_slides_in_the_grasp():
    lab, pad, rel = _push_trace()
    t0, t1 = PUSH_STEPS
    before = slice(2, t0)
    assert (lab.stage[before] == HOLDING).all(), lab.stage
    assert (pad[before, :, 2] >= CFG.touch_force).all()
    assert (lab.slip_risk[before] == SLIP_RISKS.index("low")).all(), lab.slip_score[before]
    # While pushed (and still between the pads) the plug slides down through the light grasp ...
    loaded = (pad[:, :, 2] >= CFG.touch_force).all(-1)
    during = np.zeros(len(loaded), bool)
    during[t0 + 1 : t1] = True
    during &= loaded
    assert during.sum() >= 3, loaded
    last = np.nonzero(during)[0][-1]
    assert np.linalg.norm(rel[last] - rel[t0]) > 0.0005
    # ... and the label says so: high risk, far above the steady grasp's score.
    assert (lab.slip_risk[during] == SLIP_RISKS.index("high")).mean() > 0.5, lab.slip_score[during]
    assert lab.slip_score[during].min() > 2 * lab.slip_score[before].max()
    assert lab.slip_risk[-1] == SLIP_RISKS.index("low"), lab.slip_score[-5:]
