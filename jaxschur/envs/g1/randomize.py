"""Light domain randomisation for the tracker: floor friction, body masses, random pushes.

Follows mujoco_playground's `randomize.py`: a function `(mjx.Model, rng (B, 2)) -> (batched model,
in_axes)` for Brax's DomainRandomizationVmapWrapper, drawing one model per env. Menagerie's scene
defines every floor contact as an explicit `<pair>`, whose friction is `pair_friction` (the geoms'
own friction is unused for pairs), so that is what is scaled. Masses are scaled per body with the
inertia scaled alike (the same shape, denser or lighter). Pushes are a velocity kick to the pelvis
every `push_every_s`, applied by the env's step (`push`), not a model change.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp


@dataclasses.dataclass(frozen=True)
class RandomizeConfig:
    model: bool = True  # friction and masses (through the training wrapper)
    friction: tuple[float, float] = (0.5, 1.2)  # sliding friction of every contact pair
    mass_scale: tuple[float, float] = (0.9, 1.1)  # per body
    push: bool = True
    push_every_s: float = 3.0
    push_speed: float = 0.4  # m/s, horizontal kick to the pelvis


def randomize_model(sys, rng, cfg: RandomizeConfig | None = None):
    """sys: an `mjx.Model`; rng: (B, 2) keys. Returns (model with batched friction and masses, in_axes)."""
    cfg = cfg or RandomizeConfig()

    @jax.vmap
    def draw(key):
        k_f, k_m = jax.random.split(key)
        f = jax.random.uniform(k_f, (), minval=cfg.friction[0], maxval=cfg.friction[1])
        pair_friction = sys.pair_friction.at[:, 0:2].set(f)  # (npair, 5): two sliding directions
        scale = jax.random.uniform(k_m, sys.body_mass.shape, minval=cfg.mass_scale[0], maxval=cfg.mass_scale[1])
        scale = scale.at[0].set(1.0)  # the world body
        return pair_friction, sys.body_mass * scale, sys.body_inertia * scale[:, None]

    pair_friction, body_mass, body_inertia = draw(rng)
    batched = sys.tree_replace({"pair_friction": pair_friction, "body_mass": body_mass, "body_inertia": body_inertia})
    in_axes = jax.tree.map(lambda _: None, sys)
    in_axes = in_axes.tree_replace({"pair_friction": 0, "body_mass": 0, "body_inertia": 0})
    return batched, in_axes


def push(key, qvel, step, cfg: RandomizeConfig, ctrl_dt: float):
    """qvel (nv,) -> qvel with a random horizontal pelvis kick on every `push_every_s`-th step.

    step: the env's step count since its reset (scalar, traced)."""
    if not cfg.push or cfg.push_speed <= 0:
        return qvel
    every = max(1, int(round(cfg.push_every_s / ctrl_dt)))
    k_dir, k_mag = jax.random.split(key)
    angle = jax.random.uniform(k_dir, (), minval=-jnp.pi, maxval=jnp.pi)
    speed = jax.random.uniform(k_mag, (), minval=0.0, maxval=cfg.push_speed)
    kick = speed * jnp.stack([jnp.cos(angle), jnp.sin(angle)])
    on = ((step % every) == every - 1).astype(qvel.dtype)
    return qvel.at[0:2].add(on * kick)
