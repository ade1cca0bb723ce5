"""Model modules on tiny configs: shapes, the training-mode contract, overfitting, baselines, VAE, text.

Compiled functions are built once per configuration (``functools.cache``)
and shared by the tests; every SVA loss test reuses one compiled
value-and-gradient function per trace mode, with gradients to the batch
too, so "this input cannot influence the loss" is checked as an exact zero.
"""

import dataclasses
import functools
import types

import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from sva_jax.models import diffusion_policy as dp_lib
from sva_jax.models import sva as sva_lib
from sva_jax.models import text as text_lib
from sva_jax.models import vae as vae_lib
from sva_jax.models.sva import MODE_DYNAMICS, MODE_FULL, MODE_INVERSE, MODE_POLICY, MODE_VIDEO

BATCH = 8
TRACE_MODES = ["channel", "sequence", "none"]
# XLA's backend optimizations cost ~4x more compile time than they save on these tiny shapes.
jit = functools.partial(jax.jit, compiler_options={"xla_backend_optimization_level": 0})


def _adamw_update(opt):
    """One jitted optimizer update, shared by the overfitting tests."""

    @jit
    def update(grads, opt_state, params):
        updates, opt_state = opt.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state

    return update


# ---------------------------------------------------------------------------- SVA


def jiggle(params, scale=0.02):
    """Add small noise to every parameter: the zero-initialized head outputs would otherwise
    make every input's gradient vanish at init, and the gradient tests below could not tell
    "hidden by the mode" from "not yet connected"."""

    @jit
    def fn(params):
        flat, unravel = jax.flatten_util.ravel_pytree(params)  # one random draw, not one per leaf
        return unravel(flat + scale * jax.random.normal(jax.random.PRNGKey(42), flat.shape))

    return fn(params)


def sva_config(trace_mode: str) -> sva_lib.SVAConfig:
    if trace_mode == "none":  # UVA: language prefix, with guidance at inference
        return sva_lib.SVAConfig.tiny(trace_mode="none", use_lang=True, cfg_scale=1.5)
    return sva_lib.SVAConfig.tiny(trace_mode=trace_mode)


@functools.cache
def sva_setup(trace_mode: str):
    cfg = sva_config(trace_mode)
    model = sva_lib.SVA(cfg)
    params = jiggle(model.init(jax.random.PRNGKey(0)))
    batch = jit(cfg.fake_batch, static_argnums=1)(jax.random.PRNGKey(1), BATCH)
    floats = {k: v for k, v in batch.items() if k != "has_actions"}

    def loss_fn(params, floats, has_actions, key, mode):
        return model.loss(params, dict(floats, has_actions=has_actions), key, mode)

    return types.SimpleNamespace(
        cfg=cfg,
        model=model,
        params=params,
        floats=floats,
        grad=jit(jax.value_and_grad(loss_fn, argnums=(0, 1), has_aux=True)),
        predict_actions=jit(model.predict_actions),
        predict_video=jit(model.predict_video_and_actions),
    )


def run_loss(s, mode, has_actions=None, key=2):
    has = jnp.ones((BATCH,), bool) if has_actions is None else jnp.asarray(has_actions)
    mode = jnp.broadcast_to(jnp.asarray(mode, jnp.int32), (BATCH,))  # one shape: one compile
    (loss, metrics), (g_params, g_batch) = s.grad(s.params, s.floats, has, jax.random.PRNGKey(key), mode)
    return float(loss), {k: float(v) for k, v in metrics.items()}, g_params, g_batch


def max_abs(x):
    return float(jnp.max(jnp.abs(x)))


@pytest.mark.parametrize("trace_mode", TRACE_MODES)
def test_sva_loss_in_every_training_mode(trace_mode):
    s = sva_setup(trace_mode)
    for mode in range(len(sva_lib.MODES)):
        loss, m, g_params, g = run_loss(s, mode)
        assert np.isfinite(loss) and loss == pytest.approx(m["video_loss"] + m["action_loss"], rel=1e-6)
        assert all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree.leaves(g_params))
        video, action = mode in (MODE_VIDEO, MODE_DYNAMICS, MODE_FULL), mode in (MODE_POLICY, MODE_INVERSE, MODE_FULL)
        assert (m["video_loss"] > 0) == video and (m["action_loss"] > 0) == action, (mode, m)
        if mode == MODE_POLICY:
            assert m["masked_fraction"] == 1.0
        elif mode == MODE_INVERSE:
            assert m["masked_fraction"] == 0.0
        else:
            assert 0.7 <= m["masked_fraction"] <= 1.0
        # Inputs hidden by the mode get exactly zero gradient; inputs it uses get some.
        assert (max_abs(g["actions"]) > 0) == (mode in (MODE_DYNAMICS, MODE_POLICY, MODE_INVERSE, MODE_FULL)), mode
        assert (max_abs(g["history"]) > 0) == (mode != MODE_INVERSE), mode
        if mode == MODE_POLICY:
            assert max_abs(g["future"]) == 0.0
        assert (max_abs(g["trace"]) > 0) == (trace_mode != "none")
        if trace_mode == "none":
            assert max_abs(g["lang"]) > 0


def test_sva_mode_can_differ_per_sample():
    s = sva_setup("channel")
    per_sample = jnp.array([MODE_POLICY] * (BATCH // 2) + [MODE_VIDEO] * (BATCH // 2))
    _, m, _, g = run_loss(s, per_sample)
    assert m["video_loss"] > 0 and m["action_loss"] > 0
    assert max_abs(g["actions"][: BATCH // 2]) > 0 and max_abs(g["actions"][BATCH // 2 :]) == 0.0


def test_sva_losses_split_by_mode_add_up():
    """Each window's loss is reported under its own mode; the overall losses are the count-weighted means."""
    s = sva_setup("channel")
    modes = np.array([MODE_POLICY, MODE_POLICY, MODE_FULL, MODE_INVERSE, MODE_VIDEO, MODE_DYNAMICS, MODE_FULL, MODE_VIDEO])
    _, m, _, _ = run_loss(s, modes)
    action = {k: int(np.sum(modes == sva_lib.MODES.index(k))) for k in ("policy", "inverse", "full")}
    assert m["action_loss"] == pytest.approx(
        sum(n * m[f"action_loss/{k}"] for k, n in action.items()) / sum(action.values()), rel=1e-5)
    assert all(m[f"action_loss/{k}"] > 0 for k, n in action.items() if n)
    # Video-loss weights are masked tokens, so only modes present in the batch report a loss.
    for k in ("video", "dynamics", "full"):
        assert (m[f"video_loss/{k}"] > 0) == bool(np.any(modes == sva_lib.MODES.index(k))), k
    _, m, _, _ = run_loss(s, MODE_POLICY)
    assert m["action_loss/policy"] == pytest.approx(m["action_loss"]) and m["action_loss/full"] == 0.0


def test_sva_mode_weights_set_how_often_each_mode_is_drawn():
    model = sva_setup("channel").model
    assert model.cfg.mode_weights == (1.0, 1.0, 4.0, 1.0, 1.0)  # the default: policy mode half of the windows
    modes = np.asarray(model.sample_modes(jax.random.PRNGKey(0), 20_000))
    assert np.abs(np.bincount(modes, minlength=5) / modes.size - [0.125, 0.125, 0.5, 0.125, 0.125]).max() < 0.015
    assert np.array_equal(modes, np.asarray(model.sample_modes(jax.random.PRNGKey(0), 20_000)))
    only = sva_lib.SVA(dataclasses.replace(model.cfg, mode_weights=(0, 0, 3, 1, 0)))
    drawn = np.bincount(np.asarray(only.sample_modes(jax.random.PRNGKey(1), 20_000)), minlength=5) / 20_000
    assert drawn[[MODE_VIDEO, MODE_DYNAMICS, MODE_FULL]].sum() == 0.0 and abs(drawn[MODE_POLICY] - 0.75) < 0.015
    for bad in [(1, 1, 1, 1), (1, 1, -1, 1, 1), (0, 0, 0, 0, 0)]:
        with pytest.raises(ValueError, match="mode_weights"):
            sva_lib.SVAConfig.tiny(mode_weights=bad)


def test_sva_modes_put_every_video_mode_in_the_leading_windows_at_the_configured_rates():
    model = sva_setup("channel").model
    video = list(sva_lib.VIDEO_LOSS_MODES)
    for batch, k in [(64, 24), (16, 6), (8, 3), (5, 2)]:  # ceil(batch * 3 / 8) with the default weights
        assert model.video_windows(batch) == k
        modes = np.stack([np.asarray(model.sample_modes(jax.random.PRNGKey(i), batch)) for i in range(400)])
        assert not np.isin(modes[:, k:], video).any()  # past the leading windows: policy / inverse only
        assert np.isin(modes[:, :k - 1], video).all()
        share = np.bincount(modes.ravel(), minlength=5) / modes.size  # the boundary window keeps the rates
        assert np.abs(share - [0.125, 0.125, 0.5, 0.125, 0.125]).max() < 0.02, (batch, share)
    only = sva_lib.SVA(dataclasses.replace(model.cfg, mode_weights=(0, 0, 3, 1, 0)))
    assert only.video_windows(8) == 0 and not np.isin(np.asarray(only.sample_modes(jax.random.PRNGKey(0), 8)), video).any()
    every = sva_lib.SVA(dataclasses.replace(model.cfg, mode_weights=(1, 1, 0, 0, 2)))
    assert every.video_windows(8) == 8 and np.isin(np.asarray(every.sample_modes(jax.random.PRNGKey(0), 8)), video).all()


@functools.cache
def _video_windows_grad(k: int | None):
    s = sva_setup("channel")

    def loss_fn(params, floats, key, mode):
        return s.model.loss(params, dict(floats, has_actions=jnp.ones((BATCH,), bool)), key, mode, k)

    return jit(jax.value_and_grad(loss_fn, has_aux=True))


def test_sva_loss_on_the_leading_video_windows_equals_the_whole_batch_loss():
    s = sva_setup("channel")
    k = s.model.video_windows(BATCH)
    assert 0 < k < BATCH
    for seed in range(3):
        mode = s.model.sample_modes(jax.random.PRNGKey(10 + seed), BATCH)
        key = jax.random.PRNGKey(20 + seed)
        (full, m_full), g_full = _video_windows_grad(None)(s.params, s.floats, key, mode)
        (part, m_part), g_part = _video_windows_grad(k)(s.params, s.floats, key, mode)
        assert float(part) == pytest.approx(float(full), rel=1e-5) and float(m_full["video_loss"]) > 0
        for name in ("video_loss", "action_loss", "video_loss/full", "video_loss/video"):
            assert float(m_part[name]) == pytest.approx(float(m_full[name]), rel=1e-5, abs=1e-7), name
        diff = max(max_abs(a - b) for a, b in zip(jax.tree.leaves(g_full), jax.tree.leaves(g_part)))
        assert diff < 1e-5 * max(max_abs(a) for a in jax.tree.leaves(g_full))
    # Windows past the leading ones lose their video loss: a batch that breaks the promise scores otherwise.
    video_everywhere = jnp.full((BATCH,), MODE_VIDEO, jnp.int32)
    (full, _), _ = _video_windows_grad(None)(s.params, s.floats, key, video_everywhere)
    (part, _), _ = _video_windows_grad(k)(s.params, s.floats, key, video_everywhere)
    assert abs(float(part) - float(full)) > 1e-4 * abs(float(full))


@pytest.mark.parametrize("mode", [MODE_DYNAMICS, MODE_POLICY, MODE_INVERSE, MODE_FULL])
def test_sva_actionless_windows_get_video_loss_only(mode):
    s = sva_setup("channel")
    _, m, _, g = run_loss(s, mode, has_actions=np.zeros(BATCH, bool))
    assert m["action_loss"] == 0.0 and m["video_loss"] > 0
    assert max_abs(g["actions"]) == 0.0
    # Mixed batch: only the windows with actions may feel their actions.
    has = np.arange(BATCH) % 2 == 0
    _, m, _, g = run_loss(s, mode, has_actions=has)
    assert m["video_loss"] > 0
    assert max_abs(g["actions"][~has]) == 0.0 and max_abs(g["actions"][has]) > 0


@pytest.mark.parametrize("trace_mode", TRACE_MODES)
def test_sva_predict_shapes_and_determinism(trace_mode):
    s = sva_setup(trace_mode)
    cfg, f = s.cfg, s.floats
    trace = None if trace_mode == "none" else f["trace"]
    lang = f.get("lang")
    a1 = s.predict_actions(s.params, f["history"], trace, lang, jax.random.PRNGKey(3))
    a2 = s.predict_actions(s.params, f["history"], trace, lang, jax.random.PRNGKey(3))
    a3 = s.predict_actions(s.params, f["history"], trace, lang, jax.random.PRNGKey(4))
    assert a1.shape == (BATCH, cfg.action_chunk, cfg.action_dim)
    np.testing.assert_array_equal(np.asarray(a1), np.asarray(a2))
    assert max_abs(a1 - a3) > 0 and max_abs(a1) <= 1.0  # actions are clipped to the normalized range
    video, actions = s.predict_video(s.params, f["history"], trace, lang, jax.random.PRNGKey(5))
    assert video.shape == f["future"].shape and actions.shape == a1.shape
    assert bool(jnp.all(jnp.isfinite(video))) and max_abs(actions) <= 1.0
    assert bool(jnp.all(video != 0))  # every future token was sampled by some iteration
    video2, _ = s.predict_video(s.params, f["history"], trace, lang, jax.random.PRNGKey(5))
    np.testing.assert_array_equal(np.asarray(video), np.asarray(video2))
    # The trace steers the policy (and is ignored by UVA).
    other = -f["trace"]
    a_other = s.predict_actions(s.params, f["history"], None if trace is None else other, lang, jax.random.PRNGKey(3))
    assert (max_abs(a_other - a1) > 0) == (trace_mode != "none")


def test_sva_video_mask_schedule():
    for iters in (1, 2, 5, 16):
        cfg = sva_lib.SVAConfig.tiny(num_video_iters=iters)
        lens = sva_lib.SVA(cfg).video_mask_schedule()
        assert lens.shape == (iters + 1,) and lens[0] == cfg.n_tokens and lens[-1] == 0
        assert np.all(np.diff(lens) < 0)  # every iteration reveals at least one token


def test_sva_rejects_bad_inputs():
    s = sva_setup("channel")
    f = s.floats
    with pytest.raises(ValueError, match="'trace'"):
        s.model.predict_actions(s.params, f["history"], None, None, jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match="'history'"):
        s.model.predict_actions(s.params, f["history"][:, :1], f["trace"], None, jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match="n_history"):
        sva_lib.SVAConfig.tiny(n_history=3)
    with pytest.raises(ValueError, match="trace_mode"):
        sva_lib.SVAConfig.tiny(trace_mode="spatial")


def test_sva_overfits_eight_windows():
    """Full mode (video + action loss) on 8 fixed windows: the loss at fixed keys must at least halve."""
    s = sva_setup("channel")
    has = jnp.ones((BATCH,), bool)
    full = jnp.full((BATCH,), MODE_FULL)
    eval_keys = [jax.random.PRNGKey(100 + i) for i in range(4)]

    def eval_loss(params):
        return np.mean([float(s.grad(params, s.floats, has, k, full)[0][0]) for k in eval_keys])

    opt = optax.adamw(3e-3, weight_decay=0.0)
    update = _adamw_update(opt)
    params, opt_state = s.params, opt.init(s.params)
    before = eval_loss(params)
    key = jax.random.PRNGKey(5)
    for _ in range(200):
        key, k = jax.random.split(key)
        (_, _), (grads, _) = s.grad(params, s.floats, has, k, full)
        params, opt_state = update(grads, opt_state, params)
    after = eval_loss(params)
    assert after < 0.5 * before, (before, after)


def test_encode_window_images_gives_the_latent_contract():
    vcfg = vae_lib.VAEConfig.tiny()
    scfg = sva_lib.SVAConfig.tiny()
    assert (vcfg.latent_size, vcfg.latent_channels) == (scfg.latent_size, scfg.latent_channels)
    vparams = vae_lib.init(jax.random.PRNGKey(0), vcfg)
    images = {
        "history": vcfg.fake_batch(jax.random.PRNGKey(1), 2 * scfg.n_history).reshape(2, scfg.n_history, 16, 16, 3),
        "future": vcfg.fake_batch(jax.random.PRNGKey(2), 2 * scfg.n_future).reshape(2, scfg.n_future, 16, 16, 3),
        "trace": vcfg.fake_batch(jax.random.PRNGKey(3), 2),
        "actions": jnp.zeros((2, scfg.action_chunk, scfg.action_dim)),
    }
    lat = jit(lambda p, b: sva_lib.encode_window_images(p, vcfg, 0.5, b))(vparams, images)
    want = jax.eval_shape(lambda k: scfg.fake_batch(k, 2), jax.random.PRNGKey(0))
    for k in ("history", "future", "trace"):
        assert lat[k].shape == want[k].shape, k
    mean, _ = jit(lambda p, x: vae_lib.encode(p, x, vcfg))(vparams, images["trace"])
    np.testing.assert_allclose(np.asarray(lat["trace"]), 0.5 * np.asarray(mean), rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(lat["actions"]), np.asarray(images["actions"]))


# ----------------------------------------------------------------- Diffusion Policy

DP_VARIANTS = {"dp": dict(cond_mode="lang"), "dp_tr": dict(cond_mode="trace", trace_fusion="channels")}


@functools.cache
def dp_setup(name: str):
    cfg = dp_lib.DPConfig.tiny(**DP_VARIANTS[name])
    model = dp_lib.DiffusionPolicy(cfg)
    return types.SimpleNamespace(
        cfg=cfg,
        model=model,
        params=model.init(jax.random.PRNGKey(0)),
        batch=jit(cfg.fake_batch, static_argnums=1)(jax.random.PRNGKey(1), BATCH),
        grad=jit(jax.value_and_grad(model.loss, has_aux=True)),
        predict=jit(model.predict_actions),
    )


@pytest.mark.parametrize("name", sorted(DP_VARIANTS))
def test_dp_shapes_and_determinism(name):
    s = dp_setup(name)
    b = s.batch
    (loss, _), grads = s.grad(s.params, b, jax.random.PRNGKey(2))
    assert np.isfinite(float(loss)) and all(bool(jnp.all(jnp.isfinite(g))) for g in jax.tree.leaves(grads))
    args = (s.params, b["obs"], b.get("trace"), b.get("lang"))
    a1, a2 = s.predict(*args, jax.random.PRNGKey(3)), s.predict(*args, jax.random.PRNGKey(3))
    assert a1.shape == (BATCH, s.cfg.horizon, s.cfg.action_dim) and max_abs(a1) <= 1.0
    np.testing.assert_array_equal(np.asarray(a1), np.asarray(a2))
    assert max_abs(a1 - s.predict(*args, jax.random.PRNGKey(4))) > 0
    # The condition reaches the noise predictor: another instruction / trace changes the loss.
    other = dict(b, lang=b["lang"][::-1]) if "lang" in b else dict(b, trace=-b["trace"])
    assert float(s.grad(s.params, other, jax.random.PRNGKey(2))[0][0]) != pytest.approx(float(loss), rel=1e-6)


def test_dp_tr_overfits():
    s = dp_setup("dp_tr")
    eval_keys = [jax.random.PRNGKey(100 + i) for i in range(4)]

    def eval_loss(params):
        return np.mean([float(s.grad(params, s.batch, k)[0][0]) for k in eval_keys])

    opt = optax.adamw(3e-3, weight_decay=0.0)
    update = _adamw_update(opt)
    params, opt_state = s.params, opt.init(s.params)
    before = eval_loss(params)
    key = jax.random.PRNGKey(5)
    for _ in range(100):
        key, k = jax.random.split(key)
        (_, _), grads = s.grad(params, s.batch, k)
        params, opt_state = update(grads, opt_state, params)
    after = eval_loss(params)
    assert after < 0.5 * before, (before, after)


def test_dp_tr_second_encoder_variant():
    cfg = dp_lib.DPConfig.tiny(cond_mode="trace", trace_fusion="encoder")
    model = dp_lib.DiffusionPolicy(cfg)
    params = model.init(jax.random.PRNGKey(0))
    assert "trace_encoder" in params["params"]
    batch = cfg.fake_batch(jax.random.PRNGKey(1), 2)
    loss, _ = jit(model.loss)(params, batch, jax.random.PRNGKey(2))
    assert np.isfinite(float(loss))
    with pytest.raises(ValueError, match="'trace'"):
        model.loss(params, {k: v for k, v in batch.items() if k != "trace"}, jax.random.PRNGKey(2))


def test_dp_crop_keeps_trace_aligned():
    imgs = jnp.arange(2 * 3 * 6 * 6 * 1, dtype=jnp.float32).reshape(2, 3, 6, 6, 1)
    centre = dp_lib.crop(imgs, 4, None)
    np.testing.assert_array_equal(np.asarray(centre), np.asarray(imgs[:, :, 1:5, 1:5]))
    rand = dp_lib.crop(imgs, 4, jax.random.PRNGKey(0))
    assert rand.shape == (2, 3, 4, 4, 1)
    # Same offset for every frame of an example: frame differences are preserved.
    np.testing.assert_array_equal(np.asarray(rand[:, 1] - rand[:, 0]), np.full((2, 4, 4, 1), 36.0))


# ------------------------------------------------------------------------------ VAE


def test_vae_shapes_and_latent_scale():
    cfg = vae_lib.VAEConfig.tiny()
    assert cfg.downsample == 4 and cfg.latent_size == 4
    assert vae_lib.VAEConfig().downsample == 16 and vae_lib.VAEConfig().latent_size == 8
    params = vae_lib.init(jax.random.PRNGKey(0), cfg)
    x = cfg.fake_batch(jax.random.PRNGKey(1), 3)

    @jit
    def run(params, x, key):
        mean, logvar = vae_lib.encode(params, x, cfg)
        window = vae_lib.encode_latents(params, x[None], cfg, 2.0)
        return {
            "mean": mean,
            "logvar": logvar,
            "recon": vae_lib.decode(params, mean, cfg),
            "z": vae_lib.sample(key, mean, logvar),
            "window": window,
            "decoded": vae_lib.decode_latents(params, window, cfg, 2.0),
        }

    out = run(params, x, jax.random.PRNGKey(2))
    assert out["mean"].shape == out["logvar"].shape == (3, 4, 4, cfg.latent_channels)
    assert out["recon"].shape == x.shape
    assert out["z"].shape == out["mean"].shape and max_abs(out["z"] - out["mean"]) > 0
    assert out["window"].shape == (1, 3, 4, 4, cfg.latent_channels)
    np.testing.assert_allclose(np.asarray(out["window"][0]), 2.0 * np.asarray(out["mean"]), rtol=1e-5, atol=1e-6)
    assert out["decoded"].shape == (1,) + x.shape and max_abs(out["decoded"]) <= 1.0
    # decode_latents undoes the scale: same images as decoding the unscaled mean (then clipped).
    np.testing.assert_allclose(
        np.asarray(out["decoded"][0]), np.clip(np.asarray(out["recon"]), -1, 1), rtol=1e-5, atol=1e-5
    )
    latents = 3.0 * jax.random.normal(jax.random.PRNGKey(3), (1000,))
    assert vae_lib.measure_latent_scale(latents) == pytest.approx(1 / float(jnp.std(latents)))
    with pytest.raises(ValueError, match="norm_groups"):
        vae_lib.VAEConfig(ch=8, norm_groups=32)


def test_vae_in_bfloat16_keeps_float32_parameters_and_outputs_close_to_float32():
    cfg = vae_lib.VAEConfig.tiny()
    half = dataclasses.replace(cfg, compute_dtype="bfloat16")
    params = vae_lib.init(jax.random.PRNGKey(0), cfg)
    assert jax.tree.structure(vae_lib.init(jax.random.PRNGKey(0), half)) == jax.tree.structure(params)
    assert all(leaf.dtype == jnp.float32 for leaf in jax.tree.leaves(vae_lib.init(jax.random.PRNGKey(0), half)))
    x = cfg.fake_batch(jax.random.PRNGKey(1), 3)
    full = vae_lib.encode(params, x, cfg)
    mean, logvar = vae_lib.encode(params, x, half)
    assert mean.dtype == logvar.dtype == jnp.float32  # the moments leave in float32
    assert 0 < max_abs(mean - full[0]) <= 0.05 * max_abs(full[0]) + 1e-3  # bfloat16's rounding, not another net
    recon = vae_lib.decode(params, full[0], half)
    assert recon.dtype == jnp.float32 and max_abs(recon - vae_lib.decode(params, full[0], cfg)) < 0.05
    hlo = jax.jit(lambda p, im: vae_lib.encode(p, im, half)).lower(params, x).as_text()
    assert "bf16" in hlo and "bf16" not in jax.jit(lambda p, im: vae_lib.encode(p, im, cfg)).lower(params, x).as_text()
    (_, metrics), grads = jax.value_and_grad(vae_lib.loss, has_aux=True)(params, x, jax.random.PRNGKey(2), half)
    assert all(g.dtype == jnp.float32 for g in jax.tree.leaves(grads)) and np.isfinite(float(metrics["loss"]))
    with pytest.raises(ValueError, match="compute_dtype"):
        vae_lib.VAEConfig(compute_dtype="float16")


def test_vae_loss_decreases():
    cfg = vae_lib.VAEConfig.tiny()
    params = vae_lib.init(jax.random.PRNGKey(0), cfg)
    x = cfg.fake_batch(jax.random.PRNGKey(1), 8)
    opt = optax.adam(2e-3)
    opt_state = opt.init(params)

    @jit
    def step(params, opt_state, key):
        (_, metrics), grads = jax.value_and_grad(vae_lib.loss, has_aux=True)(params, x, key, cfg)
        updates, opt_state = opt.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, metrics

    key = jax.random.PRNGKey(2)
    params, opt_state, first = step(params, opt_state, key)
    for _ in range(80):
        key, k = jax.random.split(key)
        params, opt_state, last = step(params, opt_state, k)
    assert float(last["recon"]) < 0.5 * float(first["recon"]), (first, last)
    assert float(last["kl"]) > 0


# ----------------------------------------------------------------------------- text


def test_hashed_text_embedding_is_deterministic_and_graded():
    cfg = text_lib.TextConfig()
    a, b, c = text_lib.hashed_text_embedding(
        ["put the red bowl on the plate", "put the red bowl on the stove", "open the top drawer of the cabinet"], cfg
    )
    again = text_lib.hashed_text_embedding(["Put the RED bowl on the plate."], cfg)[0]
    np.testing.assert_array_equal(a, again)  # normalization: case and punctuation do not matter
    assert a.shape == (512,) and np.linalg.norm(a) == pytest.approx(1.0, abs=1e-6)
    assert a @ b > a @ c + 0.2  # shared words -> closer vectors
    assert np.all(text_lib.hashed_text_embedding([""], cfg) == 0)


def test_text_vector_file_round_trip(tmp_path):
    path = tmp_path / "clip.npz"
    vecs = {"open the drawer": np.arange(4, dtype=np.float32), "close the drawer": np.ones(4, np.float32)}
    text_lib.save_text_vectors(path, vecs)
    enc = text_lib.TextEncoder(text_lib.TextConfig(dim=4, vectors_path=str(path)))
    np.testing.assert_array_equal(enc(["Open the drawer", "close_the_drawer"]), np.stack(list(vecs.values())))
    with pytest.raises(KeyError, match="clip.npz"):
        enc(["turn on the stove"])
    with pytest.raises(ValueError, match="dim"):
        text_lib.TextEncoder(text_lib.TextConfig(dim=8, vectors_path=str(path)))
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="bad.npz"):
        text_lib.load_text_vectors(tmp_path / "bad.npz")


@pytest.mark.parametrize("family", ["sva", "dp"])
def test_proprio_reaches_the_actions_and_is_required(family):
    """--data.proprio: the robot's state (B, D) conditions SVA's tokens and DP's global condition; another state
    gives other actions from the same noise, and a model built with it refuses a batch without it."""
    if family == "sva":
        cfg = sva_lib.SVAConfig.tiny(proprio_dim=5)
        model = sva_lib.SVA(cfg)
        params = jiggle(model.init(jax.random.PRNGKey(0)))  # the zero-initialized heads would hide any input
        b = cfg.fake_batch(jax.random.PRNGKey(1), BATCH)
        obs = (b["history"], b["trace"], None)
    else:
        cfg = dp_lib.DPConfig.tiny(cond_mode="lang", proprio_dim=5)
        model = dp_lib.DiffusionPolicy(cfg)
        params = model.init(jax.random.PRNGKey(0))
        b = cfg.fake_batch(jax.random.PRNGKey(1), BATCH)
        obs = (b["obs"], None, b["lang"])
    assert b["proprio"].shape == (BATCH, 5)
    predict = jit(model.predict_actions)
    a = predict(params, *obs, jax.random.PRNGKey(3), b["proprio"])
    assert max_abs(a - predict(params, *obs, jax.random.PRNGKey(3), -b["proprio"])) > 1e-3
    np.testing.assert_array_equal(np.asarray(a), np.asarray(predict(params, *obs, jax.random.PRNGKey(3), b["proprio"])))
    with pytest.raises(ValueError, match="proprio"):
        model.predict_actions(params, *obs, jax.random.PRNGKey(3))
    loss_args = (jax.random.PRNGKey(2), sva_lib.MODE_POLICY) if family == "sva" else (jax.random.PRNGKey(2),)
    with pytest.raises(ValueError, match="proprio"):
        model.loss(params, {k: v for k, v in b.items() if k != "proprio"}, *loss_args)


def test_cudnn_attention_is_xlas_function_where_there_is_no_cuda_gpu():
    """``attention="cudnn"`` lowers cuDNN's kernel for a CUDA GPU only; elsewhere (this CPU: a GPU-trained
    policy evaluated on a laptop, parameters initialized on the host) the program is XLA's attention, so the
    output and the gradients are XLA's bit for bit."""
    from sva_jax.models.transformer import EncoderDecoder, TransformerConfig

    x = jax.random.normal(jax.random.PRNGKey(0), (2, 12, 32))
    outs = {}
    for impl in ("xla", "cudnn"):
        net = EncoderDecoder(TransformerConfig.tiny(attention=impl), jnp.bfloat16)
        params = net.init(jax.random.PRNGKey(1), x, False)
        loss = jax.jit(lambda p: jnp.square(net.apply(p, x, False)).sum())
        outs[impl] = (params, loss(params), jax.jit(jax.grad(lambda p: jnp.square(net.apply(p, x, False)).sum()))(params))
    for a, b in zip(jax.tree.leaves(outs["xla"]), jax.tree.leaves(outs["cudnn"])):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_cudnn_attention_is_refused_where_cudnn_cannot_take_it():
    from sva_jax import config as config_lib
    from sva_jax.models.transformer import TransformerConfig

    with pytest.raises(ValueError, match="head size .* multiple of 8 up to 128, got 12"):
        TransformerConfig(width=48, num_heads=4, attention="cudnn")
    with pytest.raises(ValueError, match="needs --bf16"):
        demo = config_lib.preset("demo")
        dataclasses.replace(demo, sva=dataclasses.replace(
            demo.sva, transformer=dataclasses.replace(demo.sva.transformer, attention="cudnn")))
