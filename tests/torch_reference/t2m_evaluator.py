"""Torch versions of the T2M text-motion evaluator networks, for parity tests only.

Written from the documented facts (module structure, state-dict names and shapes, packed
sequences), not copied: `main` is a Sequential conv / dropout / leaky / conv / dropout / leaky,
`out_net` a Linear; the BiGRU encoders have `input_emb`, `gru` (bidirectional, batch_first), a
learned `hidden` (2, 1, H) and `output_net` = Linear, LayerNorm, LeakyReLU, Linear. Sequences are
packed with `enforce_sorted=False`, so the batch order is kept.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn.utils.rnn import pack_padded_sequence


def _head(hidden: int, out: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Linear(2 * hidden, hidden),
        nn.LayerNorm(hidden),
        nn.LeakyReLU(0.2),
        nn.Linear(hidden, out),
    )


class MovementConvEncoder(nn.Module):
    def __init__(self, input_size: int, hidden_size: int, output_size: int):
        super().__init__()
        self.main = nn.Sequential(
            nn.Conv1d(input_size, hidden_size, 4, 2, 1),
            nn.Dropout(0.2),
            nn.LeakyReLU(0.2),
            nn.Conv1d(hidden_size, output_size, 4, 2, 1),
            nn.Dropout(0.2),
            nn.LeakyReLU(0.2),
        )
        self.out_net = nn.Linear(output_size, output_size)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (B, T, C)
        return self.out_net(self.main(x.transpose(1, 2)).transpose(1, 2))


class _BiGRUEncoder(nn.Module):
    def _encode(self, x: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
        hidden = self.hidden.expand(2, x.shape[0], self.hidden.shape[-1]).contiguous()
        packed = pack_padded_sequence(x, lengths.cpu(), batch_first=True, enforce_sorted=False)
        _, last = self.gru(packed, hidden)
        return self.output_net(torch.cat([last[0], last[1]], dim=-1))


class MotionEncoderBiGRUCo(_BiGRUEncoder):
    def __init__(self, input_size: int, hidden_size: int, output_size: int):
        super().__init__()
        self.input_emb = nn.Linear(input_size, hidden_size)
        self.gru = nn.GRU(hidden_size, hidden_size, batch_first=True, bidirectional=True)
        self.output_net = _head(hidden_size, output_size)
        self.hidden = nn.Parameter(torch.randn(2, 1, hidden_size))

    def forward(self, movements: torch.Tensor, m_lens: torch.Tensor) -> torch.Tensor:
        return self._encode(self.input_emb(movements), m_lens)


class TextEncoderBiGRUCo(_BiGRUEncoder):
    def __init__(self, word_size: int, pos_size: int, hidden_size: int, output_size: int):
        super().__init__()
        self.pos_emb = nn.Linear(pos_size, word_size)
        self.input_emb = nn.Linear(word_size, hidden_size)
        self.gru = nn.GRU(hidden_size, hidden_size, batch_first=True, bidirectional=True)
        self.output_net = _head(hidden_size, output_size)
        self.hidden = nn.Parameter(torch.randn(2, 1, hidden_size))

    def forward(
        self, word_embs: torch.Tensor, pos_onehot: torch.Tensor, cap_lens: torch.Tensor
    ) -> torch.Tensor:
        return self._encode(self.input_emb(word_embs + self.pos_emb(pos_onehot)), cap_lens)


def build(dim_pose=263, dim_word=300, dim_pos=15, mov_hidden=512, mov_latent=512, text_hidden=512,
          motion_hidden=1024, coemb=512):
    return (
        MovementConvEncoder(dim_pose - 4, mov_hidden, mov_latent),
        MotionEncoderBiGRUCo(mov_latent, motion_hidden, coemb),
        TextEncoderBiGRUCo(dim_word, dim_pos, text_hidden, coemb),
    )


@torch.no_grad()
def embed_motions(
    movement, motion, features_norm: torch.Tensor, lengths: torch.Tensor, unit_length: int = 4
):
    """As the evaluator wrapper: drop the 4 foot-contact dims, movement encoder, lengths // unit."""
    movements = movement(features_norm[..., :-4])
    return motion(movements, lengths // unit_length)


@torch.no_grad()
def embed_texts(text, word_embs, pos_onehot, cap_lens):
    return text(word_embs, pos_onehot, cap_lens)
