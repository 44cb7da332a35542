"""BVH motion capture in and out of the HumanML3D layout (docs/data_io.md).

`format`: the text format; `motion`: channels, resampling, joint positions; `mapping`: the 22
target joints; `units`: units and up axis; `convert`: import; `export`: joints -> BVH.
"""

from bmocap_jax.data.bvh.convert import (
    BvhImport,
    bucket_frames,
    bvh_to_joints,
    humanml3d_features,
    import_bvh,
    load_joints_any,
)
from bmocap_jax.data.bvh.export import (
    continuous_euler,
    export_bvh,
    export_bvh_file,
    load_motion,
    root_frame,
)
from bmocap_jax.data.bvh.format import (
    AXIS_LETTERS,
    Bvh,
    BvhJoint,
    format_bvh,
    parse_bvh,
    read_bvh,
    write_bvh,
)
from bmocap_jax.data.bvh.mapping import (
    BUILTIN_MAPS,
    LIMB_JOINTS,
    JointMapping,
    JointSource,
    detect_skeleton,
    load_joint_map,
    resolve_mapping,
)
from bmocap_jax.data.bvh.motion import (
    TARGET_FPS,
    bucket,
    bvh_positions,
    joint_positions,
    local_rotations,
    local_translations,
    position_mode,
    resample,
    resample_times,
    rest_positions,
)
from bmocap_jax.data.bvh.units import (
    TYPICAL_LEG_M,
    UNITS,
    UP_AXES,
    detect_up,
    facing_warning,
    header_units,
    leg_length,
    resolve_units,
    up_matrix,
)

__all__ = [
    "AXIS_LETTERS",
    "BUILTIN_MAPS",
    "Bvh",
    "BvhImport",
    "BvhJoint",
    "JointMapping",
    "JointSource",
    "LIMB_JOINTS",
    "TARGET_FPS",
    "TYPICAL_LEG_M",
    "UNITS",
    "UP_AXES",
    "bucket",
    "bucket_frames",
    "bvh_positions",
    "bvh_to_joints",
    "continuous_euler",
    "detect_skeleton",
    "detect_up",
    "export_bvh",
    "export_bvh_file",
    "facing_warning",
    "format_bvh",
    "header_units",
    "humanml3d_features",
    "import_bvh",
    "joint_positions",
    "leg_length",
    "load_joint_map",
    "load_joints_any",
    "load_motion",
    "local_rotations",
    "local_translations",
    "parse_bvh",
    "position_mode",
    "read_bvh",
    "resample",
    "resample_times",
    "resolve_mapping",
    "resolve_units",
    "rest_positions",
    "root_frame",
    "up_matrix",
    "write_bvh",
]
