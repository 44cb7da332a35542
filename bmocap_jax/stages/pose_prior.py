"""The pose prior a command uses: the Akhter & Black files (read, checked, built into a
`PosePrior`) or, only when asked for by name, the built-in fallback (docs/synthesis.md); and
the prior check of a pose file."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from bmocap_jax import fileio
from bmocap_jax.errors import ConfigError, DataError
from bmocap_jax.synthesis import prior as prior_lib
from bmocap_jax.synthesis.prior import PosePrior, fallback_prior

ENV_VAR = "BMOCAP_POSE_PRIOR_DIR"
MODEL_FILE = "jointAngleModel_v2.mat"
STATIC_FILE = "staticPose.mat"
TEST_FILE = "testPose.mat"
REQUIRED_FILES = (MODEL_FILE, STATIC_FILE)
PRIOR_KINDS = ("akhter-black", "fallback")

__all__ = [
    "ENV_VAR", "PRIOR_KINDS", "fallback_prior", "load_pose_prior", "load_test_pose",
    "prior_folder", "resolve_prior",
]


def _hint() -> str:
    return (
        f"expected {MODEL_FILE} and {STATIC_FILE} (Akhter & Black, CVPR 2015; non-commercial "
        f"research terms) in a folder given by --prior-dir or ${ENV_VAR}; or ask explicitly for "
        "the built-in coarse fallback (--prior fallback, fallback_prior()), which is NOT the "
        "Akhter & Black model"
    )


def prior_folder(folder: str | os.PathLike | None = None) -> Path:
    """The prior folder: the argument, else $BMOCAP_POSE_PRIOR_DIR; DataError if neither."""
    if folder is None or str(folder) == "":
        env = os.environ.get(ENV_VAR, "")
        if not env:
            raise DataError(f"no pose-prior folder given: {_hint()}")
        folder = env
    path = Path(folder)
    if not path.is_dir():
        raise DataError(f"pose-prior folder {path} does not exist: {_hint()}")
    missing = [name for name in REQUIRED_FILES if not (path / name).is_file()]
    if missing:
        raise DataError(f"pose-prior folder {path} lacks {', '.join(missing)}: {_hint()}")
    return path


def _loadmat(path: Path) -> dict:
    import scipy.io as sio

    try:
        return sio.loadmat(path)
    except Exception as exc:
        raise DataError(f"{path}: unreadable MAT file ({type(exc).__name__}: {exc})") from exc


def _field(mat: dict, name: str, path: Path) -> np.ndarray:
    if name not in mat:
        raise DataError(f"{path}: field {name!r} is missing")
    return mat[name]


def _cell(cells: np.ndarray, k: int, shape: tuple[int, ...], name: str, path: Path) -> np.ndarray:
    arr = np.asarray(cells[0, k])
    if arr.shape != shape:
        raise DataError(f"{path}: {name} cell {k} has shape {arr.shape}, expected {shape}")
    return arr


def _check_structure(model: dict, path: Path) -> None:
    chlds = _field(model, "chlds", path).astype(np.int64).ravel() - 1
    prnts = _field(model, "prnts", path).astype(np.int64).ravel() - 1
    edges = _field(model, "edges", path).astype(np.int64) - 1
    jmp = float(np.asarray(_field(model, "jmp", path), np.float64).ravel()[0])
    if tuple(chlds) != prior_lib.CHILD_BONES or tuple(prnts) != prior_lib.PARENT_BONES:
        raise DataError(
            f"{path}: chlds/prnts {chlds + 1}/{prnts + 1} differ from the released model"
        )
    if [tuple(e) for e in edges.tolist()] != list(prior_lib.EDGES):
        raise DataError(f"{path}: edges differ from the released 17-joint skeleton")
    if jmp != 3.0:
        raise DataError(f"{path}: bin width jmp = {jmp}, expected 3 degrees")


def load_pose_prior(folder: str | os.PathLike | None = None) -> PosePrior:
    """Load the Akhter & Black prior from `folder` (else $BMOCAP_POSE_PRIOR_DIR)."""
    root = prior_folder(folder)
    model_path, static_path = root / MODEL_FILE, root / STATIC_FILE
    model = _loadmat(model_path)
    static = _loadmat(static_path)
    _check_structure(model, model_path)
    grid = prior_lib.GRID
    sprd = _field(model, "angleSprd", model_path)
    planes = _field(model, "sepPlane", model_path)
    e2 = _field(model, "E2", model_path)
    bounds = _field(model, "bounds", model_path)
    occupancy = {
        k: _cell(sprd, k, grid, "angleSprd", model_path).astype(bool)
        for k in prior_lib.FIRST_LEVEL_CELLS
    }
    plane_t = {
        k: _cell(planes, k, grid + (4,), "sepPlane", model_path).astype(np.float64)
        for k in prior_lib.SECOND_LEVEL_CELLS
    }
    e2_t = {
        k: _cell(e2, k, grid + (3,), "E2", model_path).astype(np.float64)
        for k in prior_lib.SECOND_LEVEL_CELLS
    }
    bounds_t = {
        k: _cell(bounds, k, grid + (4,), "bounds", model_path).astype(np.float64)
        for k in prior_lib.SECOND_LEVEL_CELLS
    }
    helper = np.asarray(_field(static, "a", static_path), np.float64)
    di = np.asarray(_field(static, "di", static_path), np.float64)
    if helper.size != 3 or di.shape != (3, 16):
        raise DataError(
            f"{static_path}: a {helper.shape} / di {di.shape}, expected (3, 1) / (3, 16)"
        )
    return prior_lib.build_prior(
        occupancy, plane_t, e2_t, bounds_t, helper.ravel(), di.T, prior_lib.AKHTER_BLACK
    )


def load_test_pose(folder: str | os.PathLike | None = None) -> np.ndarray:
    """testPose.mat's S1 as (17, 3) float64 (rows = joints in the prior's order)."""
    root = prior_folder(folder)
    path = root / TEST_FILE
    if not path.is_file():
        raise DataError(f"{path} not found (the optional test pose of the prior)")
    s1 = np.asarray(_field(_loadmat(path), "S1", path), np.float64)
    if s1.shape != (3, 17):
        raise DataError(f"{path}: S1 has shape {s1.shape}, expected (3, 17)")
    return s1.T


def load_static_pose(folder: str | os.PathLike | None = None) -> np.ndarray:
    """staticPose.mat's Si as (17, 3) float64."""
    path = prior_folder(folder) / STATIC_FILE
    si = np.asarray(_field(_loadmat(path), "Si", path), np.float64)
    if si.shape != (3, 17):
        raise DataError(f"{path}: Si has shape {si.shape}, expected (3, 17)")
    return si.T


def resolve_prior(kind: str = "akhter-black", folder: str | os.PathLike | None = None,
                  announce: bool = False) -> PosePrior:
    """The prior a command asked for: "akhter-black" (the files; DataError if missing) or
    "fallback" (the built-in cone prior, only ever by this explicit name; `announce` prints so)."""
    if kind == "fallback":
        if announce:
            print(
                "note: using the built-in fallback cone prior (--prior fallback), "
                "not Akhter & Black"
            )
        return fallback_prior()
    if kind != "akhter-black":
        raise ConfigError(f"unknown prior {kind!r}; choose one of {', '.join(PRIOR_KINDS)}")
    return load_pose_prior(folder)


# --------------------------------------------------------------------------------------------
# Checking a pose file

SKELETONS = ("akhter17", "humanml22")
FOOT_JOINTS17 = (12, 16)


def _akhter_poses(arr: np.ndarray, where: str) -> np.ndarray:
    if arr.ndim == 2:
        arr = arr[None]
    if arr.ndim != 3 or arr.shape[1:] != (3, prior_lib.NUM_PRIOR_JOINTS):
        raise DataError(
            f"{where}: shape {arr.shape}, expected (N, 3, 17) or (3, 17) "
            "(rows x, y, z; prior joint order)"
        )
    if not np.issubdtype(arr.dtype, np.floating):
        raise DataError(f"{where}: dtype {arr.dtype}, expected floating point")
    if arr.shape[0] == 0:
        raise DataError(f"{where}: no poses")
    poses = np.swapaxes(arr, 1, 2)
    body = np.delete(poses, FOOT_JOINTS17, axis=1)
    if not np.isfinite(body).all():
        raise DataError(
            f"{where}: non-finite coordinates outside the feet "
            "(only joints 13 and 17, 1-based, may be NaN)"
        )
    if np.isinf(poses).any():
        raise DataError(f"{where}: infinite coordinates")
    return poses


def _humanml_joints(arr: np.ndarray, where: str) -> np.ndarray:
    if arr.ndim == 2:
        arr = arr[None]
    if arr.ndim != 3 or arr.shape[1:] != (22, 3):
        raise DataError(
            f"{where}: shape {arr.shape}, expected (N, 22, 3) poses or a (T, 22, 3) clip"
        )
    if not np.issubdtype(arr.dtype, np.floating):
        raise DataError(f"{where}: dtype {arr.dtype}, expected floating point")
    if arr.shape[0] == 0:
        raise DataError(f"{where}: no poses")
    if not np.isfinite(arr).all():
        bad = np.flatnonzero(~np.isfinite(arr.reshape(arr.shape[0], -1)).all(1))
        raise DataError(
            f"{where}: non-finite values in {bad.size} poses (first: {bad[:5].tolist()})"
        )
    return arr


def check_pose_file(
    poses: Path,
    out: Path,
    skeleton: str,
    prior: PosePrior,
    collar_rule: str = "valid",
    head_bone: str = "neck",
) -> dict:
    """Per-bone validity flags of the poses in a .npy file, written to `out`; returns a report
    (flags shape, share of poses valid per bone, and for humanml22 the 0..13 score histogram and
    the prior's check mode and knee offsets)."""
    from bmocap_jax.data.humanml3d import load_npy
    from bmocap_jax.skeleton.bones import LIMB_NAMES

    arr = load_npy(poses)
    where = str(poses)
    if skeleton == "akhter17":
        flags = np.asarray(
            prior_lib.check_akhter17(prior, _akhter_poses(arr, where).astype(np.float32))
        )
        fileio.save_npy(out, flags)
        bones = {name: float(flags[:, b].mean()) for b, name in enumerate(prior_lib.BONE_NAMES)
                 if b not in prior_lib.TORSO_BONES}
        return {
            "flags_shape": flags.shape,
            "all_valid": float(flags.all(axis=1).mean()),
            "bones": bones,
        }
    if skeleton != "humanml22":
        raise ConfigError(f"unknown skeleton {skeleton!r}; choose one of {', '.join(SKELETONS)}")
    joints = _humanml_joints(arr, where)
    flags = np.asarray(
        prior_lib.check_humanml22(
            prior, joints.astype(np.float32), collar_rule=collar_rule, head_bone=head_bone
        )
    )
    fileio.save_npy(out, flags)
    hist = prior_lib.score_histogram(flags.sum(axis=1))
    bones = {f"B{b} {name}": float(flags[:, b].mean()) for b, name in enumerate(LIMB_NAMES)}
    return {"flags_shape": flags.shape, "histogram": [int(h) for h in hist],
            "all_valid": float(hist[-1] / max(len(flags), 1)), "bones": bones,
            "check_mode": prior.check_mode,
            "knee_offset_deg": [float(v) for v in np.degrees(np.asarray(prior.knee_offset))]}
