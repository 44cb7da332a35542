"""Motion-X++ in its HumanML3D (263-dim) format, read as one grouped dataset.

Clips are grouped by subset (and the paper's Daily / Sports / Dance groups); optional 30 -> 20
fps resampling and a fix for the doubled translation re-encode the features. Layouts and
options: docs/data_io.md, "Motion-X++".
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from bmocap_jax.data import humanml3d as layout
from bmocap_jax.data.bvh import bucket, bucket_frames, humanml3d_features
from bmocap_jax.data.humanml3d import Clip, LoadResult, Problem
from bmocap_jax.errors import DataError
from bmocap_jax.features import humanml3d as codec
from bmocap_jax.skeleton import rotations as rot
from bmocap_jax.skeleton import topology as topo

MOTIONX_FPS = 30.0
# The seven subsets of the paper's per-subset table (app:per_subset) with their clip counts.
PAPER_SUBSET_COUNTS: dict[str, int] = {
    "animation": 559,
    "haa500": 6944,
    "humman": 971,
    "idea400": 12042,
    "kungfu": 1032,
    "music": 3394,
    "perform": 923,
}
PAPER_GROUPS: dict[str, tuple[str, ...]] = {
    "Daily": ("idea400",),
    "Sports": ("haa500",),
    "Dance": ("music",),
}
OVERALL = "Overall"


def paper_group(subset: str) -> str | None:
    """'Daily', 'Sports', 'Dance' or None (counts only toward Overall) for a subset name."""
    s = subset.lower()
    for group, members in PAPER_GROUPS.items():
        if s in members:
            return group
    return None


def find_subsets(root: str | Path) -> dict[str, tuple[Path, str]]:
    """{subset folder name: (dataset root for layout.load_clips, id prefix inside it)}."""
    root = Path(root)
    if not root.is_dir():
        raise DataError(f"Motion-X folder {root} does not exist")
    flat = root / layout.FEATURES_DIR
    found: dict[str, tuple[Path, str]] = {}
    if flat.is_dir():  # ROOT/new_joint_vecs/<subset>/...
        for sub in sorted(p for p in flat.iterdir() if p.is_dir()):
            found[sub.name] = (root, sub.name + "/")
    else:  # ROOT/<subset>/new_joint_vecs/...
        for sub in sorted(p for p in root.iterdir() if p.is_dir()):
            if (sub / layout.FEATURES_DIR).is_dir() or (sub / layout.JOINTS_DIR).is_dir():
                found[sub.name] = (sub, "")
    if not found:
        raise DataError(
            f"{root}: no Motion-X subsets found (expected SUBSET/{layout.FEATURES_DIR}/ or "
            f"{layout.FEATURES_DIR}/SUBSET/ folders)"
        )
    return found


def _select(
    found: dict[str, tuple[Path, str]], subsets: Sequence[str] | None, root: Path
) -> list[str]:
    if subsets is None:
        return list(found)
    by_lower = {name.lower(): name for name in found}
    missing = [s for s in subsets if s.lower() not in by_lower]
    if missing:
        raise DataError(f"{root}: subsets {missing} not found; available: {', '.join(found)}")
    return [by_lower[s.lower()] for s in subsets]


def _names(data_root: Path, prefix: str, folder: str) -> list[str]:
    base = data_root / folder / prefix
    if not base.is_dir():
        return []
    return sorted(str(p.relative_to(base).with_suffix("")) for p in base.rglob("*.npy"))


def load_motionx(
    root: str | Path,
    subsets: Sequence[str] | None = None,
    *,
    features: bool = True,
    joints: bool = False,
    captions: bool = False,
    min_frames: int = 1,
    max_frames: int | None = None,
    fps: float | None = None,
    source_fps: float = MOTIONX_FPS,
    undo_double_translation: bool = False,
    mode: str = "reference",
) -> LoadResult:
    """Load the chosen subsets (default: all found) as one LoadResult of "subset/name" clips.

    Broken or missing clips are reported as problems, never raised. `fps` (e.g. 20) resamples
    from `source_fps` and re-encodes; `undo_double_translation` halves the root displacement
    (then re-encodes). Frame limits apply to the clips as returned.
    """
    root = Path(root)
    found = find_subsets(root)
    chosen = _select(found, subsets, root)
    transform = fps is not None or undo_double_translation
    clips: list[Clip] = []
    problems: list[Problem] = []
    for subset in chosen:
        data_root, prefix = found[subset]
        feature_names = _names(data_root, prefix, layout.FEATURES_DIR)
        joint_names = _names(data_root, prefix, layout.JOINTS_DIR)
        ids = [prefix + n for n in (feature_names or joint_names)]
        # Joints come from new_joints/ when the subset has it, else from decode(features).
        read_joints = bool(joint_names) and (joints or (transform and not feature_names))
        res = layout.load_clips(
            data_root,
            ids,
            features=bool(feature_names)
            and (features or transform or (joints and not read_joints)),
            joints=read_joints,
            captions=captions,
            min_frames=1 if transform else min_frames,
            max_frames=None if transform else max_frames,
        )
        tag = lambda cid, subset=subset, prefix=prefix: f"{subset}/{cid[len(prefix) :]}"
        problems += [Problem(tag(p.id), p.reason) for p in res.problems]
        for clip in res.clips:
            clip.id, clip.group = tag(clip.id), subset
            try:
                if transform:
                    _transform(clip, fps, source_fps, undo_double_translation, mode)
                elif joints and clip.joints is None:
                    clip.joints = decode_features(clip.features)
            except DataError as exc:
                problems.append(Problem(clip.id, f"broken: {exc}"))
                continue
            if transform:
                n = clip.num_frames
                if n < min_frames or (max_frames is not None and n > max_frames):
                    problems.append(
                        Problem(clip.id, f"too {'short' if n < min_frames else 'long'}: {n} frames")
                    )
                    continue
            clip.joints = clip.joints if joints else None
            clip.features = clip.features if features else None
            clips.append(clip)
    return LoadResult(clips, problems)


def decode_features(features: np.ndarray) -> np.ndarray:
    """new_joints = decode(features), (T, 22, 3); padded so clip lengths share compilations."""
    n = features.shape[0]
    padded = np.zeros((bucket_frames(n), features.shape[1]), np.float32)
    padded[:n] = features  # decoding is causal: the padding never changes earlier frames
    return np.asarray(codec.decode(jnp.asarray(padded)))[:n]


def _transform(clip: Clip, fps: float | None, source_fps: float, undo: bool, mode: str) -> None:
    """Resample and/or undo the doubled translation; re-encode features, new_joints = decode."""
    joints = clip.joints if clip.joints is not None else decode_features(clip.features)
    if undo:
        joints = undo_translation_doubling(joints)
    if fps is not None:
        joints = resample_joints(joints, source_fps, fps)
    if joints.shape[0] < 2:
        raise DataError(f"{clip.id}: {joints.shape[0]} frame(s) after resampling")
    clip.features, clip.joints = humanml3d_features(joints, mode)


def undo_translation_doubling(joints: np.ndarray) -> np.ndarray:
    """Halve every frame's root displacement from frame 0 (all joints move with the root).

    In Motion-X's conversion the SMPL-X translation is added twice, so the root (and the whole
    body with it) travels twice as far as it should; the pose relative to the root is intact.
    """
    joints = np.asarray(joints, np.float32)
    shift = 0.5 * (joints[:, :1] - joints[:1, :1])
    return joints - shift


def resample_joints(
    joints: np.ndarray, src_fps: float = MOTIONX_FPS, dst_fps: float = topo.FPS
) -> np.ndarray:
    """Resample joint positions (T, 22, 3) keeping bone lengths.

    Output frame k sits at source time k * src/dst frames. Between two source frames each bone's
    direction moves along the great circle (SLERP of the minimal-arc rotation between the two
    directions), its length and the root position are interpolated linearly, and the skeleton
    is rebuilt from the root outwards. At the source frames this returns the input exactly.
    """
    joints = np.asarray(joints, np.float64)
    if joints.ndim != 3 or joints.shape[1:] != (topo.NUM_JOINTS, 3):
        raise DataError(f"joints: shape {joints.shape}, expected (T, 22, 3)")
    n = joints.shape[0]
    duration = (n - 1) / src_fps
    pos = np.arange(int(np.floor(duration * dst_fps + 1e-6)) + 1) * (src_fps / dst_fps)
    lo = np.clip(np.floor(pos + 1e-9).astype(int), 0, n - 1)
    hi = np.minimum(lo + 1, n - 1)
    frac = np.clip(pos - lo, 0.0, 1.0)
    parents = np.array([max(p, 0) for p in topo.PARENTS])
    vec = joints - joints[:, parents]
    length = np.linalg.norm(vec, axis=-1)
    unit = vec / np.maximum(length, 1e-12)[..., None]
    unit[:, 0] = (0.0, 1.0, 0.0)  # the root has no bone; any unit vector keeps the maths finite
    t = np.broadcast_to(frac[:, None], unit[lo].shape[:-1])
    direction = _great_circle_rows(unit[lo].reshape(-1, 3), unit[hi].reshape(-1, 3), t.reshape(-1))
    direction = direction.reshape(unit[lo].shape)
    exact = frac < 1e-9
    direction = np.where(exact[:, None, None], unit[lo], direction)
    f = frac[:, None]
    new_len = (1 - f) * length[lo] + f * length[hi]
    root = (1 - f) * joints[lo, 0] + f * joints[hi, 0]
    out = np.empty((len(pos), topo.NUM_JOINTS, 3))
    out[:, 0] = root
    for k in range(1, topo.NUM_JOINTS):
        out[:, k] = out[:, topo.PARENTS[k]] + direction[:, k] * new_len[:, k, None]
    return out.astype(np.float32)


@jax.jit
def _great_circle(d0: jax.Array, d1: jax.Array, t: jax.Array) -> jax.Array:
    """Directions a fraction t of the way from d0 to d1 along the great circle (SLERP)."""
    q = rot.qbetween(d0, d1)
    return rot.qrot(rot.slerp(rot.identity_quat(q.shape[:-1], q.dtype), q, t), d0)


def _great_circle_rows(d0: np.ndarray, d1: np.ndarray, t: np.ndarray) -> np.ndarray:
    n = d0.shape[0]
    size = bucket(n)
    pad = lambda a, fill: np.concatenate([a, np.broadcast_to(fill, (size - n,) + a.shape[1:])])  # noqa: E731
    out = _great_circle(
        jnp.asarray(pad(d0, (0.0, 1.0, 0.0)), jnp.float32),
        jnp.asarray(pad(d1, (0.0, 1.0, 0.0)), jnp.float32),
        jnp.asarray(pad(t, 0.0), jnp.float32),
    )
    return np.asarray(out, np.float64)[:n]


def group_counts(result: LoadResult) -> dict[str, dict[str, int]]:
    """Clip counts per subset and per paper group (Daily, Sports, Dance, Overall)."""
    subsets: dict[str, int] = {}
    for clip in result.clips:
        subsets[clip.group] = subsets.get(clip.group, 0) + 1
    groups = {g: sum(n for s, n in subsets.items() if paper_group(s) == g) for g in PAPER_GROUPS}
    groups[OVERALL] = sum(subsets.values())
    return {"subsets": subsets, "groups": groups}


def clips_by_paper_group(result: LoadResult) -> dict[str, list[Clip]]:
    """{'Daily': [...], 'Sports': [...], 'Dance': [...], 'Overall': every clip}."""
    out: dict[str, list[Clip]] = {g: [] for g in PAPER_GROUPS}
    for clip in result.clips:
        g = paper_group(clip.group or "")
        if g is not None:
            out[g].append(clip)
    out[OVERALL] = list(result.clips)
    return out
