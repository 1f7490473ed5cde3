"""Loading the G1 for MJX and stepping it at the control rate (mujoco_playground's `base.py`).

Menagerie's `scene_mjx.xml` (floor, 49 explicit contact pairs with the feet as Menagerie defines them,
0.004 s, kp 75 / kv 2 position actuators, kp 20 at the ankles and wrists) is put on the device with
`mjx.put_model(..., impl=...)`; `impl` is "jax" (default) or "warp" where the installed MJX has
the MuJoCo-Warp backend. One control step is `N_SUBSTEPS` physics steps under `lax.scan`.

The model and the data template go on `jax.local_devices()[0]`, not MJX's default `jax.devices()[0]`:
under jax.distributed that is process 0's device, which no other process can address.

MJX's own code is not written for `jax_numpy_rank_promotion="raise"` (the test suite's setting), so
every call into it runs under `_mjx_ok()`, which allows rank promotion for that trace only.
"""

from __future__ import annotations

import contextlib
import functools

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import Env

from jaxschur.robot import g1

from . import constants as C

IMPLS = ("jax", "warp")


def _mjx_ok():
    return jax.numpy_rank_promotion("allow")


@functools.cache
def mj_model(variant: str = C.SCENE_VARIANT):
    """A fresh `mujoco.MjModel` of the variant (cached; treat as read-only, copy before editing)."""
    import mujoco

    return mujoco.MjModel.from_xml_path(str(g1.model_path(variant)))


def warp_available() -> bool:
    try:
        import mujoco_warp  # noqa: F401
    except Exception:
        return False
    return True


def put_model(model, impl: str = "jax", device=None):
    """`mjx.put_model` on `device` (None: this process's first device) with a clear error for an impl
    this install lacks."""
    from mujoco import mjx

    if impl not in IMPLS:
        raise ValueError(f"unknown MJX impl {impl!r}; choose from {IMPLS}")
    if impl == "warp" and not warp_available():
        raise RuntimeError("impl='warp' needs MuJoCo Warp (`pip install warp-lang mujoco-warp`) and a CUDA GPU")
    with _mjx_ok():
        return mjx.put_model(model, device=device or jax.local_devices()[0], impl=impl)


def n_substeps(model, ctrl_dt: float) -> int:
    n = int(round(ctrl_dt / float(model.opt.timestep)))
    if n < 1 or abs(n * float(model.opt.timestep) - ctrl_dt) > 1e-6:
        raise ValueError(f"ctrl_dt {ctrl_dt} is not a multiple of the model's timestep {model.opt.timestep}")
    return n


class G1Env(Env):
    """The G1 in MJX at the control rate. Subclasses define reset, step and observation_size.

    `sys` is the `mjx.Model`: Brax's DomainRandomizationVmapWrapper swaps it per env.
    """

    def __init__(self, variant: str = C.SCENE_VARIANT, impl: str = "jax", ctrl_dt: float = C.CTRL_DT):
        from mujoco import mjx

        self._mj_model = mj_model(variant)
        self._impl = impl
        self.sys = put_model(self._mj_model, impl)
        self._ctrl_dt = float(ctrl_dt)
        self._n_substeps = n_substeps(self._mj_model, ctrl_dt)
        with _mjx_ok():
            self._data0 = mjx.make_data(self.sys, device=jax.local_devices()[0])  # template, never stepped
        self._ctrl_lo = jnp.asarray(self._mj_model.actuator_ctrlrange[:, 0], jnp.float32)
        self._ctrl_hi = jnp.asarray(self._mj_model.actuator_ctrlrange[:, 1], jnp.float32)
        # actuator i drives hinge i (Menagerie order), checked once here
        assert np.array_equal(self._mj_model.actuator_trnid[:, 0], np.arange(1, C.NUM_DOF + 1)), "actuator order"

    @property
    def mj_model(self):
        return self._mj_model

    @property
    def dt(self) -> float:
        return self._ctrl_dt

    @property
    def n_substeps(self) -> int:
        return self._n_substeps

    @property
    def action_size(self) -> int:
        return C.NUM_DRIVEN

    @property
    def backend(self) -> str:
        return "mjx"

    def pipeline_init(self, qpos, qvel, ctrl):
        """Data at (qpos, qvel) with body poses filled (`mjx.kinematics`); ctrl (29,) held."""
        from mujoco import mjx

        d = self._data0.replace(qpos=qpos, qvel=qvel, ctrl=ctrl)
        with _mjx_ok():
            return mjx.kinematics(self.sys, d)

    def pipeline_step(self, data, ctrl):
        """N_SUBSTEPS physics steps at fixed ctrl (29,)."""
        from mujoco import mjx

        data = data.replace(ctrl=jnp.clip(ctrl, self._ctrl_lo, self._ctrl_hi))

        def sub(d, _):
            return mjx.step(self.sys, d), None

        with _mjx_ok():
            data, _ = jax.lax.scan(sub, data, None, length=self._n_substeps)
        return data


@contextlib.contextmanager
def allow_rank_promotion():
    """For callers that trace MJX or Brax code themselves (the curation rollout, PPO)."""
    with _mjx_ok():
        yield
