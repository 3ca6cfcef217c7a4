"""Contact labels agree with the sim: stage against the task's own contact force and the pad loads,
"loose" without pad contact, "holding" while grasped in the air, slip risk rising when the gripper
opens slightly and the plug slides, visibility by ray cast (a seated plug tip is hidden)."""

import functools

import jax
import jax.numpy as jnp
import numpy as np

from tests.data import synth_fixtures as fx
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
    np.testing.assert_allclose(lv[contact], np.clip(out.trace["task_force"][contact] / CFG.force_scale, 0, 1),
                               rtol=0.05, atol=0.01)


def test_seated_plug_tip_is_hidden_from_both_cameras():
    out = fx.insert_run()
    lab = out.batch.episodes.labels
    seated_contact = (out.trace["phase"] == 2) & (lab.stage == CONTACT)
    if seated_contact.any():
        assert not lab.visible[seated_contact].any(axis=-1).mean() > 0.5
    holding = lab.stage == HOLDING
    # In the air the grasp point between the pads is seen by the first-person camera most of the time.
    assert lab.visible[holding][:, 1].mean() > 0.5
    dom = lab.dominant[seated_contact & ~lab.visible.any(-1)]
    assert (dom == DOMINANT_MODALITIES.index("tactile")).all()


@functools.cache
def _release_trace():
    """insert_usb held in place while the gripper opens from its grip to just past the plug width."""
    env = make_env("insert_usb", episode_steps=60, tactile=False, cameras=False)
    labeler = make_labeler(env)
    steps = 45
    width = env.task.grasp_width
    opening = np.concatenate([np.full(10, width - 0.007), np.linspace(width - 0.007, width + 0.001, 25),
                              np.full(steps - 35, width + 0.001)]).astype(np.float32)

    def run(key):
        state = env.reset(key)
        carry = labeler.init(state)

        def body(c, g):
            state, carry = c
            carry, lab = labeler(carry, state)
            action = jnp.concatenate([jnp.asarray(env.home_ctrl[:7]), g[None]])
            rel = carry
            nxt = env.step(state, action)
            return (nxt, carry), (lab, state.info["pad_wrench"], rel)

        _, out = jax.lax.scan(body, (state, carry), jnp.asarray(opening))
        return out

    lab, pad, rel = jax.jit(run)(jax.random.PRNGKey(0))
    return jax.tree.map(np.asarray, (lab, pad, rel))


def test_slip_risk_rises_when_the_grip_opens():
    lab, pad, rel = _release_trace()
    assert (lab.stage[:10] == HOLDING).all()
    assert (lab.slip_risk[:10] == SLIP_RISKS.index("low")).all(), lab.slip_score[:10]
    drop = np.linalg.norm(rel - rel[0], axis=-1)
    sliding = np.nonzero(drop > 0.001)[0]
    assert sliding.size, "the plug should slide out of the opened grasp"
    first = sliding[0]
    # Before (or as) the plug moves 1 mm in the hand, the score has risen to high.
    assert lab.slip_score[: first + 1].max() >= CFG.risk_edges[1], lab.slip_score
    assert lab.slip_score[: first + 1].max() > 3 * lab.slip_score[:10].max()
    # Once no pad carries it, the stage is loose (or the plug rests on the socket: not holding).
    free = (pad[:, :, 2] < CFG.touch_force).all(-1)
    assert free.any()
    assert (lab.stage[free] != HOLDING).all()
