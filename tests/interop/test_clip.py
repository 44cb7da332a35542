"""`load_clip`: parity with open_clip's own torch text tower (random weights, OpenAI's QuickGELU
architecture), OpenAI's TorchScript archive format, and the errors for bad files and captions."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from bmocap_jax.errors import DataError
from bmocap_jax.generator.text import CLIPTextConfig
from bmocap_jax.interop import clip

NEEDS = "needs the CLIP extra: pip install 'bmocap_jax[clip]' (torch + open_clip)"

CAPTIONS = [
    "a person walks forward.",
    "A man jumps!",
    "the person turns left, then waves with the right hand above the head",
    "kick",
    "someone " * 100,  # 100+ tokens: truncated to 77 with EOT kept
    "x",
]


def _torch_and_open_clip():
    torch = pytest.importorskip("torch", reason=NEEDS)
    clip._let_torchvision_import_without_ops(torch)  # PyPI's torchvision beside the CPU torch
    open_clip = pytest.importorskip("open_clip", reason=NEEDS)
    return torch, open_clip


def _perturb(torch, model, seed: int) -> None:
    """Random LayerNorm scales and biases too (open_clip initialises them to 1 and 0)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in model.named_parameters():
            if not name.startswith("visual.") and p.ndim == 1:
                p.add_(0.1 * torch.randn(p.shape, generator=g))


@pytest.fixture(scope="module")
def full(tmp_path_factory):
    """open_clip's ViT-B-32-quickgelu with random weights, its state_dict file and our loader."""
    torch, open_clip = _torch_and_open_clip()
    torch.manual_seed(0)
    model = open_clip.create_model("ViT-B-32-quickgelu", pretrained=None).eval()
    _perturb(torch, model, 0)
    path = tmp_path_factory.mktemp("clip") / "vit_b_32_quickgelu.pt"
    torch.save(model.state_dict(), path)
    return torch, open_clip, model, clip.load_clip(path, batch_size=8)


def test_parity_with_open_clip_encode_text(full):
    torch, open_clip, model, enc = full
    assert enc.config == CLIPTextConfig()  # ViT-B/32's sizes, inferred from the shapes
    ref_tokens = open_clip.get_tokenizer("ViT-B-32-quickgelu")(CAPTIONS).numpy()
    tokens = enc.tokenize(CAPTIONS)
    np.testing.assert_array_equal(tokens, ref_tokens)
    with torch.no_grad():
        want = model.encode_text(torch.as_tensor(ref_tokens), normalize=False).numpy()
    got = enc.encode(CAPTIONS)
    diff = float(np.abs(got - want).max())
    print(f"max |jax - open_clip| = {diff:.2e} (max |feature| {np.abs(want).max():.2f})")
    assert got.shape == (6, 512) and got.dtype == np.float32
    assert diff < 1e-4
    assert not np.allclose(np.linalg.norm(got, axis=1), 1.0)  # not L2-normalised
    assert enc.kind == "clip" and len(enc.fingerprint) == 64 and enc.meta["format"] == "state_dict"


def test_long_captions_are_truncated_keeping_eot(full):
    *_, enc = full
    tok = enc.tokenizer
    row = enc.tokenize([CAPTIONS[4]])[0]
    assert row[-1] == tok.eot and row[0] == tok.sot and (row > 0).all()
    assert list(row[1:-1]) == tok.bpe(CAPTIONS[4])[:75]
    assert tok.truncated(CAPTIONS) == [4]


def test_bad_captions_name_their_index(full):
    *_, enc = full
    with pytest.raises(DataError, match="caption 1: empty"):
        enc.encode(["walk", "   "])
    with pytest.raises(DataError, match="caption 2: expected a str, got int"):
        enc.encode(["walk", "run", 3])


def _tiny_clip(torch, open_clip):
    from open_clip.model import CLIP, CLIPTextCfg, CLIPVisionCfg

    torch.manual_seed(1)
    model = CLIP(
        embed_dim=32,
        vision_cfg=CLIPVisionCfg(layers=1, width=64, head_width=64, patch_size=16, image_size=32),
        text_cfg=CLIPTextCfg(context_length=77, vocab_size=49408, width=64, heads=1, layers=2),
        quick_gelu=True,
    ).eval()
    _perturb(torch, model, 1)
    return model


@pytest.mark.filterwarnings("ignore:`torch.jit:DeprecationWarning")
def test_openai_torchscript_archive(tmp_path):
    """OpenAI's ViT-B-32.pt is a TorchScript archive of fp16 weights with a few int entries."""
    torch, open_clip = _torch_and_open_clip()
    model = _tiny_clip(torch, open_clip)

    class Archive(torch.nn.Module):
        def __init__(self, m):
            super().__init__()
            for name in ("visual", "token_embedding", "transformer", "ln_final"):
                setattr(self, name, getattr(m, name))
            self.positional_embedding = m.positional_embedding
            self.text_projection = m.text_projection
            self.logit_scale = m.logit_scale
            for name, value in (
                ("input_resolution", 224),
                ("context_length", 77),
                ("vocab_size", 49408),
            ):
                self.register_buffer(name, torch.tensor(value))

        def forward(self, x):
            return x * self.logit_scale

    path = tmp_path / "ViT-B-32.pt"
    archive = Archive(model).half()
    torch.jit.save(torch.jit.trace(archive, torch.ones(2, dtype=torch.half)), str(path))
    enc = clip.load_clip(path, batch_size=8)
    assert enc.meta["format"] == "torchscript"
    assert enc.config == CLIPTextConfig(width=64, layers=2, heads=1, mlp_width=256, embed_dim=32)
    reference = model.float()  # the fp16-rounded weights, in float32
    with torch.no_grad():
        want = reference.encode_text(torch.as_tensor(enc.tokenize(CAPTIONS))).numpy()
    assert np.abs(enc.encode(CAPTIONS) - want).max() < 1e-4

    # the same weights as an open_clip training checkpoint: {'state_dict': {'module.' + name}}
    wrapped = tmp_path / "epoch_1.pt"
    torch.save(
        {"epoch": 1, "state_dict": {f"module.{k}": v for k, v in reference.state_dict().items()}},
        wrapped,
    )
    again = clip.load_clip(wrapped, batch_size=8)
    np.testing.assert_array_equal(again.encode(CAPTIONS[:2]), enc.encode(CAPTIONS[:2]))


def test_missing_file_says_what_to_get_and_where(tmp_path):
    with pytest.raises(DataError) as err:
        clip.load_clip(tmp_path / "ViT-B-32.pt")
    msg = str(err.value)
    assert "not found" in msg and "ViT-B-32.pt" in msg and "--clip PATH" in msg
    assert "ViT-B-32-quickgelu" in msg


def test_wrong_keys_and_shapes_are_listed(tmp_path):
    """A safetensors file: no torch needed, the check runs before the tokenizer is built."""
    from safetensors.numpy import save_file

    cfg = CLIPTextConfig(width=64, layers=1, heads=1, mlp_width=128, embed_dim=32)
    state = {k: np.zeros(s, np.float32) for k, s in clip.expected_shapes(cfg).items()}
    state["visual.conv1.weight"] = np.zeros((4, 3, 2, 2), np.float32)  # ignored
    state["logit_scale"] = np.zeros((), np.float32)  # ignored
    del state["ln_final.bias"]
    state["transformer.resblocks.0.attn.bogus"] = np.zeros(3, np.float32)
    state["transformer.resblocks.0.mlp.c_fc.bias"] = np.zeros(7, np.float32)
    path = tmp_path / "bad.safetensors"
    save_file(state, str(path))
    with pytest.raises(DataError) as err:
        clip.load_clip(path)
    msg = str(err.value)
    assert str(path) in msg
    assert "missing (1): ln_final.bias" in msg
    assert "unexpected (1): transformer.resblocks.0.attn.bogus" in msg
    assert "transformer.resblocks.0.mlp.c_fc.bias: (7,) != expected (128,)" in msg
    assert "visual" not in msg and "logit_scale" not in msg


def test_a_file_that_is_no_checkpoint(tmp_path):
    pytest.importorskip("torch", reason=NEEDS)
    path = tmp_path / "ViT-B-32.pt"
    path.write_bytes(b"not a checkpoint")
    with pytest.raises(DataError, match="not a readable PyTorch checkpoint"):
        clip.load_clip(path)


def test_without_open_clip_the_error_names_the_extra(tmp_path, monkeypatch):
    from safetensors.numpy import save_file

    cfg = CLIPTextConfig(width=64, layers=1, heads=1, mlp_width=128, embed_dim=32)
    state = {k: np.zeros(s, np.float32) for k, s in clip.expected_shapes(cfg).items()}
    path = tmp_path / "tiny.safetensors"
    save_file(state, str(path))
    monkeypatch.setitem(sys.modules, "open_clip", None)  # import open_clip -> ImportError
    with pytest.raises(DataError, match=r"pip install 'bmocap_jax\[clip\]'"):
        clip.load_clip(path)
