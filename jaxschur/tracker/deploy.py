"""The tracker as a standalone policy a robot's deployment stack loads without JAX: weights + layout.

`export_deploy(policy, out_dir)` writes two files:

    policy.npz   float32 arrays, numpy alone reads them (no pickle):
                   obs_mean (O,), obs_std (O,)       Brax's observation normaliser
                   kernel_<i> (in, out), bias_<i> (out,)   the policy MLP, i = 0 .. L-1
    policy.json  format, sizes, the observation layout (each piece's name, offset, size, meaning),
                 the action layout (driven joints, scale, residual base, held joints, stand pose),
                 control rate and actuators, the formula below, and the training config.

What it reproduces is Brax's `ppo_networks.make_inference_fn(networks)(params, deterministic=True)`
for the networks `jaxschur.tracker.policy.make_networks` builds (brax 0.14.2):

    x = (obs - obs_mean) / obs_std        running_statistics.normalize, no clipping of x; obs_std is
                                          the state's stored std, i.e. sqrt(var + std_eps) clipped to
                                          [1e-6, 1e6] when the statistics were last updated
                                          (normalize_observations=False: mean 0, std 1)
    h = swish(x @ kernel_i + bias_i)      for every hidden layer; swish(z) = z * sigmoid(z), the
                                          default activation of make_ppo_networks (flax linen.swish)
    a = tanh(h @ kernel_L-1 + bias_L-1)   NormalTanhDistribution.mode: tanh of the Gaussian's loc.
                                          The MLP's last layer outputs (loc, scale) of size 2A; only
                                          the loc half is exported, the scale half only matters when
                                          sampling.

The action then becomes position targets exactly as `jaxschur.envs.g1.tracking.targets` computes them
(`DeployPolicy.targets` here). `DeployPolicy.load(dir).act(obs)` is the reference implementation; this
module imports only numpy, json and the standard library at the top (JAX is imported inside
`export_deploy`), so it can be copied into a stack on its own. `export_deploy` checks its output against
`TrackerPolicy.act` on random observations before returning.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

FORMAT = "jaxschur-tracker-deploy-1"
WEIGHTS_FILE, LAYOUT_FILE = "policy.npz", "policy.json"

FORMULA = (
    "x = (obs - obs_mean) / obs_std",
    "h = swish(h @ kernel_i + bias_i) for i < L-1 (h = x first); swish(z) = z * sigmoid(z)",
    "action = tanh(h @ kernel_{L-1} + bias_{L-1})  # (23,), in (-1, 1)",
    "base = ref_dof[t+1] if action.residual else action.stand_dof  # (29,), Menagerie order",
    "target = ref_dof[t+1]; target[action.indices] = base[action.indices] + action.scale * clip(action, -1, 1)",
    "target = clip(target, actuators.ctrl_range)  # position targets of the PD actuators, held for ctrl_dt",
)


# ----------------------------------------------------------------------------- numpy reference


def _swish(z: np.ndarray) -> np.ndarray:
    return z * (0.5 * (1.0 + np.tanh(0.5 * z)))  # z * sigmoid(z), without exp overflow


class DeployPolicy:
    """The exported policy in numpy: `act(obs)` is the deterministic action, `targets` the PD targets."""

    def __init__(self, obs_mean: np.ndarray, obs_std: np.ndarray, kernels, biases, layout: dict):
        self.obs_mean = np.asarray(obs_mean, np.float32)
        self.obs_std = np.asarray(obs_std, np.float32)
        self.kernels = tuple(np.asarray(k, np.float32) for k in kernels)
        self.biases = tuple(np.asarray(b, np.float32) for b in biases)
        self.layout = layout
        O, A = int(layout["obs_size"]), int(layout["action_size"])
        if self.obs_mean.shape != (O,) or self.obs_std.shape != (O,):
            raise ValueError(
                f"obs_mean/obs_std have shapes {self.obs_mean.shape}/{self.obs_std.shape}, expected ({O},)"
            )
        width = O
        for i, (k, b) in enumerate(zip(self.kernels, self.biases)):
            if k.ndim != 2 or k.shape[0] != width or b.shape != (k.shape[1],):
                raise ValueError(f"layer {i}: kernel {k.shape} / bias {b.shape} do not follow a width of {width}")
            width = k.shape[1]
        if not self.kernels or width != A:
            raise ValueError(f"the MLP ends at width {width}, expected the action size {A}")

    @classmethod
    def load(cls, directory) -> DeployPolicy:
        """Read `policy.npz` and `policy.json` from an `export_deploy` folder."""
        d = Path(directory)
        for name in (WEIGHTS_FILE, LAYOUT_FILE):
            if not (d / name).is_file():
                raise FileNotFoundError(
                    f"{d}: no {name}; write one with `python -m jaxschur tracker export --format deploy`"
                )
        try:
            layout = json.loads((d / LAYOUT_FILE).read_text(encoding="utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as e:
            raise ValueError(f"{d / LAYOUT_FILE}: not JSON ({e}); export the policy again") from e
        if not isinstance(layout, dict) or layout.get("format") != FORMAT:
            raise ValueError(f"{d / LAYOUT_FILE}: not a {FORMAT} file; export the policy again")
        try:
            n = int(layout["num_layers"])
            with np.load(d / WEIGHTS_FILE, allow_pickle=False) as z:
                w = {k: z[k] for k in z.files}
            args = (
                w["obs_mean"],
                w["obs_std"],
                [w[f"kernel_{i}"] for i in range(n)],
                [w[f"bias_{i}"] for i in range(n)],
            )
        except Exception as e:  # zip / npy format errors, missing arrays or keys
            raise ValueError(
                f"{d / WEIGHTS_FILE}: unreadable policy weights ({type(e).__name__}: {' '.join(str(e).split())}); "
                "export the policy again"
            ) from e
        try:
            return cls(*args, layout)
        except (ValueError, KeyError, TypeError) as e:
            raise ValueError(f"{d}: weights do not match {LAYOUT_FILE} ({e}); export the policy again") from e

    @property
    def obs_size(self) -> int:
        return int(self.layout["obs_size"])

    @property
    def action_size(self) -> int:
        return int(self.layout["action_size"])

    def act(self, obs) -> np.ndarray:
        """Deterministic action (A,) or (B, A), float32 in (-1, 1), for observations (O,) or (B, O)."""
        x = np.asarray(obs, np.float32)
        if x.ndim not in (1, 2) or x.shape[-1] != self.obs_size:
            raise ValueError(f"observation must be ({self.obs_size},) or (B, {self.obs_size}), got {x.shape}")
        h = (x - self.obs_mean) / self.obs_std
        last = len(self.kernels) - 1
        for i, (k, b) in enumerate(zip(self.kernels, self.biases)):
            h = h @ k + b
            if i < last:
                h = _swish(h)
        return np.tanh(h).astype(np.float32)

    def targets(self, action, ref_dof) -> np.ndarray:
        """Action (23,) and the reference DoF (29,) of the next control step -> position targets (29,)."""
        a = self.layout["action"]
        ref = np.asarray(ref_dof, np.float32)
        idx = np.asarray(a["indices"], np.int64)
        base = ref if a["residual"] else np.asarray(a["stand_dof"], np.float32)
        out = ref.copy()
        out[idx] = base[idx] + float(a["scale"]) * np.clip(np.asarray(action, np.float32), -1.0, 1.0)
        lo_hi = self.layout.get("actuators", {}).get("ctrl_range")
        if lo_hi is not None:
            lo_hi = np.asarray(lo_hi, np.float32)
            out = np.clip(out, lo_hi[:, 0], lo_hi[:, 1])
        return out


# ----------------------------------------------------------------------------- export (JAX side)


def observation_layout(env_cfg) -> list[dict]:
    """The pieces of `jaxschur.envs.g1.tracking.observe`'s vector in order: name, offset, size, shape, meaning."""
    from jaxschur.robot import constants as RC
    from jaxschur.robot.keypoints import KEYPOINT_NAMES

    N, D, A = len(KEYPOINT_NAMES), RC.NUM_DOF, len(RC.DRIVEN_JOINTS)
    pieces = [
        ("dof_pos", (D,), "joint positions minus the stand pose (rad), Menagerie order: qpos[7:] - stand_dof"),
        ("dof_vel", (D,), "0.05 * joint velocities (rad/s), Menagerie order: 0.05 * qvel[6:]"),
        (
            "base_ang_vel",
            (3,),
            "0.25 * pelvis angular velocity in the pelvis frame (rad/s): 0.25 * qvel[3:6] of the free joint",
        ),
        *(
            [
                (
                    "base_lin_vel",
                    (3,),
                    "pelvis linear velocity (m/s): qvel[0:3] of the free joint (world) rotated by minus "
                    "the robot's heading (yaw-only) into its heading frame; a state estimator's output on the "
                    "robot (present when tracking_config.observe_root_lin_vel)",
                )
            ]
            if env_cfg.observe_root_lin_vel
            else []
        ),
        ("gravity", (3,), "unit gravity (0, 0, -1) in the pelvis frame: R(root_quat)^T @ (0, 0, -1)"),
        ("last_action", (A,), "the previous control step's action (driven-joint order); zeros at the start"),
    ]
    for o in env_cfg.future_frames:
        p = f"ref{o}/"
        when = f"of the reference {o} control step(s) ahead (frame t+{o}, held at the clip's last frame)"
        pieces += [
            (
                p + "keypoint_diff",
                (N, 3),
                f"reference minus robot keypoint positions (m) {when}, world vectors rotated "
                "by minus the robot's heading (yaw-only) into its heading frame; keypoints in "
                f"Human3.6M order {list(KEYPOINT_NAMES)}, x y z each",
            ),
            (
                p + "root_lin_vel",
                (3,),
                f"pelvis linear velocity (m/s, world, central differences) {when}, "
                "rotated into the robot's heading frame",
            ),
            (p + "yaw_rate", (1,), f"0.25 * pelvis angular velocity about world z (rad/s) {when}"),
            (
                p + "heading",
                (2,),
                f"cos and sin of (reference heading - robot heading) {when}; heading = atan2 of "
                "the pelvis x axis's (y, x) in the world",
            ),
            (p + "root_height", (1,), f"pelvis height z (m, world) {when}"),
            (p + "gravity", (3,), f"unit gravity in the reference pelvis frame {when}"),
            (p + "dof_pos", (D,), f"joint positions minus the stand pose (rad, Menagerie order) {when}"),
        ]
    out, offset = [], 0
    for name, shape, meaning in pieces:
        size = int(np.prod(shape))
        out.append({"name": name, "offset": offset, "size": size, "shape": list(shape), "meaning": meaning})
        offset += size
    return out


def _actuators(variant: str) -> dict:
    """Per-joint PD gains and target ranges of the simulated position actuators (Menagerie order)."""
    from jaxschur.envs.g1.base import mj_model

    m = mj_model(variant)
    return {
        "type": "position (PD): torque = kp * (target - q) - kv * qdot",
        "kp": [float(x) for x in m.actuator_gainprm[:, 0]],
        "kv": [float(-x) for x in m.actuator_biasprm[:, 2]],
        "ctrl_range": [[float(a), float(b)] for a, b in m.actuator_ctrlrange],
        "sim_dt": float(m.opt.timestep),
    }


def _policy_arrays(policy) -> dict[str, np.ndarray]:
    import jax

    norm, pol, _ = jax.device_get(policy.params)
    O, A = policy.policy_obs_size, policy.action_size
    if policy.config.network.normalize_observations:  # the actor's part (a privileged critic reads more)
        mean, std = np.asarray(norm.mean, np.float32)[:O], np.asarray(norm.std, np.float32)[:O]
    else:  # make_networks used Brax's identity preprocessor
        mean, std = np.zeros(O, np.float32), np.ones(O, np.float32)
    layers = dict(pol)["params"]
    n = len(layers)
    names = [f"hidden_{i}" for i in range(n)]
    if sorted(layers) != sorted(names):
        raise ValueError(f"unexpected policy layers {sorted(layers)}; expected Brax MLP layers {names}")
    arrays = {"obs_mean": mean, "obs_std": std}
    for i, name in enumerate(names):
        k, b = np.asarray(layers[name]["kernel"], np.float32), np.asarray(layers[name]["bias"], np.float32)
        if i == n - 1:
            if k.shape[1] != 2 * A:
                raise ValueError(
                    f"last policy layer has {k.shape[1]} outputs, expected 2 * {A} (tanh-normal loc, scale)"
                )
            k, b = k[:, :A], b[:A]  # the loc half: the mode is tanh(loc)
        arrays[f"kernel_{i}"], arrays[f"bias_{i}"] = np.ascontiguousarray(k), np.ascontiguousarray(b)
    return arrays


def deploy_layout(policy) -> dict:
    """policy.json's content for a `TrackerPolicy` (sizes checked against the env's actor observation)."""
    from jaxschur.core.config import to_dict
    from jaxschur.envs.g1.tracking import actor_observation_size
    from jaxschur.robot import constants as RC

    env = policy.config.env
    obs = observation_layout(env)
    total = sum(p["size"] for p in obs)
    if total != actor_observation_size(env) or total != policy.policy_obs_size:
        raise ValueError(
            f"observation layout sums to {total}, but the env's actor observation size is "
            f"{actor_observation_size(env)} and the policy's {policy.policy_obs_size}"
        )
    if policy.action_size != len(RC.DRIVEN_JOINTS):
        raise ValueError(f"policy action size {policy.action_size} != {len(RC.DRIVEN_JOINTS)} driven joints")
    net = policy.config.network
    act = {
        "size": policy.action_size,
        "joints": list(RC.DRIVEN_JOINTS),
        "indices": [int(i) for i in RC.DRIVEN_INDICES],
        "scale": float(env.action_scale),
        "residual": bool(env.residual_action),
        "base": "reference DoF at t+1" if env.residual_action else "stand_dof",
        "held_joints": list(RC.WRIST_JOINTS),
        "held_indices": [int(i) for i in RC.WRIST_INDICES],
        "held_at": "reference DoF at t+1",
        "clip": [-1.0, 1.0],
        "stand_dof": [float(x) for x in RC.STAND_DOF],
        "joint_names": list(RC.JOINT_NAMES),
    }
    return {
        "format": FORMAT,
        "obs_size": policy.policy_obs_size,
        "action_size": policy.action_size,
        "num_layers": len(net.policy_hidden) + 1,
        "hidden": list(net.policy_hidden),
        "activation": "swish",
        "output": "tanh",
        "normalize_observations": bool(net.normalize_observations),
        "obs_std_eps": float(net.obs_std_eps),
        "formula": list(FORMULA),
        "observation": obs,
        "action": act,
        "ctrl_dt": float(env.ctrl_dt),
        "actuators": _actuators(env.variant),
        "env_steps": int(policy.env_steps),
        "tracking_config": to_dict(env),
    }


def export_deploy(policy, out_dir, *, check: bool = True) -> Path:
    """Write `policy.npz` and `policy.json` for a `TrackerPolicy` into out_dir (atomically, each).

    check: compare `DeployPolicy.act` with `TrackerPolicy.act` on random observations (raises
    ValueError beyond 1e-4), so a change in Brax's networks cannot pass unnoticed.
    """
    import io

    from jaxschur.core.io import atomic_write_bytes, atomic_write_text

    out = Path(out_dir)
    arrays = _policy_arrays(policy)
    layout = deploy_layout(policy)
    if len(arrays) != 2 + 2 * layout["num_layers"]:
        raise ValueError(f"policy has {(len(arrays) - 2) // 2} layers, its config says {layout['num_layers']}")
    if check:
        _check_against_jax(
            policy,
            DeployPolicy(
                arrays["obs_mean"],
                arrays["obs_std"],
                [arrays[f"kernel_{i}"] for i in range(layout["num_layers"])],
                [arrays[f"bias_{i}"] for i in range(layout["num_layers"])],
                layout,
            ),
        )
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    atomic_write_bytes(out / WEIGHTS_FILE, buf.getvalue())
    atomic_write_text(out / LAYOUT_FILE, json.dumps(layout, indent=1) + "\n")
    return out


def _check_against_jax(policy, deployed: DeployPolicy, n: int = 64, tol: float = 1e-4) -> None:
    import jax

    rng = np.random.default_rng(0)
    z = rng.standard_normal((n, policy.policy_obs_size)).astype(np.float32)
    obs = deployed.obs_mean + deployed.obs_std * z  # typical inputs: unit normal after normalising
    with jax.numpy_rank_promotion("allow"):  # Brax's normaliser broadcasts (B, O) against (O,)
        want = np.asarray(jax.jit(policy.act)(policy.params, obs))
    got = deployed.act(obs)
    err = float(np.abs(want - got).max())
    if not err <= tol:
        raise ValueError(
            f"exported policy differs from the JAX policy by {err:.2e} (> {tol:g}); "
            "Brax's network or distribution changed, update jaxschur/tracker/deploy.py"
        )
