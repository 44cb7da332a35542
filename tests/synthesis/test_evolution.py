"""Evolution: crossover, mutation, ground, filter, generations, determinism, no retracing."""

from __future__ import annotations

import chex
import jax
import numpy as np
import pytest

from bmocap_jax.skeleton import bones
from bmocap_jax.synthesis import evolution as ev
from bmocap_jax.synthesis import prior as pr

NO_MUTATION = ev.EvolutionParams(mutation_rate=0.0)


@pytest.fixture(scope="module", autouse=True)
def counted_step():
    """Every evolve call of this module goes through a step that may be traced at most six
    times: the paper run grows its buffers through capacities 1024, 2048 and 4096 (the other
    single-group runs reuse those shapes, some with capacity=4096 fixed), the three-group run
    adds one shape (4 groups per call) and the 64-pair-chunk run another; coverage selection
    (its own code) adds one. Eleven generations and many runs, six traces:
    generations never retrace, nor do changed seeds, G, thresholds, merge flags or mutation
    settings."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(ev, "STEP", ev.build_step(lambda f: chex.assert_max_traces(f, n=6)))
        yield


@pytest.fixture(scope="module")
def cap():
    return 4096


@pytest.fixture(scope="module")
def paper_run(real_poses, prior):
    poses, _ = real_poses
    return ev.evolve(None, poses, ev.EvolutionParams(), prior)


@jax.jit
def _children_batch(keys, father, mother, params, spec):
    return jax.vmap(lambda k: ev.make_children(k, father, mother, params, spec))(keys)


@pytest.fixture(scope="module")
def parents(real_poses, prior):
    poses, _ = real_poses
    dirs, lengths = jax.jit(bones.to_local)(poses, prior.frame_spec)
    return poses, np.asarray(dirs), np.asarray(lengths)


def _children(prior, parents, params, keys, i=3, j=200):
    poses, dirs, lengths = parents
    father = (dirs[i], lengths[i], bones.torso_of(poses[i]))
    mother = (dirs[j], lengths[j], bones.torso_of(poses[j]))
    return [
        np.asarray(x)
        for x in _children_batch(keys, father, mother, ev.step_params(params), prior.frame_spec)
    ]


def test_defaults_are_the_papers():
    p = ev.EvolutionParams()
    assert (p.generations, p.fraction, p.mutation_rate, p.mutation_std_deg) == (11, 0.2, 0.8, 50.0)
    assert (p.global_mutation, p.threshold, p.merge, p.seed) == (False, 13, True, 111)
    assert len(ev.ROOTS) == 12
    masks = ev.root_masks()
    assert masks[ev.ROOTS.index("pelvis")].tolist() == [False] * 7 + [True] * 6
    assert np.flatnonzero(masks[ev.ROOTS.index("right_elbow")]).tolist() == [3]
    assert not ev.root_masks(spine_swaps_head=False)[ev.ROOTS.index("spine3"), 0]


def test_crossover_swaps_subtree_on_other_parents_lengths(prior, parents):
    poses, dirs, lengths = parents
    keys = jax.random.split(jax.random.key(5), 64)
    joints, cdirs, _, roots = _children(prior, parents, NO_MUTATION, keys)
    masks = ev.root_masks()[roots]  # (64, 13)
    assert len(set(roots.tolist())) > 8  # roots are drawn from the whole set
    father, mother = 3, 200
    for c, (base, other) in enumerate(((father, mother), (mother, father))):
        expect = np.where(masks[:, :, None], dirs[other][None], dirs[base][None])
        np.testing.assert_allclose(cdirs[:, c], expect, atol=1e-6)
        # Rebuilt on the other parent's limb lengths, with the base parent's torso (up to the
        # vertical ground shift), and the stored directions are the rebuilt pose's directions.
        rdirs, rlengths = (
            np.asarray(a) for a in jax.jit(bones.to_local)(joints[:, c], prior.frame_spec)
        )
        np.testing.assert_allclose(
            rlengths, np.broadcast_to(lengths[other], rlengths.shape), rtol=1e-5
        )
        np.testing.assert_allclose(rdirs, cdirs[:, c], atol=2e-5)
        torso = joints[:, c][:, list(bones.TORSO_JOINTS)]
        ref = poses[base][list(bones.TORSO_JOINTS)]
        offset = torso - ref[None]
        np.testing.assert_allclose(offset[..., [0, 2]], 0.0, atol=1e-6)
        np.testing.assert_allclose(offset[..., 1], offset[:, :1, 1].repeat(9, 1), atol=1e-6)
        np.testing.assert_allclose(joints[:, c, :, 1].min(axis=1), 0.0, atol=1e-6)  # ground N(0, 0)


def test_mutation_touches_only_swapped_bones(prior, parents):
    keys = jax.random.split(jax.random.key(9), 64)
    _, base_dirs, _, roots = _children(prior, parents, NO_MUTATION, keys)
    _, mut_dirs, _, roots2 = _children(prior, parents, ev.EvolutionParams(), keys)
    np.testing.assert_array_equal(roots, roots2)
    masks = ev.root_masks()[roots]
    changed = np.abs(mut_dirs - base_dirs).max(-1) > 1e-6  # (64, 2, 13)
    assert not (changed & ~masks[:, None, :]).any()
    assert changed.any()


def test_mutation_statistics():
    swap = np.array([True] * 6 + [False] * 7)
    params = ev.EvolutionParams()
    keys = jax.random.split(jax.random.key(1), 4000)
    apply, axis, angle = (
        np.asarray(a) for a in jax.vmap(lambda k: ev.sample_mutation(k, swap, params))(keys)
    )
    assert not apply[:, ~swap].any()
    assert abs(apply[:, swap].mean() - 0.8) < 0.02
    assert abs(np.degrees(angle).std() - 50.0) < 1.5 and abs(np.degrees(angle).mean()) < 1.0
    np.testing.assert_allclose(np.bincount(axis.ravel(), minlength=3) / axis.size, 1 / 3, atol=0.01)
    # Geometry: the rotation keeps the unit norm and the component along the chosen axis.
    rng = np.random.default_rng(0)
    v = rng.normal(size=(13, 3)).astype(np.float32)
    v /= np.linalg.norm(v, axis=-1, keepdims=True)
    out = np.asarray(ev.mutate(v, np.ones(13, bool), axis[0, 0], angle[0, 0]))
    np.testing.assert_allclose(np.linalg.norm(out, axis=-1), 1.0, atol=1e-6)
    np.testing.assert_allclose(
        out[np.arange(13), axis[0, 0]], v[np.arange(13), axis[0, 0]], atol=1e-6
    )


def test_ground_height_distribution(parents):
    poses = parents[0]
    params = ev.EvolutionParams(ground_mean=0.02, ground_std=0.003)
    keys = jax.random.split(jax.random.key(2), 2000)
    normals = jax.vmap(lambda k: ev.pair_draws(k).ground)(keys).ravel()
    lowest = np.asarray(
        jax.vmap(lambda n: ev.place_on_ground(poses[0], n, params)[:, 1].min())(normals)
    )
    assert abs(lowest.mean() - 0.02) < 2e-4 and abs(lowest.std() - 0.003) < 2e-4


def test_keep_rule():
    score = np.array([13, 12, 12, 11, 13])
    parent = np.array([5, 12, 13, 12, 13])
    np.testing.assert_array_equal(
        np.asarray(ev.keep_child(score, parent, 13)), [True, True, False, False, True]
    )
    np.testing.assert_array_equal(np.asarray(ev.keep_child(score, parent, 11)), [True] * 5)


def test_paper_run_on_real_clips(paper_run, real_poses, prior):
    poses, _ = real_poses
    r, s = paper_run, paper_run.stats
    pop = s.total_population
    assert pop[0] == len(poses) and pop[-1] == len(r.poses)
    np.testing.assert_array_equal(pop[1:], pop[:-1] + s.kept.sum(0))
    np.testing.assert_array_equal(
        s.candidates.sum(0), 2 * np.floor(0.2 * pop[:-1] + 1e-9).astype(int)
    )
    assert 0.4 < s.overall_retention < 0.9
    assert np.all((s.growth > 1.1) & (s.growth < 1.4))
    np.testing.assert_array_equal(r.poses[: len(poses)], poses)
    child = r.generation > 0
    parent = r.parent_index[child]
    assert (parent >= 0).all() and (r.generation[parent] < r.generation[child]).all()
    kept_ok = (r.score[child] >= 13) | (r.score[child] >= r.score[parent])
    assert kept_ok.all()
    np.testing.assert_allclose(r.poses[child][:, :, 1].min(axis=1), 0.0, atol=1e-6)
    rescored = np.asarray(pr.validity_score(prior, r.poses))
    assert (rescored == r.score).mean() > 0.99


def test_same_seed_same_bits_different_seed_differs(paper_run, real_poses, prior):
    poses, _ = real_poses
    again = ev.evolve(jax.random.key(111), poses, ev.EvolutionParams(), prior)
    np.testing.assert_array_equal(again.poses, paper_run.poses)
    np.testing.assert_array_equal(again.parent_index, paper_run.parent_index)
    other = ev.evolve(None, poses, ev.EvolutionParams(seed=112), prior)
    assert len(other.poses) != len(paper_run.poses) or not np.array_equal(
        other.poses, paper_run.poses
    )


# Bits across chunk sizes, capacities and shards: test_determinism.py (optimised compile).


def test_groups_evolve_alone(real_poses, prior, cap):
    poses, _ = real_poses
    sel = np.r_[0:12, 120:140, 200:203]
    groups = np.array(["a"] * 12 + ["b"] * 20 + ["c"] * 3)
    first = ev.evolve(
        jax.random.key(0),
        poses[sel],
        ev.EvolutionParams(generations=3),
        prior,
        groups=groups,
        capacity=cap,
    )
    assert list(first.group_ids) == ["a", "b", "c"]
    # Group c (3 poses, floor(0.2 * 3) = 0 pairs) does not grow; a and b grow from their own poses.
    assert (first.group == 2).sum() == 3 and first.stats.candidates[2].sum() == 0
    for g, source in ((0, poses[sel][:12]), (1, poses[sel][12:32])):
        rows = np.flatnonzero(first.group == g)
        assert first.stats.population[g, -1] == len(rows) > len(source)
        parents = first.parent_index[rows][first.generation[rows] > 0]
        assert np.isin(parents, rows).all()
        # Every pose keeps the pelvis x, z of a pose of its own group (the base parent's torso).
        pelvis = first.poses[rows][:, 0, [0, 2]]
        dist = np.abs(pelvis[:, None, :] - source[None, :, 0, [0, 2]]).max(-1).min(1)
        assert dist.max() < 1e-6


def test_merge_off_replaces_population(real_poses, prior, cap):
    poses, _ = real_poses
    params = ev.EvolutionParams(generations=2, merge=False, threshold=0)
    r = ev.evolve(None, poses[:40], params, prior, capacity=cap)
    # Th = 0 keeps every child: 2 * floor(0.2 * 40) = 16, then 2 * floor(0.2 * 16) = 6.
    np.testing.assert_array_equal(r.stats.total_population, [40, 16, 6])
    assert (r.generation == 2).all() and (r.parent_index == -1).all()


def test_weighted_selection_odds_and_capacity_independence():
    weight = np.zeros(64, np.float32)
    weight[:4] = [1, 2, 3, 4]
    keys = jax.random.split(jax.random.key(4), 4000)
    order = np.asarray(jax.vmap(lambda k: ev._select_weighted(k, np.int32(4), weight))(keys))
    assert (np.sort(order[:, :4], axis=1) == np.arange(4)).all()  # only slots < count, first
    # Weighted sampling without replacement: P(slot i first) = w_i / sum(w).
    first = np.bincount(order[:, 0], minlength=4)[:4] / len(keys)
    np.testing.assert_allclose(first, np.array([1, 2, 3, 4]) / 10, atol=0.025)
    wide = np.concatenate([weight, np.zeros(64, np.float32)])  # a larger capacity, same draws
    again = np.asarray(jax.vmap(lambda k: ev._select_weighted(k, np.int32(4), wide))(keys[:50]))
    np.testing.assert_array_equal(again[:, :4], order[:50, :4])


def test_coverage_selection_favours_rare_poses(real_poses, prior):
    from bmocap_jax.synthesis import coverage as cov

    poses, _ = real_poses
    hist = cov.bone_histograms(poses, prior.frame_spec)
    # Th = 0 keeps every child, so every selected parent shows up as a base parent.
    params = ev.EvolutionParams(generations=1, threshold=0, selection="coverage",
                                coverage_power=4.0)
    with pytest.raises(Exception, match="coverage"):
        ev.evolve(None, poses[:80], params, prior)  # the histograms are required
    r = ev.evolve(None, poses[:80], params, prior, coverage=hist)
    w = np.asarray(cov.pose_weight(poses[:80], cov.rarity_table(hist), prior.frame_spec, 4.0))
    parents = np.unique(r.parent_index[r.generation == 1])
    assert len(parents) == 32  # 16 fathers and 16 mothers, distinct
    # Drawn with odds ~ w, without replacement, the parents sit nearer the heaviest 32 (about
    # 2.2x the mean weight here) than the population mean (where uniform draws land).
    assert w[parents].mean() > 0.5 * (np.sort(w)[-32:].mean() + w.mean())
