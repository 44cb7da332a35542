"""BVH -> HumanML3D: joints (22, metres, Y up, 20 fps), the 263-dim features and a report."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from bmocap_jax.data import humanml3d as layout
from bmocap_jax.data.bvh.format import Bvh, check_bvh, read_bvh
from bmocap_jax.data.bvh.limits import DEFAULT_LIMITS, BvhLimits, positive_finite
from bmocap_jax.data.bvh.mapping import JointMapping, resolve_mapping
from bmocap_jax.data.bvh.motion import (
    TARGET_FPS,
    bucket,
    check_output_frames,
    joint_positions,
    local_rotations,
    local_translations,
    position_mode,
    resample,
    rest_positions,
)
from bmocap_jax.data.bvh.units import (
    detect_up,
    facing_warning,
    header_units,
    leg_length,
    resolve_units,
    up_matrix,
)
from bmocap_jax.errors import DataError
from bmocap_jax.features import humanml3d as codec
from bmocap_jax.skeleton import topology as topo

MAX_POSITION_M = 1e5  # farther joints (100 km) mean wrong units or a broken file, not motion


@dataclasses.dataclass
class BvhImport:
    """One imported clip.

    joints: (T, 22, 3) metres, Y up, at the output rate, as mapped (before HumanML3D processing);
    features: (T-1, 263) HumanML3D features; new_joints: (T-1, 22, 3) = decode(features), the
    HumanML3D convention for new_joints files; report: what was done, for report.json.
    """

    name: str
    joints: np.ndarray
    features: np.ndarray
    new_joints: np.ndarray
    report: dict


def bucket_frames(n: int) -> int:
    """Padded clip length for the codec: a power of two, at least 256 frames (12.8 s).

    Compiling the codec takes seconds whatever the length, so few distinct shapes matter more
    than the little extra work on padding.
    """
    return bucket(n, 256)


def humanml3d_features(
    joints: np.ndarray, mode: str = "reference"
) -> tuple[np.ndarray, np.ndarray]:
    """(T, 22, 3) metres -> (features (T-1, 263), new_joints = decode(features) (T-1, 22, 3)).

    The clip is padded (see `bucket_frames`) with the codec's `length` argument so that
    clips of different lengths share compilations; results equal the unpadded codec.
    """
    n = joints.shape[0]
    if n < 2:
        raise DataError(f"a clip needs at least 2 frames at {TARGET_FPS:g} fps, got {n}")
    pad = bucket_frames(n)
    padded = np.concatenate([joints, np.repeat(joints[-1:], pad - n, axis=0)]).astype(np.float32)
    feats = codec.encode(jnp.asarray(padded), mode=mode, length=n)
    new_joints = codec.decode(feats)
    return np.asarray(feats)[: n - 1], np.asarray(new_joints)[: n - 1]


def bvh_to_joints(
    bvh: Bvh,
    mapping: JointMapping,
    *,
    units: str | float = "auto",
    up: str = "auto",
    fps: float | None = TARGET_FPS,
    positions: str = "auto",
    limits: BvhLimits | None = None,
) -> tuple[np.ndarray, dict]:
    """(T, 22, 3) metres, Y up, at `fps` (None: the file's rate), and notes on what was done.

    `limits` (default DEFAULT_LIMITS) bounds the file and the frames produced; both are checked
    before the motion is converted (DataError naming the file and the limit).
    """
    limits = limits or DEFAULT_LIMITS
    if fps is not None:
        fps = positive_finite(fps, "fps")
    check_bvh(bvh, limits)
    check_output_frames(bvh, fps, limits)
    notes: list[str] = []
    mode = positions
    if positions == "auto":
        mode, pos_notes = position_mode(bvh)
        notes += pos_notes
    quats, trans = local_rotations(bvh), local_translations(bvh, mode)
    if fps is not None and abs(fps - bvh.fps) > 1e-6:
        quats, trans = resample(
            quats, trans, bvh.fps, fps, max_frames=limits.max_frames, where=bvh.source
        )
    joints = mapping.apply(joint_positions(bvh, quats, trans))
    hint = header_units(bvh) if units == "auto" else None
    if hint is not None:
        notes.append(f"units {hint} taken from the file header")
    rest_leg = leg_length(mapping.apply(rest_positions(bvh)))
    unit_name, scale, guessed = resolve_units(hint or units, rest_leg)
    joints = joints * scale
    up_axis = detect_up(joints) if up == "auto" else up
    joints = joints @ up_matrix(up_axis).T
    leg = rest_leg * scale
    if not 0.5 < leg < 1.2:
        notes.append(f"leg length {leg:.3f} m after converting {unit_name}: check --units")
    facing = facing_warning(joints)
    if facing:
        notes.append(facing)
    if not np.isfinite(joints).all():
        raise DataError(f"{bvh.source}: forward kinematics produced non-finite positions")
    reach = float(np.abs(joints).max())
    if reach > MAX_POSITION_M:
        raise DataError(
            f"{bvh.source}: joints reach {reach:.3g} m from the origin after converting "
            f"{unit_name} (more than {MAX_POSITION_M:g} m): check --units and the file's values"
        )
    info = {
        "units": unit_name,
        "metres_per_unit": scale,
        "units_guessed": guessed,
        "leg_length_m": round(leg, 4),
        "up_axis": up_axis,
        "up_axis_guessed": up == "auto",
        "position_channels": mode,
        "warnings": notes,
    }
    return joints.astype(np.float32), info


def import_bvh(
    source: str | Path | Bvh,
    *,
    joint_map: Mapping[str, object] | str | Path | None = None,
    skeleton: str = "auto",
    units: str | float = "auto",
    up: str = "auto",
    fps: float = TARGET_FPS,
    positions: str = "auto",
    mode: str = "reference",
    name: str | None = None,
    limits: BvhLimits | None = None,
) -> BvhImport:
    """Read a BVH file (or a parsed `Bvh`) and process it into the HumanML3D representation.

    Steps: docs/data_io.md, "What the importer does". `units`: 'auto' (guessed from the leg length),
    'm', 'cm', 'mm', 'inch', 'cmu' or metres per unit; `up`: 'auto' or '+y', '+z', ...;
    `positions`: how position channels combine with OFFSETs ('auto', 'replace', 'add');
    `mode`: the codec mode ('reference' reproduces the released HumanML3D data); `limits`
    (default DEFAULT_LIMITS): the largest file and output accepted, e.g.
    `limits=BvhLimits(max_frames=500_000)`.
    """
    fps = positive_finite(fps, "fps")
    limits = limits or DEFAULT_LIMITS
    if isinstance(source, Bvh):
        bvh = source
        check_bvh(bvh, limits)
    else:
        bvh = read_bvh(source, limits=limits)
    check_output_frames(bvh, fps, limits)
    name = name or (Path(bvh.source).stem if bvh.source != "<string>" else "clip")
    mapping = resolve_mapping(bvh, joint_map, skeleton)
    joints, info = bvh_to_joints(
        bvh, mapping, units=units, up=up, fps=fps, positions=positions, limits=limits
    )
    if joints.shape[0] < 2:
        raise DataError(
            f"{bvh.source}: {joints.shape[0]} frame(s) at {fps:g} fps; a clip needs at least 2"
        )
    features, new_joints = humanml3d_features(joints, mode)
    if not (np.isfinite(features).all() and np.isfinite(new_joints).all()):
        raise DataError(f"{bvh.source}: the HumanML3D features are not finite")
    lengths = np.linalg.norm(
        new_joints - new_joints[:, list(max(p, 0) for p in topo.PARENTS)], axis=-1
    )[:, 1:]
    contact = features[:, codec.LAYOUT.foot_contact]
    report = {
        "file": bvh.source,
        "id": name,
        "skeleton": mapping.skeleton,
        "source_frames": bvh.num_frames,
        "source_fps": round(1.0 / bvh.frame_time, 4),
        "fps_used": bvh.fps,
        "duration_s": round((bvh.num_frames - 1) / bvh.fps, 4),
        "source_joints": sum(not j.end_site for j in bvh.joints),
        "fps": fps,
        "frames": int(joints.shape[0]),
        "feature_frames": int(features.shape[0]),
        **info,
        "mapping": mapping.report(),
        "warnings": list(mapping.notes) + info["warnings"],
        "bone_length_error_m": float(np.abs(lengths - topo.TARGET_BONE_LENGTHS[1:]).max()),
        "root_height_m": round(float(np.median(new_joints[:, 0, 1])), 4),
        "foot_contact_fraction": round(float(contact.mean()), 4),
        "mode": mode,
    }
    return BvhImport(name, joints, features, new_joints, report)


def load_motion(path: str | Path) -> np.ndarray:
    """A .npy of joints (T, 22, 3) or features (T, 263), validated."""
    path = Path(path)
    arr = layout.load_npy(path)
    if arr.ndim == 2:
        return layout.validate_features(arr, str(path))
    if arr.ndim == 3:
        return layout.validate_joints(arr, str(path), min_frames=1)
    raise DataError(
        f"{path}: shape {arr.shape}, expected joints (T, 22, 3) "
        f"or features (T, {codec.FEATURE_DIM})"
    )


def load_joints_any(path: str | Path, *, limits: BvhLimits | None = None) -> np.ndarray:
    """Joints (T, 22, 3) from a joints .npy, a features .npy (decoded) or a .bvh (imported
    within `limits`)."""
    path = Path(path)
    if path.suffix.lower() == ".bvh":
        return import_bvh(path, limits=limits).new_joints
    motion = load_motion(path)
    return np.asarray(codec.decode(motion)) if motion.ndim == 2 else motion
