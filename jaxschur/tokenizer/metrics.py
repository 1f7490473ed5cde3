"""Reconstruction metrics of the motion tokenizer (paper Sec. V-B), on the test split.

    MPJPE   mean distance (m) between the G1 body positions (every body but the world) of the
            decoded and the original root + DoF, by our forward kinematics;
    MPKPE   mean distance (m) between decoded and original keypoint positions: read from the frame
            for the 137-d layout; for the 35-d naive layout both come from FK of root + DoF (as the
            paper does, since the naive frame holds no keypoints);
    L1      mean absolute error on the normalised representation;
    usage   share of the codebook's real code count used on the split.

Frames are denormalised, unpacked (root rpy -> quaternion per frame; unpack needs no unwrapping) and
put through a jitted, vmapped per-frame core in fixed chunks (`map_in_chunks`), so every split and
window count reuses one compiled shape. Positions stay in each window's canonical frame, which the
original and the decoded window share.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from jaxschur.robot.representation import FULL, Normalizer, unpack

EVAL_CHUNK = 1024  # frames per compiled FK call


def _layout(layout):
    from jaxschur.tokenizer.data import as_layout

    return as_layout(layout)


def frame_positions(frame, layout=FULL):
    """One denormalised frame (E,) -> body positions (nbody - 1, 3) and keypoint positions (N, 3).

    Keypoints are the frame's own for layouts that carry them, else FK of its root + DoF.
    """
    from jaxschur.robot.keypoints import keypoints_from_bodies, load_keypoints
    from jaxschur.robot.kinematics import forward_kinematics, g1_tree, qpos_from_parts

    assert frame.shape == (layout.dim,), (frame.shape, layout.dim)
    parts = unpack(frame[None], layout)  # (1, ...) each
    qpos = qpos_from_parts(parts["root_pos"][0], parts["root_quat"][0], parts["dof"][0])  # (36,)
    xpos, xquat = forward_kinematics(g1_tree(), qpos)  # (nbody, 3), (nbody, 4)
    if layout.keypoints:
        kpos = parts["kpos"][0]  # (N, 3)
    else:
        kpos, _ = keypoints_from_bodies(load_keypoints(), xpos, xquat)  # (N, 3)
    return xpos[1:], kpos


def frame_errors(orig, recon, layout=FULL):
    """Denormalised frames (E,), (E,) -> (mean body distance, mean keypoint distance), metres."""
    body, key = jax.vmap(functools.partial(frame_positions, layout=layout))(jnp.stack([orig, recon]))  # one FK trace for both
    return jnp.linalg.norm(body[1] - body[0], axis=-1).mean(), jnp.linalg.norm(key[1] - key[0], axis=-1).mean()


@functools.cache
def _errors_batch(layout):
    def errors(pair):  # (M, 2, E) -> (M, 2)
        joint, key = jax.vmap(functools.partial(frame_errors, layout=layout))(pair[:, 0], pair[:, 1])
        return jnp.stack([joint, key], axis=-1)

    return jax.jit(errors)


def per_frame_errors(orig, recon, layout=FULL, chunk: int = EVAL_CHUNK) -> tuple[np.ndarray, np.ndarray]:
    """Denormalised frames (M, E) each -> per-frame MPJPE (M,) and MPKPE (M,), metres."""
    layout = _layout(layout)
    orig, recon = np.asarray(orig, np.float32), np.asarray(recon, np.float32)
    assert orig.shape == recon.shape and orig.ndim == 2 and orig.shape[1] == layout.dim, (orig.shape, recon.shape)
    if orig.shape[0] == 0:
        return np.zeros(0, np.float32), np.zeros(0, np.float32)
    from jaxschur.robot.kinematics import map_in_chunks

    pair = np.stack([orig, recon], axis=1)  # (M, 2, E)
    err = map_in_chunks(_errors_batch(layout), pair, chunk)  # (M, 2)
    return err[:, 0], err[:, 1]


def l1(orig, recon) -> float:
    """Mean absolute error on the normalised representation (any matching shapes)."""
    orig, recon = np.asarray(orig, np.float32), np.asarray(recon, np.float32)
    assert orig.shape == recon.shape, (orig.shape, recon.shape)
    return float(np.abs(orig - recon).mean())


def evaluate_reconstruction(orig, recon, normalizer: Normalizer, layout=FULL, chunk: int = EVAL_CHUNK) -> dict[str, float]:
    """Normalised windows (N, T, E): original and decoded -> {"mpjpe", "mpkpe" (metres), "l1"}.

    Every frame counts once (windows are equal length), so these are means over all N * T frames.
    """
    layout = _layout(layout)
    orig, recon = np.asarray(orig, np.float32), np.asarray(recon, np.float32)
    N, T, E = orig.shape
    assert recon.shape == (N, T, E) and E == layout.dim, (orig.shape, recon.shape, layout.dim)
    flat_o = np.asarray(normalizer.denormalize(orig.reshape(N * T, E)), np.float32)  # (N*T, E)
    flat_r = np.asarray(normalizer.denormalize(recon.reshape(N * T, E)), np.float32)  # (N*T, E)
    joint, key = per_frame_errors(flat_o, flat_r, layout, chunk)
    return {"mpjpe": float(joint.mean()), "mpkpe": float(key.mean()), "l1": l1(orig, recon)}


def usage(indices, num_codes: int) -> float:
    """Share of the codebook used: distinct indices / `num_codes` (the real count, e.g. 240 for [8, 6, 5])."""
    idx = np.asarray(indices).reshape(-1)
    assert num_codes >= 1, num_codes
    if idx.size and (idx.min() < 0 or idx.max() >= num_codes):
        raise ValueError(f"code indices span [{idx.min()}, {idx.max()}], outside [0, {num_codes})")
    return float(np.unique(idx).size / num_codes)


def perplexity(indices, num_codes: int) -> float:
    """exp(entropy) of the code histogram on the split: `num_codes` when use is uniform."""
    counts = np.bincount(np.asarray(indices).reshape(-1), minlength=num_codes).astype(np.float64)
    p = counts[counts > 0] / max(counts.sum(), 1.0)
    return float(np.exp(-(p * np.log(p)).sum())) if p.size else 0.0
