"""Reconstruction metrics of the motion tokenizer (paper Sec. V-B), on the test split.

    MPJPE   mean distance (m) between the G1 body positions (every body but the world) of the
            decoded and the original root + DoF, by our forward kinematics;
    aligned MPJPE  the same with each frame's pelvis moved to the origin in both (global drift of the
            root taken out, the pose error left);
    MPKPE   mean distance (m) between decoded and original keypoint positions: read from the frame
            for the 137-d layout; for the 35-d naive layout both come from FK of root + DoF (as the
            paper does, since the naive frame holds no keypoints);
    L1      mean absolute error on the normalised representation;
    usage   share of the codebook's real code count used on the split; `usage_ceiling` is the share a
            split of that many tokens would use if every code were equally likely (1 - (1 - 1/n)^N),
            so usage near the ceiling means the codes are spread as evenly as the split allows.

Errors are per window: each window (original and decoded alike) is denormalised and integrated from
its own first frame (`representation.unpack`: that frame's root at the xy origin facing +x), so the
decoded window's drift in position and heading counts from where the window starts. Every frame of
every window counts once. Windows go through a jitted, vmapped core in fixed chunks
(`map_in_chunks`), so every split and window count reuses one compiled shape per window length.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from jaxschur.robot.keypoints import keypoints_from_bodies, load_keypoints
from jaxschur.robot.kinematics import forward_kinematics, g1_tree, map_in_chunks, qpos_from_parts
from jaxschur.robot.representation import FULL, Normalizer, unpack
from jaxschur.tokenizer.layouts import as_layout

EVAL_CHUNK = 1024  # frames per compiled FK call


def window_positions(frames, layout=FULL):
    """One denormalised window (T, E) -> body positions (T, nbody - 1, 3) and keypoint positions
    (T, N, 3), in the window's canonical frame.

    Keypoints are the frame's own for layouts that carry them, else FK of its root + DoF.
    """

    assert frames.ndim == 2 and frames.shape[1] == layout.dim, (frames.shape, layout.dim)
    parts = unpack(frames, layout)  # (T, ...) each
    qpos = jax.vmap(qpos_from_parts)(parts["root_pos"], parts["root_quat"], parts["dof"])  # (T, 36)
    xpos, xquat = jax.vmap(functools.partial(forward_kinematics, g1_tree()))(qpos)  # (T, nbody, 3), (T, nbody, 4)
    if layout.keypoints:
        kpos = parts["kpos"]  # (T, N, 3)
    else:
        kpos, _ = jax.vmap(functools.partial(keypoints_from_bodies, load_keypoints()))(xpos, xquat)  # (T, N, 3)
    return xpos[:, 1:], kpos


def window_errors(orig, recon, layout=FULL):
    """Denormalised windows (T, E), (T, E) -> per-frame (T, 3): MPJPE, MPKPE, pelvis-aligned MPJPE (m).
    Body 0 of `window_positions` (body 1 of the model, after the world) is the pelvis."""
    body, key = jax.vmap(functools.partial(window_positions, layout=layout))(
        jnp.stack([orig, recon])
    )  # one FK trace for both
    joint = jnp.linalg.norm(body[1] - body[0], axis=-1).mean(-1)  # (T,)
    aligned = body - body[:, :, :1]  # (2, T, nbody - 1, 3) pelvis at the origin
    joint_aligned = jnp.linalg.norm(aligned[1] - aligned[0], axis=-1).mean(-1)  # (T,)
    return jnp.stack([joint, jnp.linalg.norm(key[1] - key[0], axis=-1).mean(-1), joint_aligned], axis=-1)


@functools.cache
def _errors_batch(layout):
    def errors(pair):  # (M, 2, T, E) -> (M, T, 3)
        return jax.vmap(functools.partial(window_errors, layout=layout))(pair[:, 0], pair[:, 1])

    return jax.jit(errors)


def per_frame_errors(orig, recon, layout=FULL, chunk: int = EVAL_CHUNK) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Denormalised windows (M, T, E) each (or one clip (T, E), one window) -> per-frame MPJPE,
    MPKPE and pelvis-aligned MPJPE, each (M * T,) in metres, window by window."""
    layout = as_layout(layout)
    orig, recon = np.asarray(orig, np.float32), np.asarray(recon, np.float32)
    if orig.ndim == 2:
        orig, recon = orig[None], recon[None]
    assert orig.shape == recon.shape and orig.ndim == 3 and orig.shape[2] == layout.dim, (orig.shape, recon.shape)
    M_, T = orig.shape[:2]
    if M_ * T == 0:
        z = np.zeros(0, np.float32)
        return z, z, z

    pair = np.stack([orig, recon], axis=1)  # (M, 2, T, E)
    err = map_in_chunks(_errors_batch(layout), pair, max(1, chunk // T)).reshape(M_ * T, 3)  # (M T, 3)
    return err[:, 0], err[:, 1], err[:, 2]


def l1(orig, recon) -> float:
    """Mean absolute error on the normalised representation (any matching shapes)."""
    orig, recon = np.asarray(orig, np.float32), np.asarray(recon, np.float32)
    assert orig.shape == recon.shape, (orig.shape, recon.shape)
    return float(np.abs(orig - recon).mean())


def evaluate_reconstruction(
    orig, recon, normalizer: Normalizer, layout=FULL, chunk: int = EVAL_CHUNK
) -> dict[str, float]:
    """Normalised windows (N, T, E): original and decoded -> {"mpjpe", "mpkpe", "mpjpe_aligned"
    (metres), "l1"}. Every frame counts once (windows are equal length): means over all N * T frames.
    """
    layout = as_layout(layout)
    orig, recon = np.asarray(orig, np.float32), np.asarray(recon, np.float32)
    N, T, E = orig.shape
    assert recon.shape == (N, T, E) and E == layout.dim, (orig.shape, recon.shape, layout.dim)
    raw_o = np.asarray(normalizer.denormalize(orig), np.float32)  # (N, T, E)
    raw_r = np.asarray(normalizer.denormalize(recon), np.float32)
    joint, key, aligned = per_frame_errors(raw_o, raw_r, layout, chunk)
    return {
        "mpjpe": float(joint.mean()),
        "mpkpe": float(key.mean()),
        "mpjpe_aligned": float(aligned.mean()),
        "l1": l1(orig, recon),
    }


def usage(indices, num_codes: int) -> float:
    """Share of the codebook used: distinct indices / `num_codes` (the real count, e.g. 240 for [8, 6, 5])."""
    idx = np.asarray(indices).reshape(-1)
    assert num_codes >= 1, num_codes
    if idx.size and (idx.min() < 0 or idx.max() >= num_codes):
        raise ValueError(f"code indices span [{idx.min()}, {idx.max()}], outside [0, {num_codes})")
    return float(np.unique(idx).size / num_codes)


def usage_ceiling(tokens: int, num_codes: int) -> float:
    """Expected `usage` of `tokens` indices drawn uniformly from `num_codes` codes: 1 - (1 - 1/n)^N.

    A split of N tokens cannot use more than N codes, and even perfectly uniform use leaves codes out:
    100K tokens over 64000 codes use 79% of them on average."""
    assert num_codes >= 1 and tokens >= 0, (tokens, num_codes)
    return float(-np.expm1(tokens * np.log1p(-1.0 / num_codes))) if num_codes > 1 else float(tokens > 0)


def dead_codes(indices, num_codes: int) -> int:
    """Codes of the codebook that `indices` never use."""
    return int(num_codes - np.unique(np.asarray(indices).reshape(-1)).size)


def perplexity(indices, num_codes: int) -> float:
    """exp(entropy) of the code histogram on the split: `num_codes` when use is uniform."""
    counts = np.bincount(np.asarray(indices).reshape(-1), minlength=num_codes).astype(np.float64)
    p = counts[counts > 0] / max(counts.sum(), 1.0)
    return float(np.exp(-(p * np.log(p)).sum())) if p.size else 0.0
