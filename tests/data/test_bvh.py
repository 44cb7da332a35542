"""BVH import/export: synthetic files with known answers and the real CMU/iClone samples."""

from __future__ import annotations

import json
import shutil

import jax
import numpy as np
import pytest

from bmocap_jax.cli.main import main
from bmocap_jax.data import bvh as B
from bmocap_jax.data import humanml3d as layout
from bmocap_jax.errors import DataError
from bmocap_jax.features import humanml3d as codec
from bmocap_jax.skeleton import kinematics as kin
from bmocap_jax.skeleton import rotations as rot
from bmocap_jax.skeleton import topology as topo
from bmocap_jax.stages import bvh_import

ORDERS = ("XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX")
WALKS = ("131_01", "iclone_02_01", "iclone_07_12")  # all <= 256 frames at 20 fps: one codec compile


# ---------------------------------------------------------------------------------------------
# Independent references and a tiny BVH writer
# ---------------------------------------------------------------------------------------------


def elemental(axis: str, degrees: np.ndarray) -> np.ndarray:
    """Right-handed rotation matrices about one axis, (..., 3, 3), written out here."""
    a = np.deg2rad(degrees)
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    rows = {
        "X": [[o, z, z], [z, c, -s], [z, s, c]],
        "Y": [[c, z, s], [z, o, z], [-s, z, c]],
        "Z": [[c, -s, z], [s, c, z], [z, z, o]],
    }[axis]
    return np.stack([np.stack(r, axis=-1) for r in rows], axis=-2)


def compose(order: str, angles: np.ndarray) -> np.ndarray:
    """R = R_order[0](a0) R_order[1](a1) R_order[2](a2) (intrinsic, listed order)."""
    m = np.broadcast_to(np.eye(3), angles.shape[:-1] + (3, 3))
    for i, axis in enumerate(order):
        m = m @ elemental(axis, angles[..., i])
    return m


def bvh_text(nodes: list[dict], motion: np.ndarray, frame_time: float) -> str:
    """nodes: dicts with name, parent (index or -1), offset, channels, optional end (offset)."""
    children: dict[int, list[int]] = {}
    for i, n in enumerate(nodes):
        children.setdefault(n["parent"], []).append(i)
    out = ["HIERARCHY"]

    def emit(i: int, depth: int) -> None:
        n, pad = nodes[i], "\t" * depth
        out.append(f"{pad}{'ROOT' if n['parent'] < 0 else 'JOINT'} {n['name']}")
        out.append(pad + "{")
        out.append(f"{pad}\tOFFSET {' '.join(map(str, n['offset']))}")
        if n.get("channels"):
            out.append(f"{pad}\tCHANNELS {len(n['channels'])} {' '.join(n['channels'])}")
        for c in children.get(i, []):
            emit(c, depth + 1)
        if "end" in n:
            out.extend(
                [
                    f"{pad}\tEnd Site",
                    pad + "\t{",
                    f"{pad}\t\tOFFSET {' '.join(map(str, n['end']))}",
                    pad + "\t}",
                ]
            )
        out.append(pad + "}")

    emit(0, 0)
    out += ["MOTION", f"Frames: {len(motion)}", f"Frame Time: {frame_time}"]
    out += [" ".join(f"{v:.6f}" for v in row) for row in np.atleast_2d(motion)]
    return "\n".join(out) + "\n"


def rot_channels(order: str) -> list[str]:
    return [f"{a}rotation" for a in order]


POS = ["Xposition", "Yposition", "Zposition"]

# A Mixamo-like humanoid (cm, T-pose, Y up, facing +Z); parents by name.
HUMANOID = [
    ("Hips", None, (0, 95, 0)),
    ("LeftUpLeg", "Hips", (9, -5, 0)),
    ("LeftLeg", "LeftUpLeg", (0, -42, 0)),
    ("LeftFoot", "LeftLeg", (0, -42, 0)),
    ("LeftToeBase", "LeftFoot", (0, -6, 12)),
    ("RightUpLeg", "Hips", (-9, -5, 0)),
    ("RightLeg", "RightUpLeg", (0, -42, 0)),
    ("RightFoot", "RightLeg", (0, -42, 0)),
    ("RightToeBase", "RightFoot", (0, -6, 12)),
    ("Spine", "Hips", (0, 10, 0)),
    ("Spine1", "Spine", (0, 12, 0)),
    ("Spine2", "Spine1", (0, 12, 0)),
    ("Neck", "Spine2", (0, 16, 0)),
    ("Head", "Neck", (0, 10, 2)),
    ("LeftShoulder", "Spine2", (5, 12, 0)),
    ("LeftArm", "LeftShoulder", (12, 0, 0)),
    ("LeftForeArm", "LeftArm", (27, 0, 0)),
    ("LeftHand", "LeftForeArm", (26, 0, 0)),
    ("RightShoulder", "Spine2", (-5, 12, 0)),
    ("RightArm", "RightShoulder", (-12, 0, 0)),
    ("RightForeArm", "RightArm", (-27, 0, 0)),
    ("RightHand", "RightForeArm", (-26, 0, 0)),
]


def humanoid(
    rename: dict[str, str] | None = None,
    drop: tuple[str, ...] = (),
    frames: int = 3,
    prefix: str = "",
) -> str:
    """The HUMANOID skeleton as BVH text, standing still (root moving along +Z)."""
    rename = rename or {}
    spec = [(n, p, off) for n, p, off in HUMANOID if n not in drop]
    names = [n for n, _, _ in spec]
    nodes = []
    for n, p, off in spec:
        while (
            p is not None and p in drop
        ):  # re-parent to the nearest kept ancestor, shifting the offset
            q = next(x for x in HUMANOID if x[0] == p)
            off = tuple(np.add(off, q[2]))
            p = q[1]
        nodes.append(
            {
                "name": prefix + rename.get(n, n),
                "parent": -1 if p is None else names.index(p),
                "offset": off,
                "channels": (POS if p is None else []) + rot_channels("ZXY"),
            }
        )
    for i, n in enumerate(nodes):
        if not any(m["parent"] == i for m in nodes):
            n["end"] = (0, 5, 0)
    num_channels = sum(len(n["channels"]) for n in nodes)
    motion = np.zeros((frames, num_channels))
    motion[:, 0:3] = [0, 95, 0]
    motion[:, 2] = np.linspace(0, 10, frames)
    return bvh_text(nodes, motion, 1 / 30)


# ---------------------------------------------------------------------------------------------
# Parsing and forward kinematics
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("order", ORDERS)
def test_rotation_orders_match_numpy_composition(order):
    rng = np.random.default_rng(len(order) + ORDERS.index(order))
    frames = 6
    root_rot, joint_rot = rng.uniform(-180, 180, (frames, 3)), rng.uniform(-180, 180, (frames, 3))
    root_pos = rng.normal(size=(frames, 3))
    offset, end = np.array([0.3, 2.0, -0.1]), np.array([1.0, 0.5, -0.3])
    nodes = [
        {"name": "root", "parent": -1, "offset": (0, 0, 0), "channels": POS + rot_channels(order)},
        {
            "name": "child",
            "parent": 0,
            "offset": tuple(offset),
            "channels": rot_channels(order),
            "end": tuple(end),
        },
    ]
    bvh = B.parse_bvh(bvh_text(nodes, np.concatenate([root_pos, root_rot, joint_rot], 1), 0.01))
    pos = B.bvh_positions(bvh)
    r_root, r_child = compose(order, root_rot), compose(order, joint_rot)
    want_child = root_pos + np.einsum("tij,j->ti", r_root, offset)
    want_end = want_child + np.einsum("tij,tjk,k->ti", r_root, r_child, end)
    assert bvh.names == ["root", "child", "child_End"]
    np.testing.assert_allclose(pos[:, 1], want_child, atol=2e-5)
    np.testing.assert_allclose(pos[:, 2], want_end, atol=2e-5)


def test_two_rotation_channels_and_rest_offsets():
    nodes = [
        {"name": "r", "parent": -1, "offset": (1, 2, 3), "channels": POS},
        {"name": "a", "parent": 0, "offset": (0, 1, 0), "channels": ["Zrotation", "Xrotation"]},
        {"name": "b", "parent": 1, "offset": (0, 0, 2), "end": (1, 0, 0)},
    ]
    angles = np.array([[30.0, -50.0]])
    bvh = B.parse_bvh(bvh_text(nodes, np.concatenate([[[1, 2, 3]], angles], 1), 0.05))
    np.testing.assert_allclose(B.rest_positions(bvh), [[1, 2, 3], [1, 3, 3], [1, 3, 5], [2, 3, 5]])
    pos = B.bvh_positions(bvh)[0]
    r = elemental("Z", angles[0, 0]) @ elemental("X", angles[0, 1])
    np.testing.assert_allclose(pos[2], [1, 3, 3] + r @ [0, 0, 2], atol=1e-5)
    np.testing.assert_allclose(pos[3], pos[2] + r @ [1, 0, 0], atol=1e-5)
    assert bvh.fps == 20.0 and bvh.joints[3].end_site


def numpy_positions(bvh: B.Bvh, positions: str = "replace") -> np.ndarray:
    """Every node's positions by a matrix chain written here (R_j = R_parent Euler_j)."""
    trans = B.local_translations(bvh, positions)
    glob = np.empty(trans.shape[:2] + (3, 3))
    pos = np.empty(trans.shape)
    for j, joint in enumerate(bvh.joints):
        cols = [joint.channel_start + i for i, c in enumerate(joint.channels) if "rotation" in c]
        order = joint.rotation_order.upper()
        local = compose(order, bvh.motion[:, cols]) if order else np.eye(3)
        if joint.parent < 0:
            glob[:, j], pos[:, j] = local, trans[:, j]
        else:
            glob[:, j] = glob[:, joint.parent] @ local
            pos[:, j] = pos[:, joint.parent] + np.einsum(
                "tij,tj->ti", glob[:, joint.parent], trans[:, j]
            )
    return pos


@pytest.mark.parametrize("name", ["131_01", "iclone_02_01"])
def test_real_hierarchy_positions_match_a_numpy_chain(bvh_samples, name):
    bvh = B.read_bvh(bvh_samples / f"{name}.bvh")
    bvh.motion = bvh.motion[:40]
    mode = B.position_mode(bvh)[0]
    want = numpy_positions(bvh, mode)
    got = B.bvh_positions(bvh, positions=mode)
    assert got.shape == want.shape == (40, len(bvh.joints), 3)
    scale = np.abs(want).max()
    np.testing.assert_allclose(got, want, atol=2e-6 * scale)  # float32 FK, file units


def test_format_bvh_round_trips_a_real_file(bvh_samples, tmp_path):
    bvh = B.read_bvh(bvh_samples / "iclone_02_01.bvh")
    B.write_bvh(tmp_path / "again.bvh", bvh)
    again = B.read_bvh(tmp_path / "again.bvh")
    assert again.names == bvh.names and again.parents == bvh.parents
    assert [j.channels for j in again.joints] == [j.channels for j in bvh.joints]
    assert [j.end_site for j in again.joints] == [j.end_site for j in bvh.joints]
    np.testing.assert_allclose(again.offsets, bvh.offsets, atol=5e-7)
    np.testing.assert_allclose(again.motion, bvh.motion, atol=5e-7)
    assert abs(again.frame_time - bvh.frame_time) < 5e-9 and again.fps == bvh.fps


def test_position_channels_on_a_non_root_joint():
    nodes = [
        {"name": "r", "parent": -1, "offset": (0, 0, 0), "channels": POS + rot_channels("ZXY")},
        {
            "name": "slider",
            "parent": 0,
            "offset": (0, 1, 0),
            "channels": POS + rot_channels("ZXY"),
            "end": (0, 0, 1),
        },
    ]
    frames = np.zeros((4, 12))
    frames[:, 3] = 90.0  # root Z rotation
    frames[:, 6:9] = np.array(
        [[0, 1, 0], [0.5, 1.2, 0], [1, 1.4, 0.1], [2, 1.0, -0.2]]
    )  # near the OFFSET
    bvh = B.parse_bvh(bvh_text(nodes, frames, 0.05))
    rz = elemental("Z", np.array(90.0))
    mode, notes = B.position_mode(bvh)
    assert mode == "replace" and "slider" in notes[0]
    replaced = B.bvh_positions(bvh, positions="replace")
    np.testing.assert_allclose(replaced[:, 1], frames[:, 6:9] @ rz.T, atol=1e-5)
    added = B.bvh_positions(bvh, positions="add")
    np.testing.assert_allclose(added[:, 1], (frames[:, 6:9] + [0, 1, 0]) @ rz.T, atol=1e-5)
    frames[:, 6:9] -= [0, 1, 0]  # now deltas: the guess must flip to "add"
    assert B.position_mode(B.parse_bvh(bvh_text(nodes, frames, 0.05)))[0] == "add"


# ---------------------------------------------------------------------------------------------
# Resampling
# ---------------------------------------------------------------------------------------------


def spinning_bvh(src_fps: float, seconds: float, deg_per_s: float, start: float = 0.0) -> B.Bvh:
    """A root sliding along +X at 1 unit/s and a joint turning about Y at a constant rate."""
    n = int(round(seconds * src_fps)) + 1
    t = np.arange(n) / src_fps
    yaw = (start + deg_per_s * t + 180.0) % 360.0 - 180.0  # wrapped like exported channels
    motion = np.zeros((n, 6))
    motion[:, 0] = t
    motion[:, 3] = yaw  # Yrotation, the first rotation channel
    nodes = [
        {"name": "r", "parent": -1, "offset": (0, 0, 0), "channels": POS},
        {
            "name": "spin",
            "parent": 0,
            "offset": (0, 0, 0),
            "channels": rot_channels("YXZ"),
            "end": (0, 0, 1),
        },
    ]
    return B.parse_bvh(bvh_text(nodes, motion, 1.0 / src_fps))


@pytest.mark.parametrize("src_fps", [60.0, 120.0, 30.0, 50.0])
def test_resampling_to_20fps_follows_the_true_rotation(src_fps):
    rate = 200.0 if src_fps >= 60 else 600.0  # degrees per second; big steps per source frame
    bvh = spinning_bvh(src_fps, 1.5, rate, start=150.0)
    pos = B.bvh_positions(bvh, fps=20.0)
    assert pos.shape[0] == 31  # 1.5 s -> frames 0 .. 30 at 20 fps
    t = np.arange(31) / 20.0
    yaw = np.deg2rad(150.0 + rate * t)
    want = np.stack([t + np.sin(yaw), np.zeros_like(t), np.cos(yaw)], axis=1)
    np.testing.assert_allclose(pos[:, 0, 0], t, atol=1e-6)  # root: linear (float32 FK)
    np.testing.assert_allclose(pos[:, 2], want, atol=2e-5)  # end site on the true circle
    if src_fps in (30.0, 50.0):  # in-between frames: per-coordinate interpolation would be off
        raw = B.bvh_positions(bvh)
        lo = np.floor(t * src_fps).astype(int)
        frac = t * src_fps - lo
        lerp = raw[lo, 2] + frac[:, None] * (raw[np.minimum(lo + 1, len(raw) - 1), 2] - raw[lo, 2])
        assert np.abs(lerp - want).max() > 1e-3


def test_resample_times_counts():
    assert len(B.resample_times(994, 120.0, 20.0)) == 166
    assert len(B.resample_times(171, 60.0, 20.0)) == 57
    np.testing.assert_allclose(B.resample_times(7, 30.0, 20.0), [0, 1.5, 3, 4.5, 6])


# ---------------------------------------------------------------------------------------------
# Failures
# ---------------------------------------------------------------------------------------------

GOOD = bvh_text(
    [{"name": "r", "parent": -1, "offset": (0, 0, 0), "channels": POS, "end": (0, 1, 0)}],
    np.zeros((2, 3)),
    0.05,
)


@pytest.mark.parametrize(
    "text, words",
    [
        (GOOD.replace("MOTION", "MOTON"), "no MOTION"),
        (GOOD.replace("Frames: 2", "Frames: 3"), "truncated"),
        (GOOD.replace("Xposition", "Wposition"), "unknown channel"),
        (GOOD.replace("OFFSET 0 0 0", "OFFSET 0 zero 0"), "expected a number"),
        (GOOD.rsplit("}", 1)[0] + "MOTION" + GOOD.split("MOTION")[1], "unexpected end"),
        (GOOD.replace("0.000000 0.000000 0.000000\n", "0 0 nan\n", 1), "non-finite"),
        (GOOD.replace("Xposition Yposition", "Xposition Xposition"), "repeats a channel"),
    ],
)
def test_malformed_files_fail_clearly(text, words):
    with pytest.raises(DataError, match=words) as err:
        B.parse_bvh(text, "bad.bvh")
    assert "bad.bvh" in str(err.value)


def test_missing_limb_joint_names_it():
    bvh = B.parse_bvh(humanoid(drop=("LeftForeArm",)), "nolimb.bvh")
    with pytest.raises(DataError, match="left_elbow"):
        B.resolve_mapping(bvh)


def test_read_bvh_missing_file(tmp_path):
    with pytest.raises(DataError, match="not found"):
        B.read_bvh(tmp_path / "nope.bvh")


# ---------------------------------------------------------------------------------------------
# Joint mapping
# ---------------------------------------------------------------------------------------------


def test_heuristic_maps_mixamo_names_with_prefix():
    bvh = B.parse_bvh(humanoid(prefix="mixamorig:"))
    m = B.resolve_mapping(bvh)
    rep = {k: v["source"] for k, v in m.report().items()}
    assert m.skeleton == "heuristic"
    expected = {
        "pelvis": "Hips",
        "left_hip": "LeftUpLeg",
        "right_knee": "RightLeg",
        "left_ankle": "LeftFoot",
        "right_foot": "RightToeBase",
        "spine1": "Spine",
        "spine2": "Spine1",
        "spine3": "Spine2",
        "neck": "Neck",
        "head": "Head",
        "left_collar": "LeftShoulder",
        "left_shoulder": "LeftArm",
        "right_elbow": "RightForeArm",
        "left_wrist": "LeftHand",
    }
    for target, src in expected.items():
        assert rep[target] == "mixamorig:" + src, target


def test_sparse_spine_gets_placed_joints():
    # Hips-Spine-Chest(=Spine2)-Neck: one spine joint fewer than the target.
    bvh = B.parse_bvh(humanoid(drop=("Spine1",), rename={"Spine2": "Chest"}))
    m = B.resolve_mapping(bvh)
    rep = m.report()
    assert rep["spine3"]["source"] == "Chest"
    placed = [k for k, v in rep.items() if v["placed"]]
    assert placed and set(placed) <= {"spine1", "spine2"}
    assert any("placed" in note for note in m.notes)
    joints = m.apply(B.rest_positions(bvh))
    s = topo.JOINT_INDEX
    assert (
        joints[s["pelvis"], 1]
        < joints[s["spine1"], 1]
        < joints[s["spine2"], 1]
        < joints[s["spine3"], 1]
    )


def test_json_map(tmp_path):
    names = [n for n, _, _ in HUMANOID]
    rename = {n: f"bone{i:02d}" for i, n in enumerate(names)}
    bvh = B.parse_bvh(humanoid(rename=rename), "odd.bvh")
    with pytest.raises(DataError):  # no name the heuristic understands
        B.resolve_mapping(bvh)
    target_of = {
        "pelvis": "Hips",
        "left_hip": "LeftUpLeg",
        "right_hip": "RightUpLeg",
        "left_knee": "LeftLeg",
        "right_knee": "RightLeg",
        "left_ankle": "LeftFoot",
        "right_ankle": "RightFoot",
        "left_foot": "LeftToeBase",
        "right_foot": "RightToeBase",
        "spine1": "Spine",
        "spine2": "Spine1",
        "spine3": "Spine2",
        "neck": "Neck",
        "head": "Head",
        "left_collar": "LeftShoulder",
        "right_collar": "RightShoulder",
        "left_shoulder": "LeftArm",
        "right_shoulder": "RightArm",
        "left_elbow": "LeftForeArm",
        "right_elbow": "RightForeArm",
        "left_wrist": "LeftHand",
        "right_wrist": "RightHand",
    }
    mapping = {k: rename[v] for k, v in target_of.items()}
    mapping["spine2"] = {"between": [rename["Spine1"], rename["Spine2"]], "t": 0.25}
    path = tmp_path / "map.json"
    path.write_text(json.dumps({"_comment": "test", **mapping}))
    m = B.resolve_mapping(bvh, path)
    rep = m.report()
    assert m.skeleton == "map" and all(v["how"] == "map" for v in rep.values())
    assert rep["left_elbow"]["source"] == rename["LeftForeArm"]
    assert rep["spine2"]["placed"] and "0.25" in rep["spine2"]["source"]
    rest = B.rest_positions(bvh)
    want = rest[bvh.index(rename["Spine1"])] + 0.25 * (
        rest[bvh.index(rename["Spine2"])] - rest[bvh.index(rename["Spine1"])]
    )
    np.testing.assert_allclose(m.apply(rest)[topo.JOINT_INDEX["spine2"]], want)
    for bad, words in [
        ({"left_knuckle": "x"}, "unknown target"),
        ({"pelvis": "nope"}, "not a joint"),
        ({"pelvis": 3}, "expected a joint name"),
    ]:
        with pytest.raises(DataError, match=words):
            B.resolve_mapping(bvh, bad)
    partial = {k: v for k, v in mapping.items() if k != "left_elbow"}
    with pytest.raises(DataError, match="left_elbow"):
        B.resolve_mapping(bvh, partial)


def test_units_resolution():
    assert B.resolve_units("auto", 14.2)[:2] == ("cmu", pytest.approx(0.05644, abs=1e-5))
    assert B.resolve_units("auto", 82.0)[0] == "cm"
    assert B.resolve_units("auto", 0.8)[0] == "m"
    assert B.resolve_units("auto", 33.0)[0] == "inch"
    assert B.resolve_units("cm", 0.8) == ("cm", 0.01, False)
    with pytest.raises(DataError, match="unknown units"):
        B.resolve_units("furlong", 1.0)


def test_units_from_a_header_comment():
    text = humanoid().replace("HIERARCHY", "# exported by a tool, units: inch\nHIERARCHY", 1)
    bvh = B.parse_bvh(text)
    assert B.header_units(bvh) == "inch"
    joints, info = B.bvh_to_joints(bvh, B.resolve_mapping(bvh))
    assert info["units"] == "inch" and not info["units_guessed"]
    assert any("header" in w for w in info["warnings"])


def test_z_up_file_is_turned_to_y_up():
    text = humanoid()
    bvh = B.parse_bvh(text)
    m = B.resolve_mapping(bvh)
    y_up, _ = B.bvh_to_joints(bvh, m, units="cm", positions="replace")
    # The same body with Z up: rotate the root by +90 degrees about X (Y -> Z).
    z_bvh = B.parse_bvh(text)
    z_bvh.motion[:, 0:3] = z_bvh.motion[:, 0:3] @ elemental("X", np.array(90.0)).T
    z_bvh.motion[:, 4] = 90.0  # root Xrotation (channels ZXY: Z at 3, X at 4)
    z_joints, info = B.bvh_to_joints(z_bvh, m, units="cm", positions="replace")
    assert info["up_axis"] == "+z"
    np.testing.assert_allclose(z_joints, y_up, atol=1e-5)


# ---------------------------------------------------------------------------------------------
# Real samples
# ---------------------------------------------------------------------------------------------

FAMILIES = {"131": ("cmu", "cmu"), "01": ("cmu_mb", "cmu"), "iclone": ("iclone", "cm")}


def test_all_samples_parse_and_map(bvh_samples):
    files = sorted(bvh_samples.glob("*.bvh"))
    assert len(files) >= 12
    for f in files:
        bvh = B.read_bvh(f)
        m = B.resolve_mapping(bvh)
        family, unit = FAMILIES[f.stem.split("_")[0]]
        assert m.skeleton == family, f.name
        name, scale, _ = B.resolve_units("auto", B.leg_length(m.apply(B.rest_positions(bvh))))
        assert name == unit, f.name
        assert bvh.fps in (60.0, 120.0)
        # The name heuristic alone finds the same limb joints as the built-in map.
        h = B.resolve_mapping(bvh, skeleton="heuristic").report()
        for target in B.LIMB_JOINTS:
            assert h[target]["source"] == m.report()[target]["source"], (f.name, target)


@pytest.fixture(scope="module")
def imported(bvh_samples):
    return {name: B.import_bvh(bvh_samples / f"{name}.bvh") for name in WALKS}


@pytest.mark.parametrize("name", WALKS)
def test_real_walks_import_plausibly(imported, name):
    r = imported[name]
    nj, feats = r.new_joints, r.features
    assert feats.shape == (nj.shape[0], codec.FEATURE_DIM) and nj.shape[0] == r.joints.shape[0] - 1
    lengths = np.asarray(kin.bone_lengths(nj))[:, 1:]
    np.testing.assert_allclose(
        lengths, np.broadcast_to(topo.TARGET_BONE_LENGTHS[1:], lengths.shape), atol=2e-5
    )
    assert r.report["bone_length_error_m"] < 2e-5
    assert 0.75 < np.median(nj[:, 0, 1]) < 1.05  # pelvis height
    lowest = nj[..., 1].argmin(axis=1)
    assert np.isin(lowest, topo.FOOT_JOINTS).mean() > 0.95  # a foot touches down, not a hand
    assert np.median(nj[..., 1].min(axis=1)) < 0.06  # feet near the floor
    assert nj[..., 1].min() >= -1e-5
    contacts = feats[:, codec.LAYOUT.foot_contact]
    assert contacts[:, :2].max(axis=1).mean() > 0.3 and contacts[:, 2:].max(axis=1).mean() > 0.3
    idx = topo.JOINT_INDEX
    assert nj[0, idx["left_hip"], 0] > nj[0, idx["right_hip"], 0]  # left is +X
    assert nj[-1, 0, 2] - nj[0, 0, 2] > 1.0  # walks forward, toward +Z
    assert not any("mirrored" in w for w in r.report["warnings"])


@pytest.mark.parametrize("name", WALKS)
def test_real_walks_round_trip_through_the_codec(imported, name):
    r = imported[name]
    np.testing.assert_array_equal(np.asarray(codec.decode(r.features)), r.new_joints)
    restored = np.asarray(codec.restore_dropped_frame(r.new_joints, r.features))
    again, again_joints = B.humanml3d_features(restored)  # the padded codec call: no new compile
    np.testing.assert_allclose(again, r.features, atol=2e-5)
    np.testing.assert_allclose(again_joints, r.new_joints, atol=2e-5)


def test_import_report_fields(imported):
    rep = imported["131_01"].report
    assert rep["skeleton"] == "cmu" and rep["units"] == "cmu" and rep["up_axis"] == "+y"
    assert rep["source_frames"] == 994 and rep["fps_used"] == 120.0 and rep["frames"] == 166
    assert (
        rep["mapping"]["left_collar"]["placed"]
        and rep["mapping"]["left_elbow"]["source"] == "LeftElbow"
    )
    assert any("left_collar placed" in w for w in rep["warnings"])
    assert 0.75 < rep["leg_length_m"] < 0.9
    ic = imported["iclone_02_01"].report
    assert ic["units"] == "cm" and ic["mapping"]["left_knee"]["source"] == "CC_Base_L_Calf"


# ---------------------------------------------------------------------------------------------
# Export
# ---------------------------------------------------------------------------------------------


def reimport(text: str) -> np.ndarray:
    bvh = B.parse_bvh(text, "exported.bvh")
    joints, info = B.bvh_to_joints(bvh, B.resolve_mapping(bvh))
    assert info["units"] in ("m", "cm") and info["up_axis"] == "+y"
    return joints


def turned(joints: np.ndarray, turns: float = 1.0) -> np.ndarray:
    """Rotate frame t about the vertical through the first root by turns * 360 t / (T-1) deg."""
    yaw = np.linspace(0.0, 360.0 * turns, joints.shape[0])
    centre = joints[0, 0] * [1, 0, 1]
    return np.einsum("tij,tkj->tki", elemental("Y", yaw), joints - centre) + centre


def test_swing_ik_rebuilds_joints_with_library_fk(humanml3d_samples):
    j = layout.load_joints(humanml3d_samples, "000000")

    @jax.jit
    def ik_fk(joints):
        local = rot.quat_to_matrix(kin.swing_inverse_kinematics(joints, B.root_frame(joints)))
        return kin.forward_kinematics_matrices(
            local, joints[:, 0], topo.TARGET_OFFSETS, topo.PARENTS, topo.PARENTS
        )

    fk = ik_fk(jax.numpy.asarray(j))
    np.testing.assert_allclose(np.asarray(fk), j, atol=1e-5)


def test_export_reimports_within_1mm_and_survives_a_full_turn(humanml3d_samples):
    j = layout.load_joints(humanml3d_samples, "000000")  # target skeleton, 116 frames
    text = B.export_bvh(j)
    assert np.abs(reimport(text) - j).max() < 1e-3
    spin = turned(j)
    spin_text = B.export_bvh(spin)
    assert np.abs(reimport(spin_text) - spin).max() < 1e-3
    plain, spun = B.parse_bvh(text).motion, B.parse_bvh(spin_text).motion
    # Every joint channel is unchanged by the turn: rotations follow the body, nothing flips.
    np.testing.assert_allclose(spun[:, 6:], plain[:, 6:], atol=2e-3)
    # Root channels: X Y Z positions, then Yrotation (yaw first): the turn adds exactly to the yaw.
    np.testing.assert_allclose(spun[:, 3] - plain[:, 3], np.linspace(0.0, 360.0, len(j)), atol=1e-2)
    np.testing.assert_allclose(spun[:, 4:6], plain[:, 4:6], atol=2e-3)


def test_export_static_pose_turning_twice(humanml3d_samples):
    pose = layout.load_joints(humanml3d_samples, "012314")[:1]
    spin = turned(np.repeat(pose, 120, axis=0), turns=2.0)
    motion = B.parse_bvh(B.export_bvh(spin)).motion
    assert np.abs(np.diff(motion[:, 6:], axis=0)).max() < 1e-3  # joints do not move
    steps = np.diff(motion[:, 3])
    np.testing.assert_allclose(steps, 720.0 / 119, atol=0.05)  # yaw turns smoothly, 720 degrees
    assert np.abs(reimport(B.export_bvh(spin, units="cm")) - spin).max() < 1e-3


def test_export_from_features_and_bad_shapes(humanml3d_samples):
    feats = layout.load_features(humanml3d_samples, "012314")
    joints = np.asarray(codec.decode(feats))
    assert np.abs(reimport(B.export_bvh(feats)) - joints).max() < 1e-3
    for bad in (
        np.zeros((5, 21, 3)),
        np.zeros((5, 262)),
        np.full((3, 22, 3), np.nan),
        np.zeros((0, 22, 3)),
    ):
        with pytest.raises(DataError):
            B.export_bvh(bad, where="bad.npy")


def test_continuous_euler_removes_branch_and_wrap_jumps():
    true = np.stack(
        [np.linspace(0, 400, 60), np.linspace(-80, 120, 60), np.linspace(10, -300, 60)], 1
    )
    q = rot.euler_to_quat(jax.numpy.asarray(np.deg2rad(true), jax.numpy.float32), "zxy")
    raw = np.asarray(rot.quat_to_euler(q, "zxy"), np.float64)
    fixed = np.rad2deg(B.continuous_euler(raw))
    assert np.abs(np.diff(np.rad2deg(raw), axis=0)).max() > 90  # the raw angles do jump
    assert np.abs(np.diff(fixed, axis=0)).max() < 12
    np.testing.assert_allclose(fixed - fixed[0] + true[0], true, atol=1e-2)


# ---------------------------------------------------------------------------------------------
# Command line
# ---------------------------------------------------------------------------------------------


def test_import_stage_fails_when_no_file_imports(tmp_path):
    (tmp_path / "broken.bvh").write_text("HIERARCHY\nROOT x\n{\n")
    with pytest.raises(DataError, match="no clip imported .1 failed.*broken.bvh"):
        bvh_import.import_bvh_files([tmp_path], tmp_path / "ds", progress=False)
    report = json.loads((tmp_path / "ds" / "report.json").read_text())  # the reason is on record
    assert report["clips"] == {} and "no MOTION" in report["failed"][str(tmp_path / "broken.bvh")]
    assert not (tmp_path / "ds" / "all.txt").exists()


def test_cli_import_and_export(tmp_path, bvh_samples, capsys):
    src = tmp_path / "in"
    src.mkdir()
    for name in ("iclone_02_01", "iclone_07_12"):
        shutil.copy(bvh_samples / f"{name}.bvh", src)
    (src / "broken.bvh").write_text("HIERARCHY\nROOT x\n{\n")
    # A hierarchy deeper than Python's recursion limit stopped the whole folder (RecursionError),
    # and 'Frame Time: 1000' asked the resampler for millions of frames: both now fail alone.
    deep = ["HIERARCHY", "ROOT j0", "{", "OFFSET 0 0 0", "CHANNELS 3 Xposition Yposition Zposition"]
    for i in range(1, 1500):
        deep += [f"JOINT j{i}", "{", "OFFSET 0 1 0", "CHANNELS 1 Zrotation"]
    deep += ["End Site", "{", "OFFSET 0 1 0", "}"] + ["}"] * 1500
    deep += ["MOTION", "Frames: 1", "Frame Time: 0.05", " ".join(["0"] * 1502)]
    (src / "deep.bvh").write_text("\n".join(deep) + "\n")
    head, motion = (bvh_samples / "iclone_07_12.bvh").read_text().split("MOTION", 1)
    rows = motion.strip().splitlines()[2:]
    (src / "slow.bvh").write_text(
        head + "MOTION\nFrames: 132\nFrame Time: 1000\n" + "\n".join(rows) + "\n"
    )
    caps = tmp_path / "caps.txt"
    caps.write_text(
        "iclone_02_01\ta person walks forward\niclone_02_01\tsomeone walks\nother\tunused\n"
    )
    out = tmp_path / "ds"
    status = main(
        [
            "import-bvh",
            str(src),
            "--out",
            str(out),
            "--group",
            "cmu_walk",
            "--captions",
            str(caps),
            "--split",
            "test",
            "--max-frames",
            "57",  # iclone_02_01's frames at 20 fps: a limit is inclusive
        ]
    )
    assert status == 1  # the broken files are reported, the others imported
    assert layout.read_split(out, "test") == ["iclone_02_01", "iclone_07_12"]
    assert layout.read_groups(out) == {"iclone_02_01": "cmu_walk", "iclone_07_12": "cmu_walk"}
    res = layout.load_split(out, "test", joints=True)
    assert not res.problems and [c.num_frames for c in res.clips] == [56, 43]
    assert [c.text for c in layout.read_captions(out / "texts" / "iclone_02_01.txt")] == [
        "a person walks forward",
        "someone walks",
    ]
    assert not (out / "texts" / "iclone_07_12.txt").exists()
    assert np.load(out / "joints" / "iclone_02_01.npy").shape == (57, 22, 3)
    report = json.loads((out / "report.json").read_text())
    failed = report["failed"]
    assert set(report["clips"]) == {"iclone_02_01", "iclone_07_12"} and len(failed) == 3
    assert (
        "hierarchy depth is 101, more than the limit max_depth = 100"
        in failed[str(src / "deep.bvh")]
    )
    assert "is 2620001, more than the limit max_frames = 57" in failed[str(src / "slow.bvh")]
    assert report["clips"]["iclone_02_01"]["mapping"]["head"]["source"] == "CC_Base_Head"
    assert report["last_run"]["captions_without_clip"] == ["other"]
    md = (out / "report.md").read_text()
    assert "| left_elbow | CC_Base_L_Forearm |" in md
    assert all(f"{name}.bvh: " in md for name in ("broken", "deep", "slow"))
    assert not list(out.rglob(".*.tmp"))
    bvh_out = tmp_path / "back.bvh"
    assert main(["export-bvh", str(out / "new_joints" / "iclone_02_01.npy"), str(bvh_out)]) == 0
    back = reimport(bvh_out.read_text())
    assert np.abs(back - res.clips[0].joints).max() < 1e-3
    assert (
        main(
            [
                "export-bvh",
                str(out / "new_joint_vecs" / "iclone_02_01.npy"),
                str(tmp_path / "f.bvh"),
            ]
        )
        == 0
    )
    np.save(tmp_path / "bad.npy", np.zeros((4, 21, 3)))
    assert main(["export-bvh", str(tmp_path / "bad.npy"), str(tmp_path / "x.bvh")]) == 2
    assert "expected" in capsys.readouterr().err
