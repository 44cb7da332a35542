"""Torch versions of T2M-GPT's VQ-VAE and text-to-motion transformer, for parity tests and
benchmarks.

Written for this project from the documented facts (module structure, state-dict names and
shapes, layer order, sampling rule), not copied from any repository:

- `HumanVQVAE` holds `.vqvae` with `.encoder.model`, `.decoder.model` (nn.Sequential, indices as in
  the released state dict) and `.quantizer` whose only state-dict entry is the `codebook` buffer
  (created on CPU). Residual stacks run reversed dilations (9, 3, 1) in encoder and decoder.
- `Text2MotionTransformer` holds `.trans_base` (tok_emb, cond_emb, the unused learned
  pos_embedding, blocks, pos_embed.embed: the fixed sinusoid as a non-trainable Parameter of shape
  (block, 1, E)) and `.trans_head` (blocks, ln_f, bias-free head); every attention keeps the causal
  `mask` buffer (1, 1, block, block).
- `greedy_sample` is T2M-GPT's batch-1 sampling loop (END stops, at most block_size - 1 tokens,
  raises when END is the first pick); `make_vq_train_step` is one training step of the published VQ
  recipe (smooth-L1 + 0.5 x ric (4:67) + 0.02 x commitment, AdamW 2e-4, betas 0.9/0.99), for timing
  against the JAX step on the same CPU.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
import torch.nn.functional as F
from torch import nn

# --------------------------------------------------------------------------------------------
# VQ-VAE


class ResConv1DBlock(nn.Module):
    """act -> conv1 (k3, dilation d, padding d) -> act -> conv2 (k1) -> + input."""

    def __init__(self, width: int, dilation: int):
        super().__init__()
        self.activation1 = nn.ReLU()
        self.conv1 = nn.Conv1d(width, width, 3, 1, dilation, dilation)
        self.activation2 = nn.ReLU()
        self.conv2 = nn.Conv1d(width, width, 1, 1, 0)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.conv2(self.activation2(self.conv1(self.activation1(x))))


class Resnet1D(nn.Module):
    def __init__(self, width: int, depth: int, growth: int = 3):
        super().__init__()
        dilations = [growth**i for i in range(depth)][::-1]  # reversed: largest dilation first
        self.model = nn.Sequential(*[ResConv1DBlock(width, d) for d in dilations])

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.model(x)


class Encoder(nn.Module):
    def __init__(self, input_dim, code_dim, down_t, stride_t, width, depth, growth):
        super().__init__()
        filter_t, pad_t = stride_t * 2, stride_t // 2
        layers = [nn.Conv1d(input_dim, width, 3, 1, 1), nn.ReLU()]
        for _ in range(down_t):
            layers.append(
                nn.Sequential(
                    nn.Conv1d(width, width, filter_t, stride_t, pad_t),
                    Resnet1D(width, depth, growth),
                )
            )
        layers.append(nn.Conv1d(width, code_dim, 3, 1, 1))
        self.model = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.model(x)


class Decoder(nn.Module):
    def __init__(self, input_dim, code_dim, down_t, stride_t, width, depth, growth):
        super().__init__()
        layers = [nn.Conv1d(code_dim, width, 3, 1, 1), nn.ReLU()]
        for _ in range(down_t):
            layers.append(
                nn.Sequential(
                    Resnet1D(width, depth, growth),
                    nn.Upsample(scale_factor=stride_t, mode="nearest"),
                    nn.Conv1d(width, width, 3, 1, 1),
                )
            )
        layers += [
            nn.Conv1d(width, width, 3, 1, 1),
            nn.ReLU(),
            nn.Conv1d(width, input_dim, 3, 1, 1),
        ]
        self.model = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.model(x)


class QuantizeEMAReset(nn.Module):
    """EMA codebook with dead-code reset; only `codebook` is in the state dict."""

    def __init__(self, num_codes: int, code_dim: int, mu: float = 0.99):
        super().__init__()
        self.num_codes, self.code_dim, self.mu = num_codes, code_dim, mu
        self.register_buffer("codebook", torch.zeros(num_codes, code_dim))
        self.init = False
        self.code_sum = None
        self.code_count = None

    def _tile(self, x: torch.Tensor) -> torch.Tensor:
        n, d = x.shape
        if n < self.num_codes:
            out = x.repeat((self.num_codes + n - 1) // n, 1)
            return out + torch.randn_like(out) * (0.01 / math.sqrt(d))
        return x

    def _init_codebook(self, x: torch.Tensor) -> None:
        out = self._tile(x)[: self.num_codes]
        self.codebook = out.detach().clone()
        self.code_sum = out.detach().clone()
        self.code_count = torch.ones(self.num_codes, device=x.device)
        self.init = True

    def quantize(self, x: torch.Tensor) -> torch.Tensor:
        """(N, D) -> (N,) nearest code (squared distance ||x||^2 - 2 x.c + ||c||^2)."""
        k = self.codebook.t()
        dist = (
            torch.sum(x**2, dim=-1, keepdim=True) - 2 * x @ k + torch.sum(k**2, dim=0, keepdim=True)
        )
        return torch.argmin(dist, dim=-1)

    def dequantize(self, idx: torch.Tensor) -> torch.Tensor:
        return F.embedding(idx, self.codebook)

    @torch.no_grad()
    def _update(self, x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        onehot = torch.zeros(self.num_codes, x.shape[0], device=x.device)
        onehot.scatter_(0, idx.view(1, -1), 1)
        code_sum = onehot @ x
        code_count = onehot.sum(dim=-1)
        code_rand = self._tile(x)[: self.num_codes]
        self.code_sum = self.mu * self.code_sum + (1.0 - self.mu) * code_sum
        self.code_count = self.mu * self.code_count + (1.0 - self.mu) * code_count
        usage = (self.code_count >= 1.0).float().view(-1, 1)
        self.codebook = (
            usage * (self.code_sum / self.code_count.view(-1, 1)) + (1 - usage) * code_rand
        )
        p = code_count / torch.sum(code_count)
        return torch.exp(-torch.sum(p * torch.log(p + 1e-7)))

    def forward(self, z: torch.Tensor):
        """z (B, C, T') -> (straight-through (B, C, T'), commitment loss, perplexity)."""
        b, c, t = z.shape
        x = z.permute(0, 2, 1).reshape(-1, c)
        if self.training and not self.init:
            self._init_codebook(x)
        idx = self.quantize(x)
        q = self.dequantize(idx)
        perplexity = self._update(x, idx) if self.training else torch.zeros(())
        commit = F.mse_loss(x, q.detach())
        out = x + (q - x).detach()
        return out.view(b, t, c).permute(0, 2, 1).contiguous(), commit, perplexity


class VQVAE251(nn.Module):
    def __init__(self, input_dim, num_codes, code_dim, down_t, stride_t, width, depth, growth):
        super().__init__()
        args = (input_dim, code_dim, down_t, stride_t, width, depth, growth)
        self.encoder = Encoder(*args)
        self.decoder = Decoder(*args)
        self.quantizer = QuantizeEMAReset(num_codes, code_dim)


class HumanVQVAE(nn.Module):
    """Public API in (B, T, D) layout, as T2M-GPT's: encode, forward, forward_decoder (batched
    here)."""

    def __init__(
        self,
        input_dim=263,
        num_codes=512,
        code_dim=512,
        down_t=2,
        stride_t=2,
        width=512,
        depth=3,
        growth=3,
    ):
        super().__init__()
        self.vqvae = VQVAE251(
            input_dim, num_codes, code_dim, down_t, stride_t, width, depth, growth
        )

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        """(B, T, D) -> (B, T // 4) int64 codes."""
        z = self.vqvae.encoder(x.permute(0, 2, 1))
        b, c, t = z.shape
        return self.vqvae.quantizer.quantize(z.permute(0, 2, 1).reshape(-1, c)).view(b, t)

    def forward_decoder(self, idx: torch.Tensor) -> torch.Tensor:
        """(B, L) codes -> (B, 4 L, D)."""
        q = self.vqvae.quantizer.dequantize(idx).permute(0, 2, 1).contiguous()
        return self.vqvae.decoder(q).permute(0, 2, 1)

    def forward(self, x: torch.Tensor):
        z = self.vqvae.encoder(x.permute(0, 2, 1))
        q, commit, perplexity = self.vqvae.quantizer(z)
        return self.vqvae.decoder(q).permute(0, 2, 1), commit, perplexity


def make_vq_train_step(model: HumanVQVAE, lr: float = 2e-4) -> Callable[[torch.Tensor], float]:
    """One step of the published recipe on a (B, T, 263) normalised batch; returns the loss."""
    opt = torch.optim.AdamW(model.parameters(), lr=lr, betas=(0.9, 0.99), weight_decay=0.0)

    def step(x: torch.Tensor) -> float:
        model.train()
        recon, commit, _ = model(x)
        loss = (F.smooth_l1_loss(recon, x) + 0.5 * F.smooth_l1_loss(recon[..., 4:67], x[..., 4:67])
                + 0.02 * commit)
        opt.zero_grad()
        loss.backward()
        opt.step()
        return float(loss.detach())

    return step


# --------------------------------------------------------------------------------------------
# Transformer


class CausalSelfAttention(nn.Module):
    def __init__(self, embed_dim: int, block_size: int, n_head: int, dropout: float):
        super().__init__()
        self.key = nn.Linear(embed_dim, embed_dim)
        self.query = nn.Linear(embed_dim, embed_dim)
        self.value = nn.Linear(embed_dim, embed_dim)
        self.attn_drop = nn.Dropout(dropout)
        self.resid_drop = nn.Dropout(dropout)
        self.proj = nn.Linear(embed_dim, embed_dim)
        self.register_buffer(
            "mask",
            torch.tril(torch.ones(block_size, block_size)).view(1, 1, block_size, block_size),
        )
        self.n_head = n_head

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, t, e = x.shape
        h = self.n_head
        split = lambda y: y.view(b, t, h, e // h).transpose(1, 2)  # noqa: E731
        k, q, v = split(self.key(x)), split(self.query(x)), split(self.value(x))
        att = (q @ k.transpose(-2, -1)) * (1.0 / math.sqrt(k.shape[-1]))
        att = att.masked_fill(self.mask[:, :, :t, :t] == 0, float("-inf"))
        att = self.attn_drop(F.softmax(att, dim=-1))
        y = (att @ v).transpose(1, 2).contiguous().view(b, t, e)
        return self.resid_drop(self.proj(y))


class Block(nn.Module):
    def __init__(self, embed_dim: int, block_size: int, n_head: int, dropout: float, fc_rate: int):
        super().__init__()
        self.ln1 = nn.LayerNorm(embed_dim)
        self.ln2 = nn.LayerNorm(embed_dim)
        self.attn = CausalSelfAttention(embed_dim, block_size, n_head, dropout)
        self.mlp = nn.Sequential(nn.Linear(embed_dim, fc_rate * embed_dim), nn.GELU(),
                                 nn.Linear(fc_rate * embed_dim, embed_dim), nn.Dropout(dropout))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.attn(self.ln1(x))
        return x + self.mlp(self.ln2(x))


class PositionEmbedding(nn.Module):
    """The fixed interleaved sinusoid as a frozen Parameter (block, 1, E)."""

    def __init__(self, block_size: int, embed_dim: int):
        super().__init__()
        pos = torch.arange(block_size, dtype=torch.float32).unsqueeze(1)
        omega = torch.exp(
            torch.arange(0, embed_dim, 2, dtype=torch.float32) * (-math.log(10000.0) / embed_dim)
        )
        table = torch.zeros(block_size, embed_dim)
        table[:, 0::2] = torch.sin(pos * omega)
        table[:, 1::2] = torch.cos(pos * omega)
        self.embed = nn.Parameter(table.unsqueeze(1), requires_grad=False)
        self.dropout = nn.Dropout(0.0)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (B, T, E)
        return self.dropout(x + self.embed[: x.shape[1], 0].unsqueeze(0))


def _init_weights(module: nn.Module) -> None:
    if isinstance(module, (nn.Linear, nn.Embedding)):
        module.weight.data.normal_(mean=0.0, std=0.02)
        if isinstance(module, nn.Linear) and module.bias is not None:
            module.bias.data.zero_()
    elif isinstance(module, nn.LayerNorm):
        module.bias.data.zero_()
        module.weight.data.fill_(1.0)


class CrossCondTransBase(nn.Module):
    def __init__(
        self, num_codes, embed_dim, clip_dim, block_size, num_layers, n_head, dropout, fc_rate
    ):
        super().__init__()
        self.tok_emb = nn.Embedding(num_codes + 2, embed_dim)
        self.cond_emb = nn.Linear(clip_dim, embed_dim)
        self.pos_embedding = nn.Embedding(block_size, embed_dim)  # in the state dict, never used
        self.drop = nn.Dropout(dropout)  # never used
        self.blocks = nn.Sequential(
            *[Block(embed_dim, block_size, n_head, dropout, fc_rate) for _ in range(num_layers)]
        )
        self.pos_embed = PositionEmbedding(block_size, embed_dim)
        self.block_size = block_size
        self.apply(_init_weights)

    def forward(self, idx: torch.Tensor | None, clip: torch.Tensor) -> torch.Tensor:
        cond = self.cond_emb(clip).unsqueeze(1)
        x = (
            cond
            if idx is None or idx.shape[1] == 0
            else torch.cat([cond, self.tok_emb(idx)], dim=1)
        )
        return self.blocks(self.pos_embed(x))


class CrossCondTransHead(nn.Module):
    def __init__(self, num_codes, embed_dim, block_size, num_layers, n_head, dropout, fc_rate):
        super().__init__()
        self.blocks = nn.Sequential(
            *[Block(embed_dim, block_size, n_head, dropout, fc_rate) for _ in range(num_layers)]
        )
        self.ln_f = nn.LayerNorm(embed_dim)
        self.head = nn.Linear(embed_dim, num_codes + 1, bias=False)
        self.apply(_init_weights)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.ln_f(self.blocks(x)))


class Text2MotionTransformer(nn.Module):
    def __init__(
        self,
        num_codes=512,
        embed_dim=1024,
        clip_dim=512,
        block_size=51,
        num_layers=9,
        n_head=16,
        dropout=0.1,
        fc_rate=4,
    ):
        super().__init__()
        self.trans_base = CrossCondTransBase(
            num_codes, embed_dim, clip_dim, block_size, num_layers, n_head, dropout, fc_rate
        )
        self.trans_head = CrossCondTransHead(
            num_codes, embed_dim, block_size, num_layers, n_head, dropout, fc_rate
        )
        self.block_size = block_size
        self.num_codes = num_codes

    def forward(self, idx: torch.Tensor | None, clip: torch.Tensor) -> torch.Tensor:
        return self.trans_head(self.trans_base(idx, clip))


@torch.no_grad()
def greedy_sample(model: Text2MotionTransformer, clip: torch.Tensor) -> list[int]:
    """T2M-GPT's loop for one (1, clip_dim) feature: argmax, stop at END, <= block_size - 1
    tokens."""
    model.eval()
    end = model.num_codes
    xs = torch.zeros((1, 0), dtype=torch.long)
    for k in range(model.block_size):
        logits = model(xs, clip)[:, -1, :]
        token = torch.topk(F.softmax(logits, dim=-1), k=1, dim=-1).indices  # (1, 1)
        if int(token) == end:
            if k == 0:
                raise ValueError("END was the first pick")
            break
        xs = torch.cat([xs, token], dim=1)
        if k == model.block_size - 1:
            return xs[0, :-1].tolist()  # the last pick is discarded
    return xs[0].tolist()
