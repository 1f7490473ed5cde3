"""Generator training: the loss covers motion targets only, batches are step-indexed, a "mu" model
memorises text -> tokens pairs, resume is exact, and the 2-device step (replicated and FSDP) equals
the single-device step."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxschur.core.loop import root_keys
from jaxschur.core.optim import OptimConfig
from jaxschur.core.parallel import shard_batch
from jaxschur.generate import sample as S
from jaxschur.generate import train as TR
from jaxschur.generate import transformer as G

MU = dataclasses.replace(G.PRESETS["mu"], codebook_size=32, d_text=16, compute_dtype="float32")


def _token_set(n=4, s=6, t_max=8, seed=0):
    """n pairs: random fixed "text-encoder" states (stand-ins) -> random token sequences of length 4..t_max."""
    rng = np.random.default_rng(seed)
    states = rng.normal(size=(n, s, MU.d_text)).astype(np.float16)
    n_text = rng.integers(2, s + 1, size=n)
    mask = np.arange(s)[None, :] < n_text[:, None]
    seqs = [rng.integers(0, MU.codebook_size, size=rng.integers(4, t_max + 1)) for _ in range(n)]
    return TR.TokenSet.from_sequences(states, mask, seqs, MU.pad_id, max_len=t_max)


# One optimiser and dropout setting for every test, so the jitted step compiles once per mesh.
OPTIM = OptimConfig(lr=1e-2, warmup_steps=10, total_steps=150, weight_decay=0.0)


def _cfg(steps, **kw):
    return TR.TrainConfig(
        **(
            dict(steps=steps, batch=4, seed=0, cfg_dropout=0.1, log_every=0, eval_every=0, ckpt_every=0)
            | dict(optim=OPTIM, model=MU)
            | kw
        )
    )


def _flat(tree):
    return [np.asarray(x, np.float64) for x in jax.tree_util.tree_leaves(jax.device_get(tree))]


@pytest.fixture(scope="module")
def ts():
    return _token_set()


_loss = jax.jit(TR.generator_loss, static_argnums=(1, 4))


def test_loss_counts_motion_targets_only(ts):
    params = jax.jit(G.init_generator, static_argnums=1)(jax.random.key(1), MU)
    batch = {k: jnp.asarray(v) for k, v in ts.take(np.arange(4)).items()}
    loss, aux = _loss(params, MU, batch)
    lengths = np.asarray(ts.lengths)
    assert float(aux["n_tokens"]) == float(np.sum(lengths + 1))  # tokens + END, no text, no PAD
    # by hand from the teacher-forced logits
    logits = np.asarray(
        jax.jit(G.apply, static_argnums=1)(
            params, MU, batch["text_states"], batch["text_mask"], batch["tokens"], batch["lengths"]
        )
    )
    logp = logits - jax.scipy.special.logsumexp(logits, axis=-1, keepdims=True)
    nll = []
    for r in range(4):
        target = list(np.asarray(ts.tokens[r, : lengths[r]])) + [MU.end_id]
        nll += [-logp[r, j, target[j]] for j in range(lengths[r] + 1)]
    np.testing.assert_allclose(float(loss), np.mean(nll), rtol=1e-5)
    # whatever sits in PAD slots and masked text slots does not matter
    tokens = np.array(ts.tokens)
    states = np.array(ts.text_states)
    for r in range(4):
        tokens[r, lengths[r] :] = (r + 3) % MU.codebook_size
        states[r, ~ts.text_mask[r]] = 100.0
    noisy = dict(batch, tokens=jnp.asarray(tokens), text_states=jnp.asarray(states))
    np.testing.assert_allclose(float(_loss(params, MU, noisy)[0]), float(loss), rtol=1e-6)
    # dropout drops whole rows' text
    _, aux = _loss(params, MU, batch, jax.random.key(0), 1.0)
    assert float(aux["dropped"]) == 1.0


def test_token_set_batches_are_step_indexed(tmp_path):
    ts = _token_set(n=10)
    a, b = ts.indices_at(7, 4, 0), ts.indices_at(7, 4, 0)
    np.testing.assert_array_equal(a, b)
    epoch = np.concatenate([ts.indices_at(s, 5, 0) for s in range(2)])  # steps 0-1 = epoch 0
    assert sorted(epoch.tolist()) == list(range(10))
    ts.save(str(tmp_path / "set.npz"))
    back = TR.TokenSet.load(str(tmp_path / "set.npz"))
    for k, v in ts.batch_at(3, 4, 1).items():
        np.testing.assert_array_equal(back.batch_at(3, 4, 1)[k], v)


def test_mu_model_memorises_four_pairs(ts, tmp_path):
    state = TR.train(_cfg(60), ts, str(tmp_path / "run"), resume=False)  # 10% of rows lose their text
    sc = S.SampleConfig(max_len=ts.tokens.shape[1] + 2, temperature=0.0)
    toks, lens = S.generate_tokens(
        state["params"], MU, ts.text_states.astype(np.float32), ts.text_mask, key=0, sample_cfg=sc
    )
    np.testing.assert_array_equal(lens, ts.lengths)
    for r in range(len(ts)):
        np.testing.assert_array_equal(toks[r, : lens[r]], ts.tokens[r, : ts.lengths[r]])


def test_resume_is_exact(ts, tmp_path):
    full = TR.train(_cfg(6), ts, str(tmp_path / "full"), resume=False)
    part = str(tmp_path / "part")
    TR.train(_cfg(3), ts, part)
    assert TR.latest_checkpoint(part).endswith("step_00000003")
    resumed = TR.train(_cfg(6), ts, part)
    assert TR.latest_checkpoint(part).endswith("step_00000006")
    for a, b in zip(_flat(full), _flat(resumed), strict=True):
        np.testing.assert_allclose(a, b, atol=1e-6)
    params, cfg = TR.load_generator(TR.latest_checkpoint(part))
    assert cfg == MU
    for a, b in zip(_flat(params), _flat(resumed["params"]), strict=True):
        np.testing.assert_array_equal(a, b)


def test_early_stop_on_val_loss_and_resume_stays_stopped(ts, tmp_path):
    from jaxschur.core.run import log_writer, logged_metric

    run = str(tmp_path / "run")
    (tmp_path / "run").mkdir()
    cfg = _cfg(60, eval_every=5, ckpt_every=5, patience=2)
    val = _token_set(seed=1)  # other pairs: memorising the train pairs soon raises their loss
    TR.train(cfg, ts, run, val, log_fn=log_writer(run))
    losses = logged_metric(run, "eval_loss")
    stop = TR.latest_checkpoint(run)
    last = max(losses)
    assert last < 60, "the val loss never turned up: nothing to stop"
    best = min(losses, key=losses.get)
    assert stop.endswith(f"step_{last:08d}") and last == best + 2 * 5  # two evals without a new low
    assert logged_metric(run, "early_stop_best_step") == {last: float(best)}
    TR.train(cfg, ts, run, val, log_fn=log_writer(run))  # resumed: no further step
    assert TR.latest_checkpoint(run) == stop and logged_metric(run, "eval_loss") == losses


@pytest.mark.parametrize("fsdp", [False, True])
def test_two_device_step_matches_single_device(ts, fsdp):
    assert len(jax.devices()) >= 2
    ref_cfg, cfg = _cfg(1), _cfg(1, fsdp=fsdp)
    batch = ts.batch_at(0, 4, 0)
    key = jax.random.fold_in(root_keys(0)[1], 0)
    out = []
    for c, devs in ((ref_cfg, jax.devices()[:1]), (cfg, jax.devices()[:2])):
        mesh = TR.make_mesh(devs)
        state = TR.place_state(TR.init_state(c), mesh, c.fsdp)
        if c.fsdp:  # the stacked layers really are split over the devices
            spec = state["params"]["layers"]["wqkv"].sharding.spec
            assert spec[0] is None and "data" in spec, spec
            assert state["opt"]["mu"]["layers"]["w_in"].sharding.spec == state["params"]["layers"]["w_in"].sharding.spec
        step = TR.jit_train_step(c, mesh)
        for _ in range(2):  # two steps: the second starts from the (sharded) output state
            state, metrics = step(state, jax.tree.map(lambda x: shard_batch(x, mesh), batch), key)
        if c.fsdp:
            assert state["params"]["layers"]["wqkv"].sharding.spec == spec
        out.append((_flat(state["params"]), float(metrics["loss"])))
    (p1, l1), (p2, l2) = out
    assert abs(l1 - l2) < 1e-5
    for a, b in zip(p1, p2, strict=True):
        np.testing.assert_allclose(a, b, atol=2e-5)


def test_token_noise_corrupts_inputs_not_targets(ts):
    params = jax.jit(G.init_generator, static_argnums=1)(jax.random.key(1), MU)
    batch = {k: jnp.asarray(v) for k, v in ts.take(np.arange(4)).items()}
    loss = jax.jit(TR.generator_loss, static_argnums=(1, 4), static_argnames="token_noise")
    key = jax.random.key(5)
    clean, aux = loss(params, MU, batch, key, 0.0)
    same, _ = loss(params, MU, batch, key, 0.0, token_noise=0.0)
    assert float(same) == float(clean)  # off: the same loss as before the option existed
    noisy, aux_n = loss(params, MU, batch, key, 0.0, token_noise=0.5)
    assert float(aux_n["n_tokens"]) == float(aux["n_tokens"]) and float(noisy) != float(clean)
    # the loss is the clean targets' NLL under the logits of the corrupted inputs, drawn as documented
    tokens, lengths = batch["tokens"], batch["lengths"]
    k_pick, k_code = jax.random.split(jax.random.fold_in(key, 1))
    valid = jnp.arange(tokens.shape[1])[None, :] < lengths[:, None]
    pick = jax.random.bernoulli(k_pick, 0.5, tokens.shape) & valid
    assert 0 < int(pick.sum()) < int(valid.sum())
    inputs = jnp.where(pick, jax.random.randint(k_code, tokens.shape, 0, MU.codebook_size), tokens)
    logits = G.apply(params, MU, batch["text_states"], batch["text_mask"], inputs, lengths)
    targets, weights = TR.targets_and_weights(MU, jnp.where(valid, tokens, MU.pad_id), lengths)
    nll = jax.nn.logsumexp(logits, -1) - jnp.take_along_axis(logits, targets[..., None], -1)[..., 0]
    np.testing.assert_allclose(float(noisy), float(jnp.sum(nll * weights) / jnp.sum(weights)), rtol=1e-5)
