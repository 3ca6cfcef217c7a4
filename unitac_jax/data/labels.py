"""Contact labels at every control step, from the sim state, in `episode.Labels` form.

All quantities come from MJX's contact list and constraint forces (`unitac_jax.sim.tactile`), the pad
wrenches the env already computes (`state.info["pad_wrench"]`: fx, fy, fn per pad) and the object's pose
in the hand. Definitions (thresholds in `LabelConfig`):

stage
  A pad is *loaded* when its normal force fn ≥ `touch_force`. The object is *in the environment* when
  the summed normal force of its contacts with anything other than the pads (fixture, socket, surface,
  table) is ≥ `touch_force`.
    contact  — some pad is loaded and the object is in the environment (a held part or tool touches the
               world: a plug on the socket, a sponge on the board);
    holding  — both pads are loaded and the object is not in the environment;
    loose    — otherwise (no pad loaded, or one pad brushing a free object).
intensity, intensity_level
  The force that defines the stage, normalised by `force_scale` and clipped to [0, 1]: the object–world
  force in `contact`, the mean pad normal force (the grip) in `holding`, 0 in `loose`. Levels: none below
  `level_edges[0]`, light, moderate, strong above `level_edges[2]`.
slip_score, slip_risk
  max(friction use, slip speed / `slip_speed_scale`) while a pad is loaded (0 when loose), where friction
  use = max over loaded pads of |f_tangential| / (μ · fn), μ the pad–object pair friction of the (possibly
  randomised) model, and slip speed = speed of the object's centre relative to the hand in the pad plane
  (hand x, z; the pads face along hand y), finite-differenced over the control step. Risk: low below
  `risk_edges[0]`, medium, high at or above `risk_edges[1]`.
visible [wrist, first_person]
  In `contact`: a camera sees the contact when at least one active object–world contact point is inside
  its field of view and `mujoco.mjx.ray` from the camera toward it hits nothing in front of it: no geom
  of the contact itself (the object, or the world geom it touches) more than `occlusion_tol` before it,
  and no other geom more than `occluder_tol` before it (so a plug tip on its socket floor is hidden by the
  walls beside it, the middle of a sponge's face by the sponge, but its edge pressing the board is seen;
  a hand in front of a camera hides the contact as it would for a real camera). In `holding` / `loose`
  (where the pad–object interface itself is always behind a finger): the camera sees the region when the
  ray toward the object's centre first hits the object. mjx.ray casts no cylinders (an MJX limit), so
  cylinder geoms never occlude.
dominant
    loose:   vision if any camera sees the region, else balanced;
    holding: vision / balanced / tactile for slip risk low / medium / high;
    contact: tactile if no camera sees the region, the slip risk is high or the force is strong, else
             balanced.

`make_labeler(env)` precomputes the static ids; `labeler.init(state)` gives the carry (the object's
previous pose in the hand) and `labeler(carry, state, model=None) -> (carry, Labels)` is pure, jittable
and vmappable.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from unitac_jax.data.episode import Labels
from unitac_jax.schema import CAMERAS, DOMINANT_MODALITIES, INTENSITIES, SLIP_RISKS, STAGES
from unitac_jax.sim import tactile as tactile_lib

_LOOSE, _HOLDING, _CONTACT = (STAGES.index(s) for s in ("loose", "holding", "contact"))
_VISION, _BALANCED, _TACTILE = (DOMINANT_MODALITIES.index(s) for s in ("vision", "balanced", "tactile"))
_MEDIUM, _HIGH = SLIP_RISKS.index("medium"), SLIP_RISKS.index("high")
_STRONG = INTENSITIES.index("strong")


@dataclasses.dataclass(frozen=True)
class LabelConfig:
    touch_force: float = 0.3  # N: a pad is loaded / the object touches the world above this
    force_scale: float = 20.0  # N that maps to intensity 1
    level_edges: tuple[float, float, float] = (0.025, 0.25, 0.6)  # none | light | moderate | strong
    slip_speed_scale: float = 0.01  # m/s of object-in-hand motion that counts as slip score 1
    risk_edges: tuple[float, float] = (0.5, 0.85)  # low | medium | high
    occlusion_tol: float = 0.004  # m: a hit on the contact's own geoms this close before the point is the point
    occluder_tol: float = 0.0005  # m: a hit on any other geom this close before the point does not hide it


@dataclasses.dataclass(frozen=True)
class Labeler:
    env: Any
    cfg: LabelConfig
    object_body: int
    pad_geoms: tuple[int, int]
    pad_pairs: tuple[np.ndarray, np.ndarray]  # per pad: indices into pair_friction of its pairs with the object
    fallback_mu: float
    geom_body: np.ndarray
    cams: tuple[int, ...]
    cam_tan: tuple[tuple[float, float], ...]  # per camera (tan half-fov x, y)

    def init(self, state) -> jax.Array:
        return self._object_in_hand(state.data)

    def __call__(self, carry: jax.Array, state, model: mjx.Model | None = None) -> tuple[jax.Array, Labels]:
        m = self.env.mjx_model if model is None else model
        d = state.data
        cfg = self.cfg
        env_force, _ = self._world_contact(m, d)
        pad = state.info["pad_wrench"]  # [2, 3] fx, fy, fn
        fn = jnp.maximum(pad[:, 2], 0.0)
        ft = jnp.linalg.norm(pad[:, :2], axis=-1)
        loaded = fn >= cfg.touch_force
        in_world = env_force >= cfg.touch_force
        stage = jnp.where(
            jnp.any(loaded) & in_world, _CONTACT, jnp.where(jnp.all(loaded) & ~in_world, _HOLDING, _LOOSE)
        )

        force = jnp.where(stage == _CONTACT, env_force, jnp.where(stage == _HOLDING, jnp.mean(fn), 0.0))
        intensity = jnp.clip(force / cfg.force_scale, 0.0, 1.0)
        level = jnp.sum(intensity[None] >= jnp.asarray(cfg.level_edges), axis=0)

        mu = self._pad_friction(m)
        use = jnp.where(loaded, ft / jnp.maximum(mu * fn, 1e-6), 0.0)
        rel = self._object_in_hand(d)
        speed = jnp.linalg.norm((rel - carry)[jnp.array([0, 2])]) * 30.0  # control rate (schema.CONTROL_HZ)
        slip_score = jnp.where(jnp.any(loaded), jnp.maximum(jnp.max(use), speed / cfg.slip_speed_scale), 0.0)
        risk = jnp.sum(slip_score[None] >= jnp.asarray(cfg.risk_edges), axis=0)

        visible = jnp.where(stage == _CONTACT, self._contact_visible(m, d), self._object_visible(m, d))
        seen = jnp.any(visible)
        dominant = jnp.where(
            stage == _LOOSE,
            jnp.where(seen, _VISION, _BALANCED),
            jnp.where(
                stage == _HOLDING,
                jnp.where(risk >= _HIGH, _TACTILE, jnp.where(risk >= _MEDIUM, _BALANCED, _VISION)),
                jnp.where(~seen | (risk >= _HIGH) | (level >= _STRONG), _TACTILE, _BALANCED),
            ),
        )
        labels = Labels(
            stage=stage.astype(jnp.int8),
            intensity=intensity.astype(jnp.float32),
            intensity_level=level.astype(jnp.int8),
            slip_risk=risk.astype(jnp.int8),
            slip_score=slip_score.astype(jnp.float32),
            visible=visible,
            dominant=dominant.astype(jnp.int8),
        )
        return rel, labels

    # ------------------------------------------------------------------ pieces
    def _object_in_hand(self, d) -> jax.Array:
        tcp = self.env.tcp_site
        return d.site_xmat[tcp].reshape(3, 3).T @ (d.xpos[self.object_body] - d.site_xpos[tcp])

    def _contacts(self, m, d):
        con = d._impl.contact  # pylint: disable=protected-access
        fn = tactile_lib.contact_forces(m, d)[:, 0] * (con.dist < con.includemargin)
        return con, fn

    def _world_contact(self, m, d):
        con, fn = self._contacts(m, d)
        if fn.shape[0] == 0:
            return jnp.zeros(()), d.xpos[self.object_body]
        body = jnp.asarray(self.geom_body)
        b0, b1 = body[con.geom[:, 0]], body[con.geom[:, 1]]
        pads = jnp.asarray(self.pad_geoms)
        touches_pad = jnp.any(con.geom[:, :, None] == pads[None, None], axis=(1, 2))
        obj = (b0 == self.object_body) | (b1 == self.object_body)
        f = fn * (obj & ~touches_pad)
        total = jnp.sum(f)
        point = jnp.sum(con.pos * f[:, None], 0) / jnp.maximum(total, 1e-9)
        return total, jnp.where(total > 0, point, d.xpos[self.object_body])

    def _pad_friction(self, m) -> jax.Array:
        out = []
        for idx in self.pad_pairs:
            if idx.size:
                out.append(jnp.max(m.pair_friction[jnp.asarray(idx), 0]))
            else:
                out.append(jnp.asarray(self.fallback_mu))
        return jnp.stack(out)

    def _in_view(self, d, cam, vec):
        tan_x, tan_y = self.cam_tan[self.cams.index(cam)]
        local = d.cam_xmat[cam].reshape(3, 3).T @ vec  # camera looks along its local -z
        depth = -local[2]
        return (depth > 1e-3) & (jnp.abs(local[0]) <= tan_x * depth) & (jnp.abs(local[1]) <= tan_y * depth)

    def _contact_visible(self, m, d) -> jax.Array:
        """[cameras] some object–world contact point is in view with nothing in front of it."""
        con, fn = self._contacts(m, d)
        if fn.shape[0] == 0:
            return jnp.zeros((len(self.cams),), bool)
        body = jnp.asarray(self.geom_body)
        pads = jnp.asarray(self.pad_geoms)
        touches_pad = jnp.any(con.geom[:, :, None] == pads[None, None], axis=(1, 2))
        obj = (body[con.geom[:, 0]] == self.object_body) | (body[con.geom[:, 1]] == self.object_body)
        live = obj & ~touches_pad & (fn > 0)
        out = []
        for cam in self.cams:
            origin = d.cam_xpos[cam]

            def seen(point, pair):
                vec = point - origin
                dist = jnp.linalg.norm(vec)
                frac, geom = mjx.ray(m, d, origin, vec)  # distance in units of |vec|: 1 is the point itself
                before = dist - frac * dist
                # The ray may meet the contact's own surfaces (the object, or the world geom it touches) a
                # little before the point; anything else that close in front (a socket wall beside a
                # seated pin's tip) hides it.
                own = (body[geom] == self.object_body) | (geom == pair[0]) | (geom == pair[1])
                tol = jnp.where(own, self.cfg.occlusion_tol, self.cfg.occluder_tol)
                clear = (frac < 0) | (before <= tol)
                return self._in_view(d, cam, vec) & clear

            out.append(jnp.any(jax.vmap(seen)(con.pos, con.geom) & live))
        return jnp.stack(out)

    def _object_visible(self, m, d) -> jax.Array:
        """[cameras] the ray to the object's centre first hits the object itself (it is in sight)."""
        point = d.xpos[self.object_body]
        body = jnp.asarray(self.geom_body)
        out = []
        for cam in self.cams:
            origin = d.cam_xpos[cam]
            vec = point - origin
            _, geom = mjx.ray(m, d, origin, vec * 1.05)
            hit_object = (geom >= 0) & (body[jnp.maximum(geom, 0)] == self.object_body)
            out.append(self._in_view(d, cam, vec) & hit_object)
        return jnp.stack(out)


def make_labeler(env, cfg: LabelConfig = LabelConfig()) -> Labeler:
    """Static contact-label extractor for `env` (an `unitac_jax.sim.env.Env`)."""
    mj = env.mj_model
    obj = int(env.task.held_body(env.ids))
    geom_body = np.asarray(mj.geom_bodyid, np.int32)
    pads = tuple(int(p) for p in env.pad_geom_ids)
    pairs = []
    for pad in pads:
        g1, g2 = np.asarray(mj.pair_geom1), np.asarray(mj.pair_geom2)
        other = np.where(g1 == pad, g2, np.where(g2 == pad, g1, -1))
        sel = np.nonzero((other >= 0) & (geom_body[np.maximum(other, 0)] == obj))[0]
        pairs.append(sel.astype(np.int32))
    if mj.mat_rgba.shape[0] == 0:
        raise ValueError("labels: the scene has no materials; mjx.ray needs at least one")
    cam_ids = tuple(int(c) for c in env.cam_ids)
    h, w = env.obs_spec.image_hw
    tans = []
    for c in cam_ids:
        tan_y = float(np.tan(np.deg2rad(mj.cam_fovy[c]) / 2))
        tans.append((tan_y * w / h, tan_y))
    if len(cam_ids) != len(CAMERAS):
        raise ValueError(f"labels: env has cameras {cam_ids}, expected one per {CAMERAS}")
    return Labeler(
        env=env,
        cfg=cfg,
        object_body=obj,
        pad_geoms=pads,
        pad_pairs=tuple(pairs),
        fallback_mu=float(env.cfg.robot.pad_friction),
        geom_body=geom_body,
        cams=cam_ids,
        cam_tan=tuple(tans),
    )
