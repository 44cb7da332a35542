"""XLA options the project's hot programs compile with, in one place.

`TRAIN_STEP_OPTIONS` turns on region analysis in XLA:CPU's copy insertion. Without it, a program
that updates donated buffers in place (a train step: Adam writes each parameter and both moments
where they were) copies every moment and many parameters first, to keep the old values alive for
readers the default analysis cannot order; with it, those copies go. Measured on a 2-core AMD EPYC
(benchmarks/bench_generator.py, bench_tokenizer.py): Adam alone over T2M-GPT's 228 M parameters
0.56 -> 0.23 s, the generator's paper-width step 3-5% faster (4.80-4.95 -> 4.66-4.70 s), the
tokenizer's 32 x 64 step 1-2%. Programs without in-place updates (encoding, sampling) gain
nothing. The values computed are the same: only buffer copies change.
An `xla_cpu_*` option is ignored by the other backends. Passed per program
(`jax.jit(..., compiler_options=...)`: `sharding.jit_train_step` and the evaluator's donated
steps), never through the process-wide XLA_FLAGS.
"""

from __future__ import annotations

TRAIN_STEP_OPTIONS = {"xla_cpu_copy_insertion_use_region_analysis": True}
