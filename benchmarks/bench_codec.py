"""Codec speed: jitted, vmapped encode/decode vs a straightforward per-clip numpy version.

    python benchmarks/bench_codec.py [--clips 64] [--frames 200] [--repeats 5]

Prints one Markdown table with clips/s and frames/s side by side and the ratios. The numpy
version is the independent reference written for the tests (tests/reference/humanml3d_numpy.py);
the official HumanML3D code measured 56.5 clips/s (process_file) and 548k frames/s
(recover_from_ric, one clip per call) on this kind of machine (2 CPU cores).
Runtime: about a minute.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks._synth_common import best_time, machine  # noqa: E402
from bmocap_jax.data import toy  # noqa: E402
from bmocap_jax.features import humanml3d as codec  # noqa: E402
from bmocap_jax.skeleton import topology as topo  # noqa: E402
from tests.reference import humanml3d_numpy as reference  # noqa: E402

OFFICIAL = {"encode": 56.5, "decode_frames": 548_000.0}



def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--clips", type=int, default=64)
    parser.add_argument("--frames", type=int, default=200)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()

    clips = [toy.make_clip(0, i).joints for i in range(args.clips)]
    n = args.frames
    padded = np.stack([np.concatenate([c, np.repeat(c[-1:], n - len(c), 0)])[:n] for c in clips])
    lengths = np.array([min(len(c), n) for c in clips], np.int32)
    frames = int(lengths.sum())

    enc = jax.jit(lambda j, lens: codec.encode_batch(j, lens))
    feats, mask = enc(padded, lengths)
    jax.block_until_ready(feats)
    t_enc = best_time(lambda: jax.block_until_ready(enc(padded, lengths)), args.repeats)
    dec = jax.jit(lambda f, m: codec.decode(f, m))
    jax.block_until_ready(dec(feats, mask))
    t_dec = best_time(lambda: jax.block_until_ready(dec(feats, mask)), args.repeats)

    target = topo.TARGET_BONE_LENGTHS.astype(np.float64)
    subset = clips[: max(8, args.clips // 8)]
    sub_frames = sum(len(c) for c in subset)
    t_np_enc = best_time(lambda: [reference.encode(c, target) for c in subset], 2)
    np_feats = [reference.encode(c, target) for c in subset]
    t_np_dec = best_time(lambda: [reference.decode(f) for f in np_feats], 2)

    rows = [
        ("encode, jax jit+vmap", args.clips / t_enc, frames / t_enc),
        ("encode, numpy per clip", len(subset) / t_np_enc, sub_frames / t_np_enc),
        ("decode, jax jit+vmap", args.clips / t_dec, frames / t_dec),
        ("decode, numpy per clip", len(subset) / t_np_dec, (sub_frames - len(subset)) / t_np_dec),
    ]
    print(
        f"machine: {machine()}; device: {jax.devices()[0].platform}, {args.clips} clips padded "
        f"to {n} frames ({frames} valid)"
    )
    print("| work | clips/s | frames/s |")
    print("|---|---:|---:|")
    for name, cps, fps in rows:
        print(f"| {name} | {cps:,.1f} | {fps:,.0f} |")
    print()
    print("| ratio | value |")
    print("|---|---:|")
    print(f"| encode: jax / numpy | {rows[0][1] / rows[1][1]:.1f}x |")
    print(
        "| encode: jax / official process_file (56.5 clips/s, a constant measured elsewhere on "
        "a 2-core machine) | "
        f"{rows[0][1] / OFFICIAL['encode']:.1f}x |"
    )
    print(f"| decode: jax / numpy | {rows[2][2] / rows[3][2]:.1f}x |")
    print(
        "| decode: jax / official recover_from_ric (548k frames/s, a constant measured "
        "elsewhere) | "
        f"{rows[2][2] / OFFICIAL['decode_frames']:.1f}x |"
    )


if __name__ == "__main__":
    main()
