"""The HumanML3D 22-joint skeleton (the first 22 SMPL joints), as plain constants.

Y is up and lengths are metres. After HumanML3D processing a clip faces +Z at frame 0 and the
character's left side is +X. The target bone lengths are those shared by every released
`new_joints` file (the frame-0 skeleton of clip 000021), measured on the released samples.
"""

from __future__ import annotations

import numpy as np

JOINT_NAMES: tuple[str, ...] = (
    "pelvis",
    "left_hip",
    "right_hip",
    "spine1",
    "left_knee",
    "right_knee",
    "spine2",
    "left_ankle",
    "right_ankle",
    "spine3",
    "left_foot",
    "right_foot",
    "neck",
    "left_collar",
    "right_collar",
    "head",
    "left_shoulder",
    "right_shoulder",
    "left_elbow",
    "right_elbow",
    "left_wrist",
    "right_wrist",
)
NUM_JOINTS = len(JOINT_NAMES)
JOINT_INDEX: dict[str, int] = {name: i for i, name in enumerate(JOINT_NAMES)}

PARENTS: tuple[int, ...] = (
    -1,
    0,
    0,
    0,
    1,
    2,
    3,
    4,
    5,
    6,
    7,
    8,
    9,
    9,
    9,
    12,
    13,
    14,
    16,
    17,
    18,
    19,
)

# Kinematic chains in the order the reference IK/FK loops visit them.
KINEMATIC_CHAINS: tuple[tuple[int, ...], ...] = (
    (0, 2, 5, 8, 11),  # right leg
    (0, 1, 4, 7, 10),  # left leg
    (0, 3, 6, 9, 12, 15),  # spine and head
    (9, 14, 17, 19, 21),  # right arm
    (9, 13, 16, 18, 20),  # left arm
)

# IK rest directions (unit axis vectors, not a T-pose): arms hang down, head and feet point +Z.
RAW_OFFSETS = np.array(
    [
        [0, 0, 0],
        [1, 0, 0],
        [-1, 0, 0],
        [0, 1, 0],
        [0, -1, 0],
        [0, -1, 0],
        [0, 1, 0],
        [0, -1, 0],
        [0, -1, 0],
        [0, 1, 0],
        [0, 0, 1],
        [0, 0, 1],
        [0, 1, 0],
        [1, 0, 0],
        [-1, 0, 0],
        [0, 0, 1],
        [0, -1, 0],
        [0, -1, 0],
        [0, -1, 0],
        [0, -1, 0],
        [0, -1, 0],
        [0, -1, 0],
    ],
    dtype=np.float32,
)

# Length of the bone from PARENTS[j] to j, metres (index 0 unused).
TARGET_BONE_LENGTHS = np.array(
    [
        0.0,
        0.103074,
        0.109883,
        0.131568,
        0.393623,
        0.390188,
        0.143190,
        0.432433,
        0.425643,
        0.057365,
        0.143382,
        0.149419,
        0.219360,
        0.137487,
        0.143383,
        0.103039,
        0.131614,
        0.122984,
        0.256840,
        0.263092,
        0.266012,
        0.269876,
    ],
    dtype=np.float32,
)
TARGET_OFFSETS = RAW_OFFSETS * TARGET_BONE_LENGTHS[:, None]

# Face joints in the order the notebook passes them: right hip, left hip, right shoulder,
# left shoulder.
FACE_JOINTS: tuple[int, int, int, int] = (2, 1, 17, 16)
LEFT_FOOT_JOINTS: tuple[int, int] = (7, 10)  # left ankle, left foot
RIGHT_FOOT_JOINTS: tuple[int, int] = (8, 11)  # right ankle, right foot
FOOT_JOINTS: tuple[int, ...] = LEFT_FOOT_JOINTS + RIGHT_FOOT_JOINTS
# Bones (named by their child joint) whose lengths give the leg length used to scale a clip.
LEG_LENGTH_BONES: tuple[int, int] = (5, 8)
FOOT_CONTACT_THRESHOLD = 0.002  # compared with the squared displacement per frame (m^2)
FPS = 20

LEFT_JOINTS: tuple[int, ...] = (1, 4, 7, 10, 13, 16, 18, 20)
RIGHT_JOINTS: tuple[int, ...] = (2, 5, 8, 11, 14, 17, 19, 21)


def mirror_joint_permutation() -> np.ndarray:
    """Index map that swaps every left joint with its right partner."""
    perm = np.arange(NUM_JOINTS)
    perm[list(LEFT_JOINTS)] = RIGHT_JOINTS
    perm[list(RIGHT_JOINTS)] = LEFT_JOINTS
    return perm


# The 21 bones, each named by its child joint (parent -> child).
BONES: tuple[tuple[int, int], ...] = tuple((PARENTS[j], j) for j in range(1, NUM_JOINTS))


def bone_name(child: int) -> str:
    """'left_elbow->left_wrist' style name of the bone ending at `child`."""
    return f"{JOINT_NAMES[PARENTS[child]]}->{JOINT_NAMES[child]}"


def rotation_parents(hierarchical: bool) -> tuple[int, ...]:
    """For each joint, the joint whose accumulated rotation its local rotation is relative to.

    The reference IK/FK start every chain from the root rotation, so the first joint of a chain
    that begins at spine3 (the collars) is relative to the root, not to spine3
    (`hierarchical=False`, the released data). `hierarchical=True` uses the true parent.
    """
    if hierarchical:
        return PARENTS
    frame = list(PARENTS)
    for chain in KINEMATIC_CHAINS:
        frame[chain[1]] = 0
    return tuple(frame)


assert all(PARENTS[j] < j for j in range(1, NUM_JOINTS))
