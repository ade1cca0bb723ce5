"""The latent cache (sva_jax/data/latents.py): what the loader hands the step equals encoding the images."""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sva_jax import runtime
from sva_jax.data import hdf5, latents, windows
from sva_jax.data.loader import Loader, Source, images_to_float
from sva_jax.models import sva as sva_lib
from sva_jax.models import vae as vae_lib
from sva_jax.train.flops import count_flops

HW = (16, 16)
VAE = vae_lib.VAEConfig.tiny()


@pytest.fixture(scope="module")
def files(tmp_path_factory) -> list[str]:
    folder = tmp_path_factory.mktemp("latent-data")
    paths = []
    for i in range(2):
        eps = [hdf5.synthetic_episode(20 + 3 * k, HW, seed=10 * i + k) for k in range(3)]
        path = str(folder / f"task{i}_demo.hdf5")
        hdf5.write_episodes(path, eps, hdf5.DatasetAttrs(f"task {i}", f"task{i}"),
                            masks={"train": [0, 1], "valid": [2]})
        paths.append(path)
    return paths


@pytest.fixture(scope="module")
def vae_params():
    return vae_lib.init(jax.random.PRNGKey(0), VAE)


@pytest.fixture(scope="module")
def encode(vae_params):
    fn = runtime.jit_model(lambda x: jnp.concatenate(vae_lib.encode(vae_params, images_to_float(x), VAE), axis=-1))
    calls = []

    def counted(frames):
        calls.append(len(frames))
        return fn(frames)

    counted.calls = calls
    return counted


@pytest.fixture(scope="module")
def tables(files, vae_params, encode):
    key = latents.fingerprint(vae_params, VAE, HW)
    return key, latents.ensure(files, encode, key, HW, batch=16, progress=False)


def test_cache_holds_every_frame_of_every_demo_and_is_reused(files, vae_params, encode, tables):
    key, out = tables
    for path, table in zip(files, out):
        assert os.path.exists(latents.cache_path(path, key))
        with hdf5.read_dataset(path) as ds:
            assert set(table) == set(ds.demos)
            for name in ds.demos:
                n = ds.demos[name].num_samples
                assert table[name].shape == (n, VAE.latent_size, VAE.latent_size, 2 * VAE.latent_channels)
                want = np.asarray(encode(ds.frames(name, np.arange(n))))
                np.testing.assert_allclose(table[name], want, atol=1e-5)
    calls = len(encode.calls)
    again = latents.ensure(files, encode, key, HW, batch=16, progress=False)
    assert len(encode.calls) == calls  # complete files are read back, not re-encoded
    for a, b in zip(out, again):
        assert all(np.array_equal(a[k], b[k]) for k in a)


def test_cache_encodes_each_file_in_full_chunks_end_to_end(files, encode, tables):
    """A file's frames are cut into chunks of ``batch`` across its demos' boundaries (only the file's last
    chunk padded), not one padded chunk per demo."""
    key, out = tables
    calls = len(encode.calls)
    fresh = latents.ensure(files, encode, key + "-again", HW, batch=16, progress=False)
    made = encode.calls[calls:]
    frames = [sum(len(v) for v in table.values()) for table in out]
    assert made == [16] * sum(-(-n // 16) for n in frames)
    per_demo = sum(-(-len(v) // 16) for table in out for v in table.values())
    assert len(made) < per_demo  # the way it was: each demo's frames padded to a chunk of their own
    for a, b in zip(out, fresh):
        assert set(a) == set(b) and all(np.allclose(a[k], b[k], atol=1e-5) for k in a)


def test_fingerprint_follows_the_vae_weights_config_and_size(vae_params):
    key = latents.fingerprint(vae_params, VAE, HW)
    assert key == latents.fingerprint(vae_params, VAE, HW)
    bumped = jax.tree.map(lambda x: x + 1e-3, vae_params)
    assert latents.fingerprint(bumped, VAE, HW) != key
    assert latents.fingerprint(vae_params, VAE, (32, 32)) != key
    assert latents.fingerprint(vae_params, VAE.tiny(latent_channels=8), HW) != key


def test_loader_with_latents_gives_the_same_windows_as_encoding_images(files, tables, vae_params):
    _, out = tables
    spec = windows.WindowSpec(history=2, future=2, stride=2, chunk=4, image_hw=HW)
    sources = [Source(p) for p in files]
    with Loader(sources, spec, batch_size=6, seed=3, prefetch=0) as img, \
            Loader(sources, spec, batch_size=6, seed=3, prefetch=0, frame_latents=out) as lat:
        a, b = img.batch_at({"epoch": 0, "position": 5}), lat.batch_at({"epoch": 0, "position": 5})
    for k in a:
        if k not in ("history", "future"):
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    assert b["history"].shape[-1] == 2 * VAE.latent_channels and b["history"].dtype == np.float32
    scale = 0.7
    batch = {"history": a["history"], "future": a["future"], "trace": a["trace"]}
    from_images = sva_lib.encode_window_images(vae_params, VAE, scale, batch)
    cached = sva_lib.encode_window_images(vae_params, VAE, scale, {**batch, "history": b["history"],
                                                                    "future": b["future"]},
                                          cached=("history", "future"))
    for k in ("history", "future", "trace"):
        np.testing.assert_allclose(cached[k], from_images[k], atol=1e-4, err_msg=k)


def test_draw_is_the_reparameterized_posterior_sample(vae_params):
    mean = jnp.arange(6.0).reshape(1, 1, 1, 6)[..., :3]
    logvar = jnp.full_like(mean, np.log(4.0))
    moments = jnp.concatenate([mean, logvar], axis=-1)
    key = jax.random.PRNGKey(1)
    np.testing.assert_allclose(latents.draw(moments, None), mean)
    np.testing.assert_allclose(latents.draw(moments, key), vae_lib.sample(key, mean, logvar), rtol=1e-6)


def test_flop_count_of_matmuls_convolutions_and_loops():
    a, b = jnp.ones((4, 8, 16)), jnp.ones((16, 32))
    assert count_flops(lambda a, b: a @ b, a, b) == 2 * 4 * 8 * 16 * 32
    x, k = jnp.ones((2, 10, 10, 3)), jnp.ones((3, 3, 3, 5))
    conv = lambda x, k: jax.lax.conv_general_dilated(x, k, (1, 1), "SAME",  # noqa: E731
                                                     dimension_numbers=("NHWC", "HWIO", "NHWC"))
    assert count_flops(conv, x, k) == 2 * (2 * 10 * 10 * 5) * 3 * 9
    loop = lambda a, b: jax.lax.scan(lambda c, _: (c @ b[:, :16], None), a, None, length=7)[0]  # noqa: E731
    assert count_flops(loop, a, b) == 7 * 2 * 4 * 8 * 16 * 16
    # the gradient of a matmul costs two more of the same size
    assert count_flops(jax.grad(lambda a, b: jnp.sum((a @ b) ** 2), argnums=(0, 1)), a, b) == 3 * 2 * 4 * 8 * 16 * 32


def test_flops_by_module_scope_and_pass_add_up_to_the_count():
    import flax.linen as nn

    from sva_jax.train.flops import flops_by_scope, scope_of

    class Net(nn.Module):
        @nn.compact
        def __call__(self, x):
            x = nn.Dense(32, name="wide")(x)
            return nn.Dense(4, name="narrow")(jax.nn.relu(x))

    net, x = Net(), jnp.ones((8, 16))
    params = net.init(jax.random.PRNGKey(0), x)
    grad = jax.grad(lambda p, x: jnp.sum(net.apply(p, x) ** 2))
    rows = flops_by_scope(grad, params, x)
    assert rows == {"Net/wide": {"forward": 2 * 8 * 16 * 32, "backward": 2 * 8 * 16 * 32},  # no grad for x
                    "Net/narrow": {"forward": 2 * 8 * 32 * 4, "backward": 2 * 2 * 8 * 32 * 4}}
    assert list(rows) == ["Net/wide", "Net/narrow"]  # largest first
    assert sum(sum(r.values()) for r in rows.values()) == count_flops(grad, params, x)
    assert flops_by_scope(grad, params, x, depth=1) == {"Net": {"forward": 8 * 16 * 64 + 8 * 32 * 8,
                                                                "backward": 8 * 16 * 64 + 8 * 32 * 16}}
    assert scope_of("transpose(jvp(SVANet))/encoder_0/attn/qkv", 2) == ("SVANet/encoder_0", True)
    assert scope_of("jvp(SVANet)/video_head", 3) == ("SVANet/video_head", False)
    assert scope_of("", 2) == ("(top level)", False)
