"""Pushes tied to a task phase: the env detects the phase event inside `step` (jit / vmap), records its control
step, and the push starts within one control step of it, identically on every run of the same seed."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from unitac_jax.config import ConfigError
from unitac_jax.data.synth import reset_episode
from unitac_jax.sim import make_env, perturb

STEPS = 14
# The plug is let go (the gripper opens) above the socket and drops onto it: its first contact with the
# fixture is the "contact" event. Onsets 0 and 0.1 s (3 control steps) after it; an up-push, so the drop is
# slowed only after contact.
AT_CONTACT = perturb.PerturbProfile(
    targets=("object",),
    force_range=(0.05, 0.05),
    onset_phase="contact",
    onset_range=(0.0, 0.0),
    duration_range=(5.0, 5.0),
    direction=(0.0, 0.0, 1.0),
)
LATER = dataclasses.replace(AT_CONTACT, onset_range=(0.1, 0.1))
# A fixture bump at first contact: the socket slides 3 mm and turns 0.05 rad over 0.1 s (3 control steps).
BUMP = dataclasses.replace(
    perturb.PROFILES["bump"],
    fixture_shift_range=(0.003, 0.003),
    fixture_yaw_range=(0.05, 0.05),
    onset_phase="contact",
    onset_range=(0.0, 0.0),
    duration_range=(0.1, 0.1),
)
PROFILES = (AT_CONTACT, LATER, perturb.PROFILES["clean"], BUMP)


@pytest.fixture(scope="module")
def dropped():
    env = make_env("insert_usb", tactile=False, cameras=False, episode_steps=STEPS)
    open_hand = np.array(env.home_ctrl, np.float32)
    open_hand[-1] = env.ctrl_hi[-1]

    @jax.jit
    def run(key):
        keys = jax.random.split(key, len(PROFILES))
        s = jax.vmap(lambda k, i: reset_episode(env, PROFILES, k, None, i))(keys, jnp.arange(len(PROFILES)))

        def body(s, _):
            events = jax.vmap(
                lambda st: perturb.phase_vector(env.task.phase_events(env.ids, env.mjx_model, st.data, st.info))
            )(s)
            s = jax.vmap(env.step, in_axes=(0, None))(s, jnp.asarray(open_hand))
            socket = s.data.mocap_pos[:, env.ids["socket_mocap"], :2]
            mouth = jax.vmap(env.privileged)(s)["target_pos"][:, :2]
            return s, (
                events[:, perturb.PHASES.index("contact")],
                s.perturb.active[:, 0],
                s.perturb.phase_step,
                perturb.pushed(s.perturb),
                socket,
                mouth,
                s.perturb.fixture_shift,
            )

        _, out = jax.lax.scan(body, s, None, length=STEPS)
        return jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), out)  # [episodes, steps]

    return env, run


def test_a_contact_push_starts_within_one_control_step_of_first_contact(dropped):
    env, run = dropped
    event, active, phase_step, *_ = jax.device_get(run(jax.random.PRNGKey(3)))
    first_event = [int(np.argmax(e)) if e.any() else None for e in event]
    assert first_event[0] is not None and 0 < first_event[0] < STEPS - 5, f"the plug never touched: {event[0]}"
    for row, delay in ((0, 0), (1, 3)):
        k = first_event[row]
        assert phase_step[row, -1] == k, (row, phase_step[row])  # the event's control step is recorded
        assert not active[row, : k + delay].any()  # nothing before the event (+ the onset)
        # state t+1 carries the wrench applied during step t, so the push seen from state k + 1 + delay acted
        # from control step k + delay: within one step of the event for onset 0
        assert active[row, k + delay], (row, k, active[row])
    assert not active[2].any() and (phase_step[2] == 0).all()  # clean: timed from reset (step 0), never pushed


def test_a_bump_slides_the_fixture_by_its_draw_over_its_window_and_it_stays(dropped):
    """The socket stays put until first contact, slides linearly over the bump's 3 control steps (from the step that sees it) to exactly
    the drawn 3 mm, then stays; the mouth the expert reads moves with it; the steps are flagged as pushed."""
    _, run = dropped
    event, active, _, pushed, socket, mouth, shift = jax.device_get(run(jax.random.PRNGKey(3)))
    k = int(np.argmax(event[3]))
    assert event[3].any() and 0 < k < STEPS - 5, f"the plug never touched: {event[3]}"
    assert np.linalg.norm(shift[3, -1, :2]) == pytest.approx(0.003, rel=1e-5) and abs(shift[3, -1, 2]) == 0.05
    moved = socket[3] - socket[3, 0]
    # row t is the state after control step t; the event is seen in the state step k starts from
    assert np.abs(moved[:k]).max() < 1e-9  # nothing before the event
    np.testing.assert_allclose(moved[k], shift[3, -1, :2] / 3, atol=1e-6)  # a third in its first step
    np.testing.assert_allclose(moved[k + 2 :], np.broadcast_to(shift[3, -1, :2], moved[k + 2 :].shape), atol=1e-6)
    # the mouth turns with the socket about the socket's origin, so it moves by about the shift
    assert np.linalg.norm((mouth[3, -1] - mouth[3, 0]) - shift[3, -1, :2]) < 0.002
    assert pushed[3, k : k + 3].all() and not pushed[3, :k].any() and not pushed[3, k + 3 :].any()
    assert not active[3].any()  # a bump is not a push on the part
    assert np.abs(socket[2] - socket[2, 0]).max() == 0 and not pushed[2].any()  # clean: the socket never moves


def test_the_same_seed_gives_the_same_phase_step_and_pushes(dropped):
    _, run = dropped
    a = jax.device_get(run(jax.random.PRNGKey(3)))
    b = jax.device_get(run(jax.random.PRNGKey(3)))
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)


def test_a_phase_the_task_lacks_is_refused_when_the_env_is_built():
    with pytest.raises(ConfigError, match="has no phase 'mesh'"):
        make_env(
            "insert_usb", tactile=False, cameras=False, perturbation=dataclasses.replace(AT_CONTACT, onset_phase="mesh")
        )
