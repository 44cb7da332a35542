"""Generator stage: train or fine-tune the text-to-motion transformer on a token folder and a
text-feature cache, in a workdir that resumes bit-identically (docs/generator.md)."""

from __future__ import annotations

from collections.abc import Callable
from functools import lru_cache, partial
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from bmocap_jax import rng
from bmocap_jax.configs import base as config_base
from bmocap_jax.configs.generator import GeneratorConfig, config_from_dict
from bmocap_jax.data import pipelines, text_tokens
from bmocap_jax.errors import ConfigError, DataError
from bmocap_jax.generator import steps as gsteps
from bmocap_jax.generator.inference import Generator
from bmocap_jax.infra import checkpointing, distributed, loop, sharding
from bmocap_jax.infra.logging import truncate_jsonl, write_run_metadata
from bmocap_jax.infra.state import TrainState
from bmocap_jax.interop import t2mgpt
from bmocap_jax.stages.text_features import load_text_features

CHECKPOINTS = "checkpoints"
BEST_FID = "best_fid"  # the checkpoint of the lowest validation FID (T2M-GPT's net_best_fid)
CHECKPOINT_KINDS = {"latest": CHECKPOINTS, "best_fid": BEST_FID}
LOG = "log.jsonl"

# validate(generator) -> metrics with 'fid' (stages.generate.fid_validation builds one)
Validate = Callable[[Generator], dict]


def training_batches(tokens: Path, text_features: Path, cfg: GeneratorConfig):
    """(grain dataset of batches, the token index, the text-feature meta) after every check:
    the token folder's K is the model's, every caption has a text feature."""
    index = text_tokens.read_token_index(tokens)
    if int(index["num_codes"]) != cfg.model.num_codes:
        raise ConfigError(
            f"{tokens}: tokens of a tokenizer with K = {index['num_codes']}, the generator is "
            f"configured for K = {cfg.model.num_codes} (--set model.num_codes={index['num_codes']})"
        )
    features, meta = load_text_features(text_features)
    if features.dim != cfg.model.clip_dim:
        raise ConfigError(
            f"{text_features}: {features.dim}-dim text features, the generator expects "
            f"model.clip_dim = {cfg.model.clip_dim}"
        )
    items = text_tokens.build_items(index)
    if not items:
        raise DataError(f"{tokens}: no training item (no clip with a usable caption)")
    ds = text_tokens.text_token_batches(
        items,
        features,
        batch_size=cfg.data.batch_size,
        block_size=cfg.model.block_size,
        num_codes=cfg.model.num_codes,
        seed=cfg.run.seed,
        process=distributed.process_slot(),
    )
    return ds, index, meta


@lru_cache(maxsize=4)
def _optimizer(optim_cfg):
    """One optimiser object per config: init_state's compiled program is cached on it."""
    return gsteps.make_optimizer(optim_cfg)


def fresh_state(cfg: GeneratorConfig) -> TrainState:
    """A fresh train state for cfg (params from cfg.run.seed)."""
    return gsteps.init_state(gsteps.build_model(cfg.model), _optimizer(cfg.optim), cfg.run.seed)


@lru_cache(maxsize=4)
def _jitted_step(model_cfg, optim_cfg, pkeep: float, seed: int, n_dev: int):
    """The jitted, sharded train step, cached on the frozen configs it depends on."""
    step = partial(
        gsteps.train_step,
        model=gsteps.build_model(model_cfg),
        tx=_optimizer(optim_cfg),
        seed=seed,
        pkeep=pkeep,
        schedule=gsteps.learning_rate_schedule(optim_cfg),
    )
    return sharding.jit_train_step(step, sharding.make_mesh(n_dev))


def compiled_step(cfg: GeneratorConfig, mesh):
    """The train step compiled ahead of time for cfg's batch on `mesh` (`loop.compile_ahead`:
    before the train state exists)."""
    b, m = cfg.data.batch_size, cfg.model
    batch = {"text_feature": jax.ShapeDtypeStruct((b, m.clip_dim), np.float32),
             "tokens": jax.ShapeDtypeStruct((b, m.block_size), np.int32),
             "length": jax.ShapeDtypeStruct((b,), np.int32)}
    step = _jitted_step(cfg.model, cfg.optim, cfg.data.pkeep, cfg.run.seed, mesh.size)
    return loop.compile_ahead(step, jax.eval_shape(lambda: fresh_state(cfg)), batch)


def _abstract_state(cfg: GeneratorConfig, mesh) -> TrainState:
    shapes = jax.eval_shape(lambda: fresh_state(cfg))
    return checkpointing.abstract_like(shapes, sharding.replicated(mesh))


def pretrained_params(
    source: Generator, cfg: GeneratorConfig, same_tokens: bool, where: str
) -> tuple[dict, str]:
    """The pretrained params fitted to this run's model: every tensor but the token rows must
    match exactly; the token rows follow `cfg.init.token_rows` unless the tokens are the very
    ones the pretrained model was trained on (then everything loads strictly)."""
    want = t2mgpt.flat_shapes(jax.eval_shape(lambda: fresh_state(cfg)).params)
    have = t2mgpt.flat_shapes(source.params)
    rows = {"trans_base/tok_emb/embedding", "trans_head/head/kernel"}
    wrong = sorted(k for k in set(want) | set(have) if k not in rows and want.get(k) != have.get(k))
    if wrong:
        listed = "; ".join(f"{k}: {have.get(k)} vs {want.get(k)}" for k in wrong[:6])
        raise ConfigError(
            f"{where}: the pretrained generator does not fit the configured model ({listed}); "
            "set model.embed_dim / num_layers / n_head / block_size / clip_dim to its sizes"
        )
    if same_tokens and source.config.num_codes == cfg.model.num_codes:
        return source.params, "strict (same tokenizer)"
    key = rng.stream_key(cfg.run.seed, "init")
    params = gsteps.resize_token_rows(source.params, cfg.model.num_codes, cfg.init.token_rows, key)
    return (
        params,
        f"token rows {cfg.init.token_rows}: K {source.config.num_codes} -> {cfg.model.num_codes}",
    )


def _load_pretrained(path: Path, cfg: GeneratorConfig, tokenizer_hash: str) -> tuple[dict, str]:
    if (path / CHECKPOINTS).is_dir():
        source = load_generator(path)
        same = source.meta.get("tokenizer_hash") == tokenizer_hash
    else:
        source = t2mgpt.load_transformer(path)
        same = False  # T2M-GPT's codes come from its own tokenizer
    return pretrained_params(source, cfg, same, str(path))


def load_generator(
    workdir: str | Path, step: int | None = None, checkpoint: str = "latest"
) -> Generator:
    """The generator of a training workdir: its latest checkpoint (or `step`), or with
    checkpoint='best_fid' the one of the lowest validation FID."""
    if checkpoint not in CHECKPOINT_KINDS:
        raise ConfigError(
            f"checkpoint must be one of {', '.join(CHECKPOINT_KINDS)}, got {checkpoint!r}"
        )
    command = "bmocap generator train" + (" --val-data ..." if checkpoint == "best_fid" else "")
    trained = checkpointing.open_trained(
        workdir, f"generator ({checkpoint})", command, CHECKPOINT_KINDS[checkpoint]
    )
    with trained as ckpt:
        step = ckpt.latest_step() if step is None else step
        saved = ckpt.read_config(step)
        cfg = config_from_dict(saved["generator"])
        state, _, _ = ckpt.restore(_abstract_state(cfg, sharding.make_mesh(1)), step)
    model = gsteps.build_model(cfg.model)
    meta = {
        "tokenizer_hash": saved.get("tokenizer_hash"),
        "workdir": str(workdir),
        "checkpoint": f"{checkpoint} (step {step})",
    }
    if "validation" in saved:
        meta["validation"] = saved["validation"]
    return Generator(model, state.params, gsteps.gpt_config(cfg.model), meta)


class BestFid:
    """The lowest validation FID so far and its checkpoint in WORKDIR/best_fid (kept across
    resumes: the saved record is read back on start)."""

    def __init__(self, directory: Path, config: dict):
        self.ckpt = checkpointing.Checkpointer(directory, max_to_keep=1)
        self.config = config
        self.step, self.fid = None, float("inf")
        last = self.ckpt.latest_step()
        if last is not None:
            saved = self.ckpt.read_config(last).get("validation", {})
            self.step, self.fid = last, float(saved.get("fid", float("inf")))

    def offer(self, step: int, state, metrics: dict) -> bool:
        """Save `state` when its FID is the lowest yet; True when it was."""
        fid = float(metrics["fid"])
        if not np.isfinite(fid) or fid >= self.fid:
            return False
        self.ckpt.save(step, state, {}, {**self.config, "validation": {**metrics, "step": step}})
        self.step, self.fid = step, fid
        return True

    def close(self) -> None:
        self.ckpt.close()


def _validation_hook(validate: Validate, best: BestFid, cfg: GeneratorConfig, meta: dict):
    """The loop's evaluate(step, state): validate the current params, keep the best, and
    return the record to log."""
    model, gpt_cfg = gsteps.build_model(cfg.model), gsteps.gpt_config(cfg.model)

    every = cfg.run.eval_every

    def evaluate(step: int, state) -> dict:
        if step != cfg.run.steps and not (every and step % every == 0):
            return {}  # the end of a partial run (max_steps): an uninterrupted run skips it too
        generator = Generator(model, jax.device_get(state.params), gpt_cfg, dict(meta))
        metrics = {k: float(v) for k, v in validate(generator).items()}
        if "fid" not in metrics:
            raise ConfigError("the validation must return an 'fid' (see generate.fid_validation)")
        improved = best.offer(step, state, metrics)
        record = {f"val_{k}": v for k, v in metrics.items()}
        return {**record, "best_fid": best.fid, "best_step": best.step, "improved": improved}

    return evaluate


def train(
    cfg: GeneratorConfig,
    workdir: str | Path,
    tokens: str | Path,
    text_features: str | Path,
    *,
    init_from: str | Path | None = None,
    validate: Validate | None = None,
    progress: bool = True,
    max_steps: int | None = None,
) -> dict:
    """Train (or resume, or fine-tune from `init_from`) a generator; returns run facts.

    `validate` (stages.generate.fid_validation) runs every cfg.run.eval_every steps and at the
    end; the params of the lowest FID are kept in WORKDIR/best_fid. `max_steps` stops early
    (the schedule still follows cfg.run.steps) - used to test resuming.
    """
    workdir, tokens, text_features = Path(workdir), Path(tokens), Path(text_features)
    ds, index, meta = training_batches(tokens, text_features, cfg)
    mesh = sharding.training_mesh(cfg.run.devices, cfg.data.batch_size)
    if validate is not None and jax.process_count() > 1:
        raise ConfigError(
            f"validation (--val-data) runs in one process, this run has {jax.process_count()}: "
            "train without it and compare checkpoints with `bmocap generator eval`"
        )
    workdir.mkdir(parents=True, exist_ok=True)
    tokenizer_hash = index["tokenizer_hash"]
    config_dict = {
        "generator": config_base.to_dict(cfg),
        "tokenizer_hash": tokenizer_hash,
        "text_encoder": meta.get("encoder", {}).get("fingerprint"),
    }
    iterator = pipelines.iterate(ds)
    step_fn = compiled_step(cfg, mesh)  # before the state exists (loop.compile_ahead)
    ckpt = checkpointing.Checkpointer(workdir / CHECKPOINTS, max_to_keep=2)
    start = ckpt.latest_step()
    if start is not None:
        saved = ckpt.read_config(start)
        if "generator" not in saved:
            ckpt.close()
            what = checkpointing.describe_folder(workdir) or "not a generator run"
            raise DataError(f"{workdir}: {what}, not a generator run; choose another --workdir")
        config_base.check_same_model(saved["generator"], cfg, str(workdir))
        loop.check_steps(cfg.run.steps, start, workdir)
        if saved.get("tokenizer_hash") != tokenizer_hash:
            raise DataError(
                f"{workdir}: the run was trained on tokens of another tokenizer "
                f"({saved.get('tokenizer_hash')}) than {tokens} ({tokenizer_hash})"
            )
        state, data_state, _ = ckpt.restore(_abstract_state(cfg, mesh), start)
        iterator.set_state(data_state)
        resumed_from = f"{workdir} step {start}"
    else:
        state = fresh_state(cfg)
        resumed_from = None
        if init_from is not None:
            params, how = _load_pretrained(Path(init_from), cfg, tokenizer_hash)
            state = state.replace(params=params)
            resumed_from = f"init from {init_from} ({how})"
        start = 0
    state = loop.state_ready(jax.device_put(state, sharding.replicated(mesh)))
    if distributed.is_primary():
        write_run_metadata(
            workdir,
            {
                **config_dict,
                "tokens": str(tokens),
                "text_features": str(text_features),
                "init_from": None if init_from is None else str(init_from),
            },
            cfg.run.seed,
        )
        truncate_jsonl(workdir / LOG, start)
    end = cfg.run.steps if max_steps is None else min(cfg.run.steps, max_steps)
    best = evaluate = None
    if validate is not None:
        best = BestFid(workdir / BEST_FID, config_dict)
        meta = {"tokenizer_hash": tokenizer_hash, "workdir": str(workdir)}
        evaluate = _validation_hook(validate, best, cfg, meta)
    state, last = loop.run_steps(
        step_fn,
        state,
        iterator,
        mesh,
        start=start,
        end=end,
        batch_keys=("text_feature", "tokens", "length"),
        log_path=workdir / LOG,
        log_every=cfg.run.log_every,
        checkpoint_every=cfg.run.checkpoint_every,
        save=lambda done, st, data_state: ckpt.save(done, st, data_state, config_dict),
        postfix=lambda m: {"loss": f"{m['loss']:.3f}", "acc": f"{m['accuracy']:.2f}"},
        desc="generator",
        progress=progress,
        require_finite="loss",
        evaluate=evaluate,
        evaluate_every=cfg.run.eval_every if validate is not None else 0,
    )
    ckpt.close()
    if best is not None:
        best.close()
    return {
        "workdir": str(workdir),
        "steps": end,
        "resumed_from": resumed_from,
        "last": last,
        "items": len(index.get("clips", [])),
        "tokenizer_hash": tokenizer_hash,
        "best_fid": None if best is None else {"fid": best.fid, "step": best.step},
    }


def validation_loss(
    generator: Generator,
    tokens: Path,
    text_features: Path,
    batch_size: int = 32,
    seed: int = 0,
    batches: int = 4,
) -> dict:
    """Mean loss and accuracy without corruption or dropout over `batches` seeded batches."""
    cfg = GeneratorConfig()
    cfg = config_base.apply_overrides(
        cfg,
        [
            f"model.num_codes={generator.config.num_codes}",
            f"model.block_size={generator.config.block_size}",
            f"model.clip_dim={generator.config.clip_dim}",
            f"data.batch_size={batch_size}",
            f"run.seed={seed}",
        ],
    )
    ds, _, _ = training_batches(Path(tokens), Path(text_features), cfg)
    it = pipelines.iterate(ds)
    losses, accs = [], []
    fn = jax.jit(partial(gsteps.eval_loss, model=generator.model))
    for _ in range(batches):
        b = next(it)
        loss, parts = fn(
            generator.params, {k: jnp.asarray(b[k]) for k in ("text_feature", "tokens", "length")}
        )
        losses.append(float(loss))
        accs.append(float(parts["accuracy"]))
    return {"loss": float(np.mean(losses)), "accuracy": float(np.mean(accs)), "batches": batches}
