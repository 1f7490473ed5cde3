"""The standalone tracker export (jaxschur/tracker/deploy.py): numpy actions equal the JAX policy's,
the layout matches the env's observation and targets, and the reference loads with JAX blocked."""

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxschur import cli
from jaxschur.core.ckpt import step_dir
from jaxschur.envs.g1 import tracking
from jaxschur.robot import constants as RC
from jaxschur.robot.keypoints import NUM_KEYPOINTS
from jaxschur.tracker import train as T
from jaxschur.tracker.deploy import LAYOUT_FILE, WEIGHTS_FILE, DeployPolicy, export_deploy
from jaxschur.tracker.policy import TrackerPolicy, init_params, load_policy, save_policy

ROOT = Path(__file__).resolve().parents[1]
ASSET = ROOT / "assets" / "tracker"


def _mu_policy(normalize: bool = False, seed: int = 0, privileged: bool = False) -> TrackerPolicy:
    cfg = T.get_config("mu")
    if normalize:  # the "mu" preset has no normaliser; give one non-trivial statistics
        cfg = dataclasses.replace(cfg, network=dataclasses.replace(cfg.network, normalize_observations=True))
    if privileged:
        cfg = dataclasses.replace(cfg, env=dataclasses.replace(cfg.env, privileged_critic=True))
    O, A = tracking.observation_size(cfg.env), RC.NUM_DOF - len(RC.WRIST_JOINTS)
    norm, pol, val = init_params(jax.random.PRNGKey(seed), O, A, cfg.network, tracking.actor_share(cfg.env))
    if normalize:
        rng = np.random.default_rng(seed)
        norm = norm.replace(
            mean=jnp.asarray(rng.normal(0, 0.5, O), jnp.float32),
            std=jnp.asarray(rng.uniform(0.05, 2.0, O), jnp.float32),
        )
    return TrackerPolicy(cfg, (norm, pol, val), O, A)


def _jax_act(policy: TrackerPolicy, obs) -> np.ndarray:
    with jax.numpy_rank_promotion("allow"):  # Brax's normaliser broadcasts (B, O) against (O,)
        return np.asarray(policy.act(policy.params, obs))


def _typical_obs(dep: DeployPolicy, n: int = 64, seed: int = 1) -> np.ndarray:
    """Observations that are unit normal after normalising (what a trained policy sees), plus a few large ones."""
    z = np.random.default_rng(seed).standard_normal((n, dep.obs_size)).astype(np.float32)
    z[:4] *= 10.0
    return dep.obs_mean + dep.obs_std * z


def test_privileged_critic_policy_exports_its_actor_part(tmp_path):
    """With a privileged critic and a non-trivial normaliser, the policy normalises the whole vector
    and reads its actor part: the export carries that part of the statistics and acts alike, the
    critic's extras change nothing, and params built without actor_size are refused."""
    policy = _mu_policy(normalize=True, privileged=True)
    n = tracking.actor_observation_size(policy.config.env)
    assert policy.actor_size == n and policy.obs_size == n + tracking.PRIVILEGED_SIZE
    export_deploy(policy, tmp_path)  # checks DeployPolicy.act against TrackerPolicy.act itself
    dep = DeployPolicy.load(tmp_path)
    assert dep.obs_size == n == json.loads((tmp_path / LAYOUT_FILE).read_text())["obs_size"]
    np.testing.assert_array_equal(dep.obs_mean, np.asarray(policy.params[0].mean)[:n])
    obs = _typical_obs(dep)
    full = np.concatenate([obs, np.random.default_rng(2).normal(0, 3, (len(obs), policy.obs_size - n))], 1)
    want = _jax_act(policy, full.astype(np.float32))
    np.testing.assert_allclose(_jax_act(policy, obs), want, atol=1e-6)
    np.testing.assert_allclose(dep.act(obs), want, atol=1e-4)
    norm, _, val = policy.params
    _, wrong, _ = init_params(jax.random.PRNGKey(0), policy.obs_size, policy.action_size, policy.config.network)
    with pytest.raises(ValueError, match="actor_size"):
        TrackerPolicy(policy.config, (norm, wrong, val), policy.obs_size, policy.action_size)


@pytest.mark.parametrize("normalize", [False, True])
def test_numpy_act_equals_jax_policy_mu(tmp_path, normalize):
    policy = _mu_policy(normalize)
    export_deploy(policy, tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == [LAYOUT_FILE, WEIGHTS_FILE]  # no temp files left
    dep = DeployPolicy.load(tmp_path)
    obs = _typical_obs(dep)
    want = _jax_act(policy, obs)
    np.testing.assert_allclose(dep.act(obs), want, atol=1e-5, rtol=0)
    np.testing.assert_allclose(dep.act(obs[3]), want[3], atol=1e-5, rtol=0)  # one observation, no batch axis
    assert np.abs(want).max() > 0.05  # a random init does act
    with pytest.raises(ValueError, match=f"\\({dep.obs_size},\\)"):
        dep.act(obs[:, :-1])


def test_numpy_act_equals_committed_policy(tmp_path):
    policy = load_policy(ASSET)
    export_deploy(policy, tmp_path)
    dep = DeployPolicy.load(tmp_path)
    assert dep.layout["normalize_observations"] and not np.allclose(dep.obs_std, 1.0)
    obs = _typical_obs(dep)
    np.testing.assert_allclose(dep.act(obs), _jax_act(policy, obs), atol=1e-5, rtol=0)


def test_layout_sizes_and_offsets(tmp_path):
    policy = load_policy(ASSET)
    export_deploy(policy, tmp_path, check=False)
    layout = json.loads((tmp_path / LAYOUT_FILE).read_text())
    pieces = layout["observation"]
    # the actor's part only: the shipped policy's critic also reads privileged inputs the robot lacks
    assert sum(p["size"] for p in pieces) == layout["obs_size"] == policy.policy_obs_size
    assert policy.obs_size - policy.policy_obs_size == tracking.PRIVILEGED_SIZE * policy.config.env.privileged_critic
    offsets = np.cumsum([0] + [p["size"] for p in pieces[:-1]])
    assert [p["offset"] for p in pieces] == offsets.tolist()
    assert all(int(np.prod(p["shape"])) == p["size"] and p["meaning"] for p in pieces)
    assert len({p["name"] for p in pieces}) == len(pieces)
    act = layout["action"]
    assert act["size"] == len(act["joints"]) == len(act["indices"]) == layout["action_size"] == policy.action_size
    assert [RC.JOINT_NAMES[i] for i in act["indices"]] == act["joints"] == list(RC.DRIVEN_JOINTS)
    assert sorted(act["indices"] + act["held_indices"]) == list(range(RC.NUM_DOF))
    assert layout["ctrl_dt"] == policy.config.env.ctrl_dt and layout["num_layers"] == 4
    assert len(layout["actuators"]["kp"]) == len(layout["actuators"]["ctrl_range"]) == RC.NUM_DOF


@pytest.mark.parametrize("root_lin_vel", [False, True])
def test_layout_matches_the_env_observation(root_lin_vel):
    """Each named piece of the layout holds what `tracking.observe` puts there."""
    from jaxschur.robot import rotations as R
    from jaxschur.tracker.deploy import observation_layout

    cfg = tracking.TrackingConfig(observe_root_lin_vel=root_lin_vel)
    layout = {p["name"]: p for p in observation_layout(cfg)}
    K = len(cfg.future_frames)
    rng = np.random.default_rng(0)
    qpos = RC.stand_qpos().astype(np.float32)
    qpos[7:] += rng.normal(0, 0.1, RC.NUM_DOF).astype(np.float32)
    qvel = rng.normal(0, 1, 35).astype(np.float32)
    kpos = rng.normal(0, 0.3, (NUM_KEYPOINTS, 3)).astype(np.float32)
    last = rng.uniform(-1, 1, 23).astype(np.float32)
    refs = {
        "qpos": np.tile(RC.stand_qpos(), (K, 1)).astype(np.float32),
        "kpos": rng.normal(0, 0.3, (K, NUM_KEYPOINTS, 3)).astype(np.float32),
        "root_lin_vel": rng.normal(0, 1, (K, 3)).astype(np.float32),
        "root_ang_vel": rng.normal(0, 1, (K, 3)).astype(np.float32),
    }
    refs["qpos"][:, 2] = [0.7, 0.75, 0.8]
    refs["qpos"][:, 7:] += rng.normal(0, 0.1, (K, RC.NUM_DOF)).astype(np.float32)
    obs = np.asarray(
        tracking.observe(
            jnp.asarray(qpos),
            jnp.asarray(qvel),
            jnp.asarray(kpos),
            jnp.asarray(last),
            {k: jnp.asarray(v) for k, v in refs.items()},
            root_lin_vel,
        )
    )
    assert obs.shape == (sum(p["size"] for p in layout.values()),) == (tracking.observation_size(cfg),)
    assert ("base_lin_vel" in layout) == root_lin_vel

    def piece(name):
        p = layout[name]
        return obs[p["offset"] : p["offset"] + p["size"]].reshape(p["shape"])

    np.testing.assert_allclose(piece("dof_pos"), qpos[7:] - RC.STAND_DOF, atol=1e-6)
    np.testing.assert_allclose(piece("dof_vel"), 0.05 * qvel[6:], atol=1e-6)
    np.testing.assert_allclose(piece("base_ang_vel"), 0.25 * qvel[3:6], atol=1e-6)
    if root_lin_vel:  # the robot faces +x: its heading frame is the world's
        np.testing.assert_allclose(piece("base_lin_vel"), qvel[:3], atol=1e-6)
        # turned by 90 degrees about z, a world velocity along +y is +x in its heading frame
        turned = qpos.copy()
        turned[3:7] = np.asarray(R.yaw_quat(jnp.float32(np.pi / 2)))
        v = qvel.copy()
        v[:3] = [0.0, 0.7, 0.2]
        o2 = np.asarray(
            tracking.observe(
                jnp.asarray(turned),
                jnp.asarray(v),
                jnp.asarray(kpos),
                jnp.asarray(last),
                {k: jnp.asarray(x) for k, x in refs.items()},
                True,
            )
        )
        p = layout["base_lin_vel"]
        np.testing.assert_allclose(o2[p["offset"] : p["offset"] + 3], [0.7, 0.0, 0.2], atol=1e-5)
    np.testing.assert_allclose(piece("gravity"), [0, 0, -1], atol=1e-6)  # stand pose: upright
    np.testing.assert_allclose(piece("last_action"), last, atol=1e-6)
    for k, o in enumerate(cfg.future_frames):
        np.testing.assert_allclose(piece(f"ref{o}/keypoint_diff"), refs["kpos"][k] - kpos, atol=1e-5)  # both face +x
        np.testing.assert_allclose(piece(f"ref{o}/root_lin_vel"), refs["root_lin_vel"][k], atol=1e-5)
        np.testing.assert_allclose(piece(f"ref{o}/yaw_rate"), 0.25 * refs["root_ang_vel"][k, 2:], atol=1e-6)
        np.testing.assert_allclose(piece(f"ref{o}/heading"), [1.0, 0.0], atol=1e-6)
        np.testing.assert_allclose(piece(f"ref{o}/root_height"), refs["qpos"][k, 2:3], atol=1e-6)
        np.testing.assert_allclose(piece(f"ref{o}/gravity"), [0, 0, -1], atol=1e-6)
        np.testing.assert_allclose(piece(f"ref{o}/dof_pos"), refs["qpos"][k, 7:] - RC.STAND_DOF, atol=1e-6)


@pytest.mark.parametrize("residual", [True, False])
def test_targets_match_the_env(tmp_path, residual):
    policy = _mu_policy()
    env = dataclasses.replace(policy.config.env, residual_action=residual)
    policy = dataclasses.replace(policy, config=dataclasses.replace(policy.config, env=env))
    export_deploy(policy, tmp_path, check=False)
    dep = DeployPolicy.load(tmp_path)
    rng = np.random.default_rng(0)
    lo_hi = np.asarray(dep.layout["actuators"]["ctrl_range"], np.float32)
    for _ in range(5):
        a = rng.uniform(-1.3, 1.3, 23).astype(np.float32)
        ref = (RC.STAND_DOF + rng.normal(0, 0.3, RC.NUM_DOF)).astype(np.float32)
        want = np.clip(np.asarray(tracking.targets(env, jnp.asarray(a), jnp.asarray(ref))), lo_hi[:, 0], lo_hi[:, 1])
        np.testing.assert_allclose(dep.targets(a, ref), want, atol=1e-6)


def test_deploy_policy_runs_without_jax(tmp_path):
    policy = _mu_policy(normalize=True)
    export_deploy(policy, tmp_path / "dep")
    dep = DeployPolicy.load(tmp_path / "dep")
    obs = _typical_obs(dep, n=8)
    np.save(tmp_path / "obs.npy", obs)
    code = f"""
import sys
for name in ("jax", "jaxlib", "flax", "brax", "mujoco", "optax"):
    sys.modules[name] = None  # any import of them now raises ImportError
import numpy as np
from jaxschur.tracker.deploy import DeployPolicy
p = DeployPolicy.load({str(tmp_path / "dep")!r})
np.save({str(tmp_path / "act.npy")!r}, p.act(np.load({str(tmp_path / "obs.npy")!r})))
print(sorted(m for m in sys.modules if m.split(".")[0] in ("jax", "jaxlib", "flax", "brax") and sys.modules[m] is not None))
"""
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"
    np.testing.assert_allclose(np.load(tmp_path / "act.npy"), dep.act(obs), atol=0)
    np.testing.assert_allclose(np.load(tmp_path / "act.npy"), _jax_act(policy, obs), atol=1e-5)


def test_cli_export_formats(tmp_path, capsys):
    policy = _mu_policy(seed=3)
    run = tmp_path / "run"
    save_policy(step_dir(str(run), 8192), policy)
    assert cli.main(["tracker", "export", "--run", str(run), "--format", "deploy", "--out", str(tmp_path / "a")]) == 0
    assert cli.main(["tracker", "export", "--policy", str(step_dir(str(run), 8192)), "--out", str(tmp_path / "b")]) == 0
    assert (
        cli.main(
            ["tracker", "export", "--policy", str(tmp_path / "b"), "--format", "deploy", "--out", str(tmp_path / "c")]
        )
        == 0
    )
    a, c = DeployPolicy.load(tmp_path / "a"), DeployPolicy.load(tmp_path / "c")
    obs = _typical_obs(a, n=8)
    np.testing.assert_array_equal(a.act(obs), c.act(obs))  # through the jaxschur format and back: the same policy
    assert load_policy(tmp_path / "b").env_steps == 0
    assert cli.main(["tracker", "export", "--policy", str(tmp_path / "b"), "--format", "deploy"]) == 2  # no --out
    assert (
        cli.main(
            [
                "tracker",
                "export",
                "--policy",
                str(tmp_path / "nothing"),
                "--format",
                "deploy",
                "--out",
                str(tmp_path / "d"),
            ]
        )
        == 1
    )
    assert "error:" in capsys.readouterr().err
