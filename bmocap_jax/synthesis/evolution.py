"""Pose evolution on HumanML3D poses: EvoSkeleton-style selection, crossover, mutation, grounding
and prior filtering over G generations, per largefiles group; one jitted call per generation,
bit-identical for a seed whatever the batching. See docs/synthesis.md#the-evolution.
"""

from __future__ import annotations

import dataclasses
import math
from functools import partial

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from bmocap_jax import rng
from bmocap_jax.errors import ConfigError, DataError
from bmocap_jax.skeleton import bones
from bmocap_jax.skeleton import rotations as rot
from bmocap_jax.skeleton import topology as topo
from bmocap_jax.synthesis import coverage as coverage_lib
from bmocap_jax.synthesis import prior as prior_lib

Array = jax.Array

ROOTS: tuple[str, ...] = (
    "pelvis", "left_hip", "right_hip", "left_knee", "right_knee", "spine3",
    "left_collar", "right_collar", "left_shoulder", "right_shoulder", "left_elbow", "right_elbow",
)
# Limb bones (B indices of skeleton.bones.LIMB_BONES) each root replaces.
ROOT_BONES: dict[str, tuple[int, ...]] = {
    "pelvis": (7, 8, 9, 10, 11, 12),
    "left_hip": (10, 11, 12),
    "right_hip": (7, 8, 9),
    "left_knee": (11, 12),
    "right_knee": (8, 9),
    "spine3": (0, 1, 2, 3, 4, 5, 6),  # B0 only when spine_swaps_head
    "left_collar": (4, 5, 6),
    "right_collar": (1, 2, 3),
    "left_shoulder": (5, 6),
    "right_shoulder": (2, 3),
    "left_elbow": (6,),
    "right_elbow": (3,),
}
MIN_CAPACITY = 1024
# Pairs (and initial poses) are always computed in blocks of this many: XLA's CPU code for an
# elementwise chain can round differently for different batch shapes, so a fixed block shape
# is what makes results bit-identical for every pair_chunk, capacity and grouping.
BLOCK = 64
GROUP_BATCH = 64  # at most this many groups per step call (largefiles mode)
MAX_BATCH_SLOTS = 1 << 20  # population slots per step call before the group batch is halved
SELECTIONS = ("uniform", "coverage")  # parent selection (docs/synthesis.md#coverage-driven-parents)


@dataclasses.dataclass(frozen=True)
class EvolutionParams:
    """Evolution settings; the defaults are the paper's (appendix, "Evolution Hyperparameters")."""

    generations: int = 11  # G
    fraction: float = 0.2  # F: fathers (and again mothers) per generation, as a fraction of n
    mutation_rate: float = 0.8  # MRL: probability that a swapped bone is mutated
    mutation_std_deg: float = 50.0  # SDL
    global_mutation: bool = False  # MG (off in the paper)
    global_rate: float = 0.1  # MRG, used only with global_mutation
    global_std_deg: float = 30.0  # SDG, used only with global_mutation
    threshold: int = 13  # Th
    merge: bool = True  # Mer
    seed: int = 111
    ground_mean: float = 0.0  # metres
    ground_std: float = 0.0
    spine_swaps_head: bool = True
    collar_rule: str = "valid"  # see synthesis.prior
    head_bone: str = "neck"
    pair_chunk: int = (
        1024  # pairs per loop step (rounded up to a multiple of BLOCK): memory/speed only
    )
    selection: str = "uniform"  # "coverage": favour poses in bins the real data rarely fills
    coverage_power: float = 1.0  # selection weight = (mean bone rarity) ** power

    def __post_init__(self) -> None:
        if self.generations < 0:
            raise ConfigError(f"generations must be >= 0, got {self.generations}")
        if not 0.0 <= self.fraction <= 0.5:
            raise ConfigError(f"fraction F must be in [0, 0.5], got {self.fraction}")
        for name in ("mutation_rate", "global_rate"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ConfigError(f"{name} must be in [0, 1], got {getattr(self, name)}")
        if not 0 <= self.threshold <= prior_lib.MAX_SCORE:
            raise ConfigError(
                f"threshold Th must be in 0..{prior_lib.MAX_SCORE}, got {self.threshold}"
            )
        if self.collar_rule not in prior_lib.COLLAR_RULES:
            raise ConfigError(f"collar_rule must be one of {prior_lib.COLLAR_RULES}")
        if self.head_bone not in prior_lib.HEAD_BONES:
            raise ConfigError(f"head_bone must be one of {prior_lib.HEAD_BONES}")
        if self.selection not in SELECTIONS:
            raise ConfigError(f"selection must be one of {SELECTIONS}, got {self.selection!r}")
        if not (math.isfinite(self.coverage_power) and self.coverage_power >= 0):
            raise ConfigError(f"coverage_power must be >= 0, got {self.coverage_power}")
        if self.pair_chunk < 1 or self.ground_std < 0 or self.mutation_std_deg < 0:
            raise ConfigError("pair_chunk must be >= 1 and the standard deviations >= 0")


@flax.struct.dataclass
class Population:
    """Fixed-capacity population buffers (capacity C); slots >= count are unused."""

    joints: Array  # (C, 22, 3)
    directions: Array  # (C, 13, 3) local limb directions (skeleton.bones)
    lengths: Array  # (C, 13) limb lengths
    score: Array  # (C,) int32
    parent: Array  # (C,) int32 slot of the base parent, -1 for the initial poses
    generation: Array  # (C,) int32
    count: Array  # () int32
    weight: Array | None = None  # (C,) float32 selection weights (coverage selection only)


@flax.struct.dataclass
class StepParams:
    """The numeric settings a generation reads, as traced values: changing them never
    recompiles. Only `global_mutation`, `collar_rule` and `head_bone`, which change the code,
    are static."""

    mutation_rate: Array  # () float32
    mutation_std: Array  # () float32, radians
    global_rate: Array  # () float32
    global_std: Array  # () float32, radians
    threshold: Array  # () int32
    merge: Array  # () bool
    ground_mean: Array  # () float32
    ground_std: Array  # () float32
    root_masks: Array  # (12, 13) bool
    coverage_power: Array  # () float32
    rarity: Array | None = None  # (21, 121 * 61) float32 (coverage.rarity_table); coverage only
    global_mutation: bool = flax.struct.field(pytree_node=False, default=False)  # static: MG on/off
    collar_rule: str = flax.struct.field(pytree_node=False, default="valid")
    head_bone: str = flax.struct.field(pytree_node=False, default="neck")
    selection: str = flax.struct.field(pytree_node=False, default="uniform")


def step_params(params: EvolutionParams, rarity=None) -> StepParams:
    """The traced form of EvolutionParams; `rarity` (coverage.rarity_table) is needed by, and
    only kept for, coverage selection."""
    if params.selection == "coverage" and rarity is None:
        raise ConfigError(
            "selection='coverage' needs the real data's bone histograms (evolve(..., coverage=))"
        )
    f32 = lambda x: np.float32(x)
    return StepParams(
        mutation_rate=f32(params.mutation_rate),
        mutation_std=f32(math.radians(params.mutation_std_deg)),
        global_rate=f32(params.global_rate),
        global_std=f32(math.radians(params.global_std_deg)),
        threshold=np.int32(params.threshold),
        merge=np.bool_(params.merge),
        ground_mean=f32(params.ground_mean),
        ground_std=f32(params.ground_std),
        root_masks=root_masks(params.spine_swaps_head),
        coverage_power=f32(params.coverage_power),
        rarity=None if params.selection == "uniform" else np.asarray(rarity, np.float32),
        global_mutation=bool(params.global_mutation),
        collar_rule=params.collar_rule,
        head_bone=params.head_bone,
        selection=params.selection,
    )


def _traced(params) -> StepParams:
    """StepParams for the per-pair functions (which never read the selection settings)."""
    if isinstance(params, EvolutionParams):
        return step_params(dataclasses.replace(params, selection="uniform"))
    return params


@dataclasses.dataclass(frozen=True)
class GenerationStats:
    """Per group g and generation: population[g, k] after k generations (k = 0..G),
    candidates[g, k-1] children made and kept[g, k-1] children kept in generation k."""

    population: np.ndarray
    candidates: np.ndarray
    kept: np.ndarray

    @property
    def total_population(self) -> np.ndarray:
        return self.population.sum(0)

    @property
    def retention(self) -> np.ndarray:
        """Kept / candidates per generation, over all groups (NaN where nothing was made)."""
        cand = self.candidates.sum(0)
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(cand > 0, self.kept.sum(0) / np.maximum(cand, 1), np.nan)

    @property
    def overall_retention(self) -> float:
        cand = int(self.candidates.sum())
        return float(self.kept.sum()) / cand if cand else float("nan")

    @property
    def growth(self) -> np.ndarray:
        """Population ratio generation k / k-1 (over all groups)."""
        pop = self.total_population.astype(np.float64)
        return pop[1:] / np.maximum(pop[:-1], 1)


@dataclasses.dataclass(frozen=True)
class EvolutionResult:
    """The final population, groups concatenated in sorted group order; within a group the
    initial poses come first (input order), then each generation's survivors."""

    poses: np.ndarray  # (M, 22, 3) float32
    parent_index: (
        np.ndarray
    )  # (M,) row of the base parent in `poses`; -1 for initial poses (and for Mer off)
    generation: np.ndarray  # (M,)
    score: np.ndarray  # (M,) 0..13
    group: np.ndarray  # (M,) group ordinal (index into `group_ids`)
    group_ids: np.ndarray  # sorted unique group ids
    stats: GenerationStats


# ---------------------------------------------------------------------------------------------
# Pure per-pair operations.


def root_masks(spine_swaps_head: bool = True) -> np.ndarray:
    """(12, 13) bool: which limb bones each root of `ROOTS` swaps."""
    masks = np.zeros((len(ROOTS), bones.NUM_LIMB_BONES), bool)
    for r, name in enumerate(ROOTS):
        masks[r, list(ROOT_BONES[name])] = True
    if not spine_swaps_head:
        masks[ROOTS.index("spine3"), 0] = False
    return masks


@flax.struct.dataclass
class PairDraws:
    """Every random number one pair needs, from ONE uniform draw of the pair's key (a single
    threefry call per pair keeps the compiled step small)."""

    root: Array  # () uniform [0, 1): subtree root
    apply: Array  # (13,) uniform: local mutation per swapped bone (shared by both children)
    axis: Array  # (2, 13) uniform: mutation axis per child and bone
    angle: Array  # (2, 13) standard normal: mutation angle
    global_apply: Array  # (2,) uniform
    global_axis: Array  # (2,) uniform
    global_angle: Array  # (2,) standard normal
    ground: Array  # (2,) standard normal: ground height


NUM_DRAWS = 1 + 13 + 26 + 26 + 2 + 2 + 2 + 2


def pair_draws(key: Array) -> PairDraws:
    """Uniforms u in (-1, 1) (as jax.random.normal draws them) -> (u + 1) / 2 for the uniform
    fields and sqrt(2) erfinv(u) for the normal ones."""
    lo = np.nextafter(np.float32(-1.0), np.float32(0.0))
    u = jax.random.uniform(key, (NUM_DRAWS,), jnp.float32, minval=lo, maxval=1.0)
    uni = 0.5 * (u + 1.0)
    nrm = np.float32(np.sqrt(2.0)) * jax.lax.erf_inv(u)
    nb = bones.NUM_LIMB_BONES
    return PairDraws(
        root=uni[0],
        apply=uni[1 : 1 + nb],
        axis=uni[14:40].reshape(2, nb),
        angle=nrm[40:66].reshape(2, nb),
        global_apply=uni[66:68],
        global_axis=uni[68:70],
        global_angle=nrm[70:72],
        ground=nrm[72:74],
    )


def _index(uniform: Array, n: int) -> Array:
    """A uniform [0, 1) draw -> an int in 0..n-1."""
    return jnp.clip(jnp.floor(uniform * n), 0, n - 1).astype(jnp.int32)


def crossover(father_dirs: Array, mother_dirs: Array, swap: Array) -> tuple[Array, Array]:
    """Swap the masked (13,) local directions: (son, daughter), each (13, 3)."""
    m = swap[:, None]
    return jnp.where(m, mother_dirs, father_dirs), jnp.where(m, father_dirs, mother_dirs)


def mutation_from_draws(draws: PairDraws, swap: Array, params) -> tuple[Array, Array, Array]:
    """(apply (13,) bool shared by both children, axis (2, 13) int32 in 0..2, angle (2, 13) rad)."""
    params = _traced(params)
    apply = jnp.logical_and(swap, draws.apply < params.mutation_rate)
    return apply, _index(draws.axis, 3), draws.angle * params.mutation_std


def sample_mutation(key: Array, swap: Array, params) -> tuple[Array, Array, Array]:
    """The mutation draws a pair with this key gets (see `mutation_from_draws`)."""
    return mutation_from_draws(pair_draws(key), swap, params)


def mutate(directions: Array, apply: Array, axis: Array, angle: Array) -> Array:
    """Rotate the directions (13, 3) where `apply`, about local axis `axis` by `angle`."""
    turned = bones.rotate_about_local_axis(directions, axis, angle)
    return jnp.where(apply[:, None], turned, directions)


def global_rotation(joints: Array, apply_u: Array, axis_u: Array, angle_n: Array, params) -> Array:
    """If global mutation is on, with probability MRG rotate (22, 3) joints about the pelvis
    (world x/y/z axis, angle ~ N(0, SDG^2)); *_u are uniform and angle_n standard normal draws."""
    params = _traced(params)
    if not params.global_mutation:
        return joints
    apply = apply_u < params.global_rate
    axis = jnp.eye(3, dtype=joints.dtype)[_index(axis_u, 3)]
    angle = angle_n * params.global_std
    q = jnp.broadcast_to(rot.quat_about_axis(axis, angle), (topo.NUM_JOINTS, 4))
    pelvis = jnp.broadcast_to(joints[0], joints.shape)
    turned = rot.qrot(q, joints - pelvis) + pelvis
    return jnp.where(apply, turned, joints)


def place_on_ground(joints: Array, normal: Array, params) -> Array:
    """Shift (22, 3) joints along y so that the lowest joint is at ground_mean + ground_std *
    normal (normal: a standard normal draw)."""
    params = _traced(params)
    joints = jnp.asarray(joints)
    shift = params.ground_mean + params.ground_std * normal - jnp.min(joints[:, 1])
    return joints.at[:, 1].add(shift)


def make_children(
    key: Array,
    father: tuple[Array, Array, Array],
    mother: tuple[Array, Array, Array],
    params,
    spec: bones.FrameSpec,
) -> tuple[Array, Array, Array, Array]:
    """One pair -> (joints (2, 22, 3), directions (2, 13, 3), lengths (2, 13), root index ()).

    father / mother are (directions (13, 3), lengths (13,), torso (9, 3)). Child 0 is the son
    (father's torso and bones, mother's subtree, mother's lengths), child 1 the daughter.
    """
    params = _traced(params)
    draws = pair_draws(key)
    (fd, fl, ft), (md, ml, mt) = father, mother
    root = _index(draws.root, len(ROOTS))
    swap = jnp.asarray(params.root_masks)[root]
    son, daughter = crossover(fd, md, swap)
    apply, axis, angle = mutation_from_draws(draws, swap, params)
    dirs = jnp.stack(
        [mutate(son, apply, axis[0], angle[0]), mutate(daughter, apply, axis[1], angle[1])]
    )
    lengths = jnp.stack([ml, fl])
    torso = jnp.stack([ft, mt])
    joints = bones.to_global(dirs, lengths, torso, spec)
    out = []
    for c in range(2):
        j = global_rotation(
            joints[c], draws.global_apply[c], draws.global_axis[c], draws.global_angle[c], params
        )
        out.append(place_on_ground(j, draws.ground[c], params))
    return jnp.stack(out), dirs, lengths, root


def keep_child(score: Array, parent_score: Array, threshold: int) -> Array:
    """The paper's filter: drop only if score < Th and score < the base parent's score."""
    return jnp.logical_or(score >= threshold, score >= parent_score)


# ---------------------------------------------------------------------------------------------
# One generation over fixed-capacity buffers.


def _select(key: Array, count: Array, capacity: int) -> Array:
    """A uniformly random order of the slots < count (they come first). Slot i's sort key is
    element i of one counter-based draw (JAX's default partitionable threefry hashes (key, i)),
    so the order does not depend on the capacity; ties are broken by slot."""
    slots = jnp.arange(capacity, dtype=jnp.int32)
    bits = jax.random.bits(key, (capacity,), jnp.uint32) >> 1  # 31 random bits
    sort_key = jnp.where(slots < count, bits, jnp.uint32(0xFFFFFFFF))  # unused slots go last
    _, order = jax.lax.sort((sort_key, slots), num_keys=1, is_stable=True)
    return order


def _select_weighted(key: Array, count: Array, weight: Array) -> Array:
    """A random order of the slots < count in which slot i comes early with odds ~ weight[i]
    (weighted sampling without replacement: sort by Exp(1) / weight). The keys are computed in
    blocks of BLOCK slots, so their bits do not depend on the capacity."""
    capacity = weight.shape[0]
    slots = jnp.arange(capacity, dtype=jnp.int32)
    bits = jax.random.bits(key, (capacity,), jnp.uint32)

    def block(args):
        b, w = args
        u = ((b >> 8).astype(jnp.float32) + 0.5) * np.float32(2.0**-24)  # uniform in (0, 1)
        return -jnp.log(u) / jnp.maximum(w, np.float32(1e-30))

    race = jax.lax.map(block, (bits.reshape(-1, BLOCK), weight.reshape(-1, BLOCK))).reshape(-1)
    sort_key = jnp.where(slots < count, race, jnp.inf)
    _, order = jax.lax.sort((sort_key, slots), num_keys=1, is_stable=True)
    return order


def _weights(params: StepParams, joints: Array, spec) -> Array:
    """Selection weights of (..., 22, 3) poses (coverage selection)."""
    return coverage_lib.pose_weight(joints, params.rarity, spec, params.coverage_power)


def _pair_outputs(prior, params: StepParams, pop: Population, order, num_pairs, pair_key, i):
    """Both children of pair i (an int32 scalar), with their keep flags."""
    capacity = pop.score.shape[0]
    spec = prior.frame_spec
    active = i < num_pairs
    f = order[jnp.minimum(i, capacity - 1)]
    m = order[jnp.minimum(num_pairs + i, capacity - 1)]

    def parent(s):
        return pop.directions[s], pop.lengths[s], bones.torso_of(pop.joints[s])

    joints, dirs, lengths, _ = make_children(
        jax.random.fold_in(pair_key, i), parent(f), parent(m), params, spec
    )
    if (
        params.head_bone == "neck"
    ):  # the local directions are what the prior bins: no rebuild needed
        score = jax.vmap(lambda d: prior_lib.score_local(prior, d, params.collar_rule))(dirs)
    else:
        score = jax.vmap(
            lambda j: prior_lib.score_single(prior, j, params.collar_rule, params.head_bone)
        )(joints)
    parent_slot = jnp.stack([f, m])
    keep = jnp.logical_and(active, keep_child(score, pop.score[parent_slot], params.threshold))
    if params.selection == "uniform":
        return joints, dirs, lengths, score, parent_slot, keep
    weight = jax.vmap(lambda j: _weights(params, j, spec))(joints)
    return joints, dirs, lengths, score, parent_slot, keep, weight


def _generation(
    prior, params: StepParams, pairs_table, group_key, gen, pop: Population, *, max_pairs, chunk
):
    """One generation for one group -> (new population, (candidates, kept))."""
    capacity = pop.score.shape[0]
    gen_key = jax.random.fold_in(group_key, gen)
    select_key = jax.random.fold_in(gen_key, 0)
    if params.selection == "uniform":
        order = _select(select_key, pop.count, capacity)
    else:
        order = _select_weighted(select_key, pop.count, pop.weight)
    pair_key = jax.random.fold_in(gen_key, 1)
    num_pairs = pairs_table[pop.count]
    padded = -(-max_pairs // chunk) * chunk
    nj = topo.NUM_JOINTS
    nb = bones.NUM_LIMB_BONES
    buffers = (
        jnp.zeros((padded, 2, nj, 3), jnp.float32),
        jnp.zeros((padded, 2, nb, 3), jnp.float32),
        jnp.zeros((padded, 2, nb), jnp.float32),
        jnp.zeros((padded, 2), jnp.int32),
        jnp.zeros((padded, 2), jnp.int32),
        jnp.zeros((padded, 2), bool),
    )
    if params.selection != "uniform":
        buffers += (jnp.zeros((padded, 2), jnp.float32),)
    block_fn = jax.vmap(partial(_pair_outputs, prior, params, pop, order, num_pairs, pair_key))
    num_chunks = (num_pairs + chunk - 1) // chunk
    blocks = chunk // BLOCK

    def body(state):
        c, bufs = state
        start = c * chunk
        index = start + jnp.arange(chunk, dtype=jnp.int32).reshape(blocks, BLOCK)
        outs = jax.lax.map(block_fn, index)  # the per-pair code is always compiled for BLOCK pairs
        outs = [o.reshape((chunk,) + o.shape[2:]) for o in outs]
        bufs = tuple(
            jax.lax.dynamic_update_slice_in_dim(b, o.astype(b.dtype), start, axis=0)
            for b, o in zip(bufs, outs)
        )
        return c + 1, bufs

    _, outs = jax.lax.while_loop(lambda s: s[0] < num_chunks, body, (jnp.int32(0), buffers))
    flat = lambda x: x.reshape((2 * padded,) + x.shape[2:])
    joints, dirs, lengths, score, parent_slot, keep = map(flat, outs[:6])
    kept = jnp.sum(keep.astype(jnp.int32))
    base = jnp.where(params.merge, pop.count, 0)
    pos = jnp.where(keep, base + jnp.cumsum(keep.astype(jnp.int32)) - 1, capacity)
    target = pop  # with Mer off the survivors overwrite slots 0..kept-1; slots >= count are unused
    parent_slot = jnp.where(jnp.logical_and(keep, params.merge), parent_slot, -1)
    gen_col = jnp.full(pos.shape, gen, jnp.int32)
    new = Population(
        joints=target.joints.at[pos].set(joints, mode="drop"),
        directions=target.directions.at[pos].set(dirs, mode="drop"),
        lengths=target.lengths.at[pos].set(lengths, mode="drop"),
        score=target.score.at[pos].set(score, mode="drop"),
        parent=target.parent.at[pos].set(parent_slot, mode="drop"),
        generation=target.generation.at[pos].set(gen_col, mode="drop"),
        count=base + kept,
        weight=None if len(outs) == 6 else target.weight.at[pos].set(flat(outs[6]), mode="drop"),
    )
    return new, (2 * num_pairs, kept)


def _step_impl(prior, params, pairs_table, group_keys, gen, pop, *, max_pairs, chunk):
    """`_generation` mapped (sequentially, so that the compiled per-pair code never depends on
    how many groups share the call) over the groups of one capacity bucket."""
    fn = partial(_generation, prior, params, pairs_table, max_pairs=max_pairs, chunk=chunk)
    return jax.lax.map(lambda args: fn(args[0], gen, args[1]), (group_keys, pop))


def build_step(transform=lambda f: f):
    """The jitted generation step; `transform` wraps the traced function (tests pass
    chex.assert_max_traces to prove that generations do not retrace)."""
    return jax.jit(transform(_step_impl), static_argnames=("max_pairs", "chunk"))


STEP = build_step()


# ---------------------------------------------------------------------------------------------
# Driver.


def pairs_per_size(fraction: float, capacity: int) -> np.ndarray:
    """(capacity + 1,) int32: floor(F * n) pairs for a population of n."""
    n = np.arange(capacity + 1, dtype=np.float64)
    return np.floor(fraction * n + 1e-9).astype(np.int32)


def population_bound(n0: int, params: EvolutionParams) -> int:
    """The largest population G generations can reach from n0 (every child kept)."""
    n = n0
    for _ in range(params.generations):
        pairs = math.floor(params.fraction * n + 1e-9)
        n = n + 2 * pairs if params.merge else max(n, 2 * pairs)
    return max(n, n0)


def capacity_bucket(bound: int) -> int:
    """Power-of-two capacity >= bound (at least MIN_CAPACITY)."""
    return max(MIN_CAPACITY, 1 << max(0, math.ceil(math.log2(max(bound, 1)))))


@partial(jax.jit, static_argnames=("collar_rule", "head_bone"))
def _initial_blocks(prior, blocks, collar_rule, head_bone, rarity=None, power=None):
    def one(poses):
        dirs, lengths = bones.to_local(poses, prior.frame_spec)
        score = jax.vmap(lambda j: prior_lib.score_single(prior, j, collar_rule, head_bone))(poses)
        if rarity is None:
            return dirs, lengths, score
        weight = coverage_lib.pose_weight(poses, rarity, prior.frame_spec, power)
        return dirs, lengths, score, weight

    return jax.lax.map(one, blocks)


INITIAL_BLOCKS = 16  # initial poses are scored BLOCK * INITIAL_BLOCKS at a time (one compile)


def initial_state(prior, poses: np.ndarray, collar_rule: str = "valid", head_bone: str = "neck",
                  rarity=None, power: float = 1.0):
    """Local directions, lengths and scores of (N, 22, 3) poses, computed in blocks of BLOCK;
    with `rarity` (coverage.rarity_table) also their selection weights."""
    n = poses.shape[0]
    step = BLOCK * INITIAL_BLOCKS
    outs = []
    for start in range(0, max(n, 1), step):
        part = poses[start : start + step]
        if part.shape[0] == 0:
            part = np.zeros((1,) + poses.shape[1:], np.float32)
        m = part.shape[0]
        full = (
            np.concatenate([part, np.broadcast_to(part[:1], (step - m,) + part.shape[1:])])
            if m < step
            else part
        )
        blocks = full.reshape((INITIAL_BLOCKS, BLOCK) + poses.shape[1:])
        extra = () if rarity is None else (np.asarray(rarity, np.float32), np.float32(power))
        out = _initial_blocks(prior, blocks, collar_rule, head_bone, *extra)
        outs.append([np.asarray(o).reshape((step,) + o.shape[2:])[:m] for o in out])
    return [np.concatenate(parts)[:n] for parts in zip(*outs)]


def _empty_population(capacity: int, weighted: bool = False) -> Population:
    return Population(
        joints=np.zeros((capacity, topo.NUM_JOINTS, 3), np.float32),
        directions=np.zeros((capacity, bones.NUM_LIMB_BONES, 3), np.float32),
        lengths=np.zeros((capacity, bones.NUM_LIMB_BONES), np.float32),
        score=np.zeros((capacity,), np.int32),
        parent=np.full((capacity,), -1, np.int32),
        generation=np.zeros((capacity,), np.int32),
        count=np.int32(0),
        weight=np.zeros((capacity,), np.float32) if weighted else None,
    )


def _fill(capacity: int, joints, dirs, lengths, score, weight=None) -> Population:
    pop = _empty_population(capacity, weight is not None)
    n = joints.shape[0]
    pop.joints[:n], pop.directions[:n], pop.lengths[:n], pop.score[:n] = (
        joints,
        dirs,
        lengths,
        score,
    )
    if weight is not None:
        pop.weight[:n] = weight
    return pop.replace(count=np.int32(n))


def _check_poses(poses) -> np.ndarray:
    poses = np.asarray(poses)
    if poses.ndim != 3 or poses.shape[1:] != (topo.NUM_JOINTS, 3):
        raise DataError(f"poses have shape {poses.shape}, expected (N, {topo.NUM_JOINTS}, 3)")
    if not np.isfinite(poses).all():
        raise DataError("poses contain non-finite values")
    return poses.astype(np.float32)


def _group_ordinals(groups, n: int) -> tuple[np.ndarray, np.ndarray]:
    if groups is None:
        return np.zeros(n, np.int64), np.array([0])
    groups = np.asarray(groups)
    if groups.shape != (n,):
        raise DataError(f"groups has shape {groups.shape}, expected ({n},): one group id per pose")
    ids, ordinals = np.unique(groups, return_inverse=True)
    return ordinals.reshape(n), ids


def evolve(
    key: Array | None,
    poses,
    params: EvolutionParams = EvolutionParams(),
    prior: prior_lib.PosePrior | None = None,
    groups=None,
    progress: bool = False,
    capacity: int | None = None,
    key_ids=None,
    coverage=None,
) -> EvolutionResult:
    """Evolve (N, 22, 3) HumanML3D poses for params.generations generations.

    key_ids: optional int per group (in sorted group-id order) folded into the key instead of
    the group's ordinal, so that a group draws the same numbers whichever other groups share
    the call (the synthesis driver passes each source clip's global index).

    coverage: the real data's (21, 121, 61) bone histograms (coverage.bone_histograms), needed by
    params.selection == "coverage" (parents are then drawn with odds ~ their rarity there).

    key: a typed PRNG key (None: jax.random.key(params.seed)); the evolution stream is derived
    from it. groups: optional (N,) ids (largefiles mode: each group evolves on its own).
    capacity: one fixed buffer size for every group (at least each group's bound: the size G
    generations reach if every child is kept). Default: the buffers grow through powers of two
    (>= MIN_CAPACITY) as the population needs them. A generation step compiles once per
    distinct (groups per call, capacity, pair chunk); results never depend on any of them.
    """
    if prior is None:
        raise ConfigError(
            "evolve needs a PosePrior "
            "(stages.pose_prior.load_pose_prior or synthesis.prior.fallback_prior)"
        )
    poses = _check_poses(poses)
    key = rng.root_key(params.seed) if key is None else key
    base_key = rng.stream_key(key, "evolution")
    ordinals, ids = _group_ordinals(groups, poses.shape[0])
    rarity = None
    if params.selection == "coverage":
        if coverage is None:
            raise ConfigError("selection='coverage' needs coverage= (the real bone histograms)")
        rarity = coverage_lib.rarity_table(coverage)
    initial = initial_state(
        prior, poses, params.collar_rule, params.head_bone, rarity, params.coverage_power
    )
    members = [np.flatnonzero(ordinals == g) for g in range(len(ids))]
    buckets: dict[int, list[int]] = {}
    for g, idx in enumerate(members):
        bound = population_bound(len(idx), params)
        if capacity is not None and capacity < bound:
            raise ConfigError(f"capacity {capacity} is below the bound {bound} of group {ids[g]!r}")
        buckets.setdefault(capacity or capacity_bucket(bound), []).append(
            g
        )  # groups of similar final size
    traced = step_params(params, rarity)
    finals: dict[int, Population] = {}
    pop_hist = np.zeros((len(ids), params.generations + 1), np.int64)
    cand_hist = np.zeros((len(ids), params.generations), np.int64)
    kept_hist = np.zeros((len(ids), params.generations), np.int64)
    bar = _progress(progress, params.generations * len(ids))
    for bucket, group_list in sorted(buckets.items()):
        batch = group_batch(len(group_list), bucket)
        for start in range(0, len(group_list), batch):
            part = group_list[start : start + batch]
            data = (poses, initial, members)
            pop = _evolve_groups(prior, params, traced, base_key, part, batch, capacity, data,
                                 (pop_hist, cand_hist, kept_hist), bar, key_ids)
            for i, g in enumerate(part):
                finals[g] = jax.tree.map(lambda x, i=i: x[i], pop)
    if bar is not None:
        bar.close()
    return _assemble(finals, ids, params, GenerationStats(pop_hist, cand_hist, kept_hist))


def group_batch(num_groups: int, capacity: int) -> int:
    """Groups per step call: a power of two <= GROUP_BATCH (padded with empty groups, so that
    only a few shapes are compiled), smaller when the buffers would exceed MAX_BATCH_SLOTS."""
    batch = min(GROUP_BATCH, 1 << max(0, (num_groups - 1).bit_length()))
    while batch > 1 and batch * capacity > MAX_BATCH_SLOTS:
        batch //= 2
    return batch


def next_generation_need(counts: np.ndarray, fraction: float) -> int:
    """Slots the next generation can need: max over groups of n + 2 floor(F n)."""
    counts = np.asarray(counts, np.int64)
    return int((counts + 2 * np.floor(fraction * counts + 1e-9).astype(np.int64)).max(initial=1))


def _grow(pop: Population, capacity: int) -> Population:
    """Pad every (batch, C, ...) buffer to `capacity` slots (new slots unused)."""
    def pad(x):
        widths = [(0, 0), (0, capacity - x.shape[1])] + [(0, 0)] * (x.ndim - 2)
        return jnp.pad(x, widths)

    fields = ("joints", "directions", "lengths", "score", "parent", "generation")
    fields += () if pop.weight is None else ("weight",)
    return pop.replace(**{f: pad(getattr(pop, f)) for f in fields})


def _evolve_groups(prior, params, traced, base_key, part, batch, fixed_capacity, data, hists, bar,
                   key_ids=None) -> Population:
    """Run all generations for up to `batch` groups; returns numpy buffers (batch, C, ...).

    The capacity is `fixed_capacity`, or else grows: before each generation it is the power of
    two (>= MIN_CAPACITY) that holds the next generation's worst case, so early generations do
    not pay for the final size. One compile per capacity; results do not depend on it.
    """
    poses, initial, members = data
    pop_hist, cand_hist, kept_hist = hists
    counts = np.array([len(members[g]) for g in part] + [0] * (batch - len(part)))
    size = fixed_capacity or capacity_bucket(next_generation_need(counts, params.fraction))
    pops = [_fill(size, poses[members[g]], *(x[members[g]] for x in initial)) for g in part]
    weighted = len(initial) == 4
    pops += [_empty_population(size, weighted)] * (batch - len(part))  # empty groups: no pairs
    pop = jax.tree.map(lambda *xs: jnp.asarray(np.stack(xs)), *pops)
    ids_for_keys = list(part) if key_ids is None else [int(key_ids[g]) for g in part]
    ordinals = ids_for_keys + [0x7FFFFFFF] * (batch - len(part))
    group_keys = jnp.stack([jax.random.fold_in(base_key, g) for g in ordinals])
    real = slice(0, len(part))
    pop_hist[part, 0] = counts[real]
    for gen in range(1, params.generations + 1):
        need = next_generation_need(counts, params.fraction)
        if fixed_capacity is None and need > size:
            size = capacity_bucket(need)
            pop = _grow(pop, size)
        table = pairs_per_size(params.fraction, size)
        max_pairs = max(int(table[-1]), 1)
        chunk = BLOCK * min(-(-params.pair_chunk // BLOCK), -(-max_pairs // BLOCK))
        pop, (cand, kept) = STEP(
            prior, traced, table, group_keys, np.int32(gen), pop, max_pairs=max_pairs, chunk=chunk
        )
        counts = np.asarray(pop.count)
        cand_hist[part, gen - 1] = np.asarray(cand)[real]
        kept_hist[part, gen - 1] = np.asarray(kept)[real]
        pop_hist[part, gen] = counts[real]
        if bar is not None:
            bar.update(len(part))
    return jax.tree.map(np.asarray, pop)


def _assemble(finals: dict[int, Population], ids, params, stats) -> EvolutionResult:
    parts, offset = [], 0
    for g in range(len(ids)):
        p = finals[g]
        n = int(p.count)
        parent = p.parent[:n].astype(np.int64)
        parent = np.where(parent >= 0, parent + offset, -1) if params.merge else np.full(n, -1)
        parts.append((p.joints[:n], parent, p.generation[:n], p.score[:n], np.full(n, g)))
        offset += n
    cat = [np.concatenate(x) for x in zip(*parts)]
    return EvolutionResult(
        poses=cat[0].astype(np.float32),
        parent_index=cat[1].astype(np.int64),
        generation=cat[2].astype(np.int32),
        score=cat[3].astype(np.int32),
        group=cat[4].astype(np.int64),
        group_ids=ids,
        stats=stats,
    )


def _progress(enabled: bool, total: int):
    if not enabled:
        return None
    from tqdm.auto import tqdm

    return tqdm(total=total, desc="evolution", unit="group-gen")
