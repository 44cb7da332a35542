"""VQ-VAE architecture: T2M-GPT's parameter count and layout, receptive field, exact masking."""

import jax
import jax.numpy as jnp
import numpy as np

from bmocap_jax.configs import tokenizer as tc
from bmocap_jax.infra.state import count_params
from bmocap_jax.tokenizer import steps
from bmocap_jax.tokenizer.model import VQVAE


def test_paper_config_matches_t2mgpt_parameter_count_and_names():
    model = steps.build_model(tc.PAPER.model, tc.PAPER.quantizer)
    shapes = jax.eval_shape(
        lambda: model.init({"params": jax.random.key(0)}, jnp.zeros((1, 64, 263)))
    )
    assert count_params(shapes["params"]) == 19_436_807  # T2M-GPT's HumanVQVAE, K = 2048
    assert shapes["codebook"]["quantizer"]["codewords"].shape == (2048, 512)
    enc = shapes["params"]["encoder"]
    assert set(enc) == {"model_0", "model_2_0", "model_2_1", "model_3_0", "model_3_1", "model_4"}
    assert enc["model_2_0"]["kernel"].shape == (4, 512, 512)  # the stride-2 k4 conv
    assert enc["model_0"]["kernel"].shape == (3, 263, 512)
    assert enc["model_2_1"]["model_0"]["conv2"]["kernel"].shape == (1, 512, 512)
    dec = shapes["params"]["decoder"]
    assert set(dec) == {
        "model_0",
        "model_2_0",
        "model_2_2",
        "model_3_0",
        "model_3_2",
        "model_4",
        "model_6",
    }
    assert dec["model_6"]["kernel"].shape == (3, 512, 263)


def _influence(fn, x, axis_in):
    """Which input positions have a nonzero gradient on the output."""
    g = jax.grad(lambda v: fn(v))(x)
    return np.flatnonzero(np.abs(np.asarray(g)).sum(axis=axis_in) > 0)


def test_receptive_fields_reveal_reversed_dilations():
    """T2M-GPT measured: token t depends on frames [4t-86, 4t+89]; output frame f on tokens
    floor(f/4)-22 .. floor(f/4)+21 (both stacks run dilations 9, 3, 1)."""
    model = VQVAE(width=8, code_dim=8, num_codes=16, depth=3, dilation_growth=3)
    x = jax.random.normal(jax.random.key(0), (1, 400, 263))
    variables = model.init({"params": jax.random.key(1)}, x)
    t = 50
    enc = lambda v: model.apply(variables, v, method=lambda m, y: m.encoder(y))[0, t].sum()  # noqa: E731
    frames = _influence(enc, x, (0, 2))
    assert (frames.min(), frames.max()) == (4 * t - 86, 4 * t + 89)
    z = jax.random.normal(jax.random.key(2), (1, 100, 8))
    f = 200
    dec = lambda v: model.apply(variables, v, method=lambda m, y: m.decoder(y))[0, f].sum()  # noqa: E731
    tokens = _influence(dec, z, (0, 2))
    assert (tokens.min(), tokens.max()) == (f // 4 - 22, f // 4 + 21)


def test_masked_padded_batch_equals_clips_alone():
    model = VQVAE(width=16, code_dim=8, num_codes=32, depth=2)
    rng = np.random.default_rng(0)
    clips = [rng.normal(size=(t, 263)).astype(np.float32) for t in (40, 64, 28)]
    variables = model.init({"params": jax.random.key(0)}, jnp.zeros((1, 64, 263)))
    # initialise the codebook with a training call so that codes are meaningful
    (_, _), upd = model.apply(
        variables,
        jnp.asarray(clips[1][None]),
        train=True,
        rngs={"quantizer": jax.random.key(1)},
        mutable=["codebook"],
    )
    variables = {**variables, **upd}
    apply = jax.jit(model.apply, static_argnames=("method",))  # one program per shape, not op by op
    padded = np.zeros((3, 80, 263), np.float32)
    mask = np.zeros((3, 80), bool)
    for i, c in enumerate(clips):
        padded[i, : len(c)] = c
        mask[i, : len(c)] = True
    recon, aux = apply(variables, jnp.asarray(padded), jnp.asarray(mask))
    for i, c in enumerate(clips):
        alone, aux_alone = apply(variables, jnp.asarray(c[None]))
        np.testing.assert_allclose(recon[i, : len(c)], alone[0], atol=2e-5)
        np.testing.assert_array_equal(aux["codes"][i, : len(c) // 4], aux_alone["codes"][0])
        codes = apply(variables, jnp.asarray(c[None]), method=VQVAE.encode)
        np.testing.assert_array_equal(codes, aux_alone["codes"])
        decoded = apply(variables, codes, method=VQVAE.decode)
        np.testing.assert_allclose(decoded, alone, atol=1e-5)


def test_activation_options_are_exact_forms():
    from bmocap_jax.tokenizer.encdec import ACTIVATIONS

    x = jnp.linspace(-3, 3, 13)
    np.testing.assert_allclose(
        ACTIVATIONS["gelu"](x), 0.5 * x * (1 + jax.scipy.special.erf(x / np.sqrt(2))), atol=1e-6
    )
    np.testing.assert_allclose(ACTIVATIONS["silu"](x), x / (1 + np.exp(-x)), atol=1e-6)
