"""Which source joints of a BVH hierarchy become the 22 HumanML3D joints.

A user JSON map, else a built-in map (CMU, CMU MotionBuilder, iClone, HumanML3D names), else a
name heuristic checked against the hierarchy; missing spine/neck/collar joints are placed on the
source chain. See docs/data_io.md, "The joint map and its report".
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import re
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from bmocap_jax.data.bvh.format import Bvh
from bmocap_jax.data.bvh.motion import rest_positions
from bmocap_jax.errors import DataError
from bmocap_jax.skeleton import topology as topo

LIMB_JOINTS = tuple(
    f"{side}_{part}"
    for part in ("hip", "knee", "ankle", "foot", "shoulder", "elbow", "wrist")
    for side in ("left", "right")
)

# Built-in maps: target joint -> source joint name, or ("between", A, B, t): A + t (B - A).
BUILTIN_MAPS: dict[str, dict[str, object]] = {
    # CMU BVH conversion (e.g. the 131_* files): zero-length LHipJoint/lowerback/lowerneck/Collar.
    "cmu": {
        "pelvis": "Hips",
        "left_hip": "LeftHip",
        "right_hip": "RightHip",
        "left_knee": "LeftKnee",
        "right_knee": "RightKnee",
        "left_ankle": "LeftAnkle",
        "right_ankle": "RightAnkle",
        "left_foot": "LeftToe",
        "right_foot": "RightToe",
        "spine1": "Chest",
        "spine2": ("between", "Chest", "Chest2", 0.65),
        "spine3": "Chest2",
        "neck": "Neck",
        "head": "Head",
        "left_collar": ("between", "Chest2", "LeftShoulder", 0.5),
        "right_collar": ("between", "Chest2", "RightShoulder", 0.5),
        "left_shoulder": "LeftShoulder",
        "right_shoulder": "RightShoulder",
        "left_elbow": "LeftElbow",
        "right_elbow": "RightElbow",
        "left_wrist": "LeftWrist",
        "right_wrist": "RightWrist",
    },
    # The MotionBuilder-friendly CMU BVH naming (e.g. 01_01.bvh): Spine/Spine1, Neck/Neck1.
    "cmu_mb": {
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
        "spine2": ("between", "Spine", "Spine1", 0.65),
        "spine3": "Spine1",
        "neck": "Neck1",
        "head": "Head",
        "left_collar": ("between", "Spine1", "LeftArm", 0.5),
        "right_collar": ("between", "Spine1", "RightArm", 0.5),
        "left_shoulder": "LeftArm",
        "right_shoulder": "RightArm",
        "left_elbow": "LeftForeArm",
        "right_elbow": "RightForeArm",
        "left_wrist": "LeftHand",
        "right_wrist": "RightHand",
    },
    # iClone / Character Creator (CC_Base_*): twist, share, finger and face bones are ignored.
    "iclone": {
        "pelvis": "CC_Base_Pelvis",
        "left_hip": "CC_Base_L_Thigh",
        "right_hip": "CC_Base_R_Thigh",
        "left_knee": "CC_Base_L_Calf",
        "right_knee": "CC_Base_R_Calf",
        "left_ankle": "CC_Base_L_Foot",
        "right_ankle": "CC_Base_R_Foot",
        "left_foot": "CC_Base_L_ToeBase",
        "right_foot": "CC_Base_R_ToeBase",
        "spine1": "CC_Base_Spine01",
        "spine2": ("between", "CC_Base_Spine01", "CC_Base_Spine02", 0.65),
        "spine3": "CC_Base_Spine02",
        "neck": "CC_Base_NeckTwist01",
        "head": "CC_Base_Head",
        "left_collar": "CC_Base_L_Clavicle",
        "right_collar": "CC_Base_R_Clavicle",
        "left_shoulder": "CC_Base_L_Upperarm",
        "right_shoulder": "CC_Base_R_Upperarm",
        "left_elbow": "CC_Base_L_Forearm",
        "right_elbow": "CC_Base_R_Forearm",
        "left_wrist": "CC_Base_L_Hand",
        "right_wrist": "CC_Base_R_Hand",
    },
    # What `export_bvh` writes: the HumanML3D joint names themselves.
    "humanml3d": {name: name for name in topo.JOINT_NAMES},
}


@dataclasses.dataclass(frozen=True)
class JointSource:
    """Where a target joint comes from: a weighted sum of source joints (weights sum to 1)."""

    terms: tuple[tuple[int, float], ...]
    how: str  # "map", "builtin:<name>", "heuristic", "structure", "placed"

    @staticmethod
    def single(j: int, how: str) -> JointSource:
        return JointSource(((j, 1.0),), how)

    @staticmethod
    def mix(a: JointSource, b: JointSource, t: float, how: str = "placed") -> JointSource:
        """(1 - t) a + t b."""
        w: dict[int, float] = {}
        for src, scale in ((a, 1.0 - t), (b, t)):
            for j, v in src.terms:
                w[j] = w.get(j, 0.0) + scale * v
        return JointSource(tuple((j, v) for j, v in w.items() if abs(v) > 1e-12), how)

    @property
    def joint(self) -> int:
        """The source joint with the largest weight (the joint itself when not placed)."""
        return max(self.terms, key=lambda jv: jv[1])[0]

    @property
    def placed(self) -> bool:
        return len(self.terms) > 1

    def apply(self, positions: np.ndarray) -> np.ndarray:
        out = 0.0
        for j, w in self.terms:
            out = out + w * positions[..., j, :]
        return out

    def describe(self, names: Sequence[str]) -> str:
        if len(self.terms) == 1:
            return names[self.terms[0][0]]
        if len(self.terms) == 2:
            (a, wa), (b, wb) = self.terms
            return f"{wb:.2f} of the way {names[a]} -> {names[b]}"
        return " + ".join(f"{w:.2f} {names[j]}" for j, w in self.terms)


@dataclasses.dataclass(frozen=True)
class JointMapping:
    """The 22 target joints' sources in a BVH hierarchy."""

    sources: tuple[JointSource, ...]
    skeleton: str
    names: tuple[str, ...]
    notes: tuple[str, ...] = ()

    def apply(self, positions: np.ndarray) -> np.ndarray:
        """(..., J_source, 3) -> (..., 22, 3)."""
        return np.stack([s.apply(positions) for s in self.sources], axis=-2)

    def report(self) -> dict[str, dict[str, object]]:
        """{target joint: {"source": description, "how": how, "placed": bool}}, HumanML3D order."""
        return {
            target: {"source": src.describe(self.names), "how": src.how, "placed": src.placed}
            for target, src in zip(topo.JOINT_NAMES, self.sources)
        }


_CAMEL = re.compile(r"[A-Z]+(?=[A-Z][a-z])|[A-Z]?[a-z]+|[A-Z]+|\d+")
# Name tokens that say nothing about the body part (rig prefixes), and tokens of bones that are
# never one of the 22 joints (twist/helper bones, fingers, toes, face, props).
_PREFIX_TOKENS = frozenset("cc base bip bip01 mixamorig def org mch rig jnt bone b j sk rl".split())
_EXCLUDE = frozenset(
    """twist share roll nub end dummy ik pole helper adjust correct breast rib thumb index middle
    mid ring pinky finger fingers bigtoe pinkytoe ringtoe midtoe indextoe eye jaw tongue teeth
    facial upperjaw hair prop weapon tail""".split()
)
_LIMB_KEYWORDS = {
    "hip": ("upleg", "upperleg", "thigh", "hip", "femur"),
    "knee": ("leg", "lowerleg", "knee", "calf", "shin", "loleg", "tibia"),
    "ankle": ("foot", "ankle"),
    "foot": ("toebase", "toe", "toes", "ball", "toe0"),
    "collar": ("collar", "clavicle", "shoulder"),
    "shoulder": ("upperarm", "arm", "shldr", "uparm", "humerus", "shoulder"),
    "elbow": ("forearm", "lowerarm", "elbow", "loarm", "radius"),
    "wrist": ("hand", "wrist"),
}


def _name_tokens(name: str) -> list[str]:
    name = name.split(":")[-1]
    tokens = []
    for part in re.split(r"[^A-Za-z0-9]+", name):
        tokens += [t.lower() for t in _CAMEL.findall(part)]
    return tokens


def _classify(name: str) -> tuple[str | None, str, list[str]]:
    """(side 'left'/'right'/None, part string, tokens) of a joint name."""
    tokens = _name_tokens(name)
    side = None
    rest = []
    for tok in tokens:
        if tok in ("left", "l") and side is None:
            side = "left"
        elif tok in ("right", "r") and side is None:
            side = "right"
        elif tok not in _PREFIX_TOKENS:
            rest.append(tok)
    if side is None and rest:  # 'lefthand', 'rightfoot' style (one lower-case token)
        for prefix, s in (("left", "left"), ("right", "right")):
            if rest[0].startswith(prefix) and len(rest[0]) > len(prefix):
                side, rest[0] = s, rest[0][len(prefix) :]
    return side, "".join(t for t in rest if not t.isdigit()), tokens


class _Tree:
    """Ancestry helpers over a BVH hierarchy."""

    def __init__(self, bvh: Bvh):
        self.bvh = bvh
        self.parents = bvh.parents
        self.rest = rest_positions(bvh)

    def ancestors(self, j: int) -> list[int]:
        out = []
        while j >= 0:
            out.append(j)
            j = self.parents[j]
        return out  # j, parent, ..., root

    def is_ancestor(self, a: int, b: int) -> bool:
        return a in self.ancestors(b)

    def lca(self, a: int, b: int) -> int:
        anc = set(self.ancestors(a))
        for j in self.ancestors(b):
            if j in anc:
                return j
        return 0

    def path(self, a: int, b: int) -> list[int]:
        """Nodes from a to b through their common ancestor, both ends included."""
        c = self.lca(a, b)
        up = self.ancestors(a)
        up = up[: up.index(c) + 1]
        down = self.ancestors(b)
        down = down[: down.index(c)]
        return up + down[::-1]

    def distinct(self, nodes: Sequence[int], eps: float) -> list[int]:
        """Drop nodes at the same rest position as the previous kept one."""
        out: list[int] = []
        for n in nodes:
            if not out or np.linalg.norm(self.rest[n] - self.rest[out[-1]]) > eps:
                out.append(n)
        return out


def _limb_candidates(bvh: Bvh) -> dict[tuple[str, str], list[tuple[int, int]]]:
    """{(side, part): [(priority, joint index), ...]} from joint names."""
    found: dict[tuple[str, str], list[tuple[int, int]]] = {}
    for j, joint in enumerate(bvh.joints):
        if joint.end_site:
            continue
        side, part, tokens = _classify(joint.name)
        if (
            side is None
            or any(t in _EXCLUDE for t in tokens)
            or any(x in part for x in ("twist", "share"))
        ):
            continue
        for target, keywords in _LIMB_KEYWORDS.items():
            if part in keywords:
                found.setdefault((side, target), []).append((keywords.index(part), j))
    return found


def _pick(cands: list[tuple[int, int]], tree: _Tree, exclude: set[int] = frozenset()) -> int | None:
    cands = [c for c in cands if c[1] not in exclude]
    if not cands:
        return None
    return min(cands, key=lambda c: (c[0], len(tree.ancestors(c[1]))))[1]


_ARM_PARTS = ("upperarm", "arm", "shldr", "uparm", "humerus")
_LIMB_CHAINS = (("hip", "knee", "ankle", "foot"), ("collar", "shoulder", "elbow", "wrist"))


def _heuristic_limbs(bvh: Bvh, tree: _Tree) -> dict[str, int]:
    """Limb and collar joints found by name, checked against the hierarchy.

    'Shoulder' is ambiguous: with a Collar/Clavicle joint it is the upper arm (CMU), with an
    Arm/UpperArm joint it is the collar (MotionBuilder/Mixamo naming).
    """
    cands = _limb_candidates(bvh)
    out: dict[str, int] = {}
    for side in ("left", "right"):
        get = lambda part, side=side: cands.get((side, part), [])
        part_of = lambda c: _classify(bvh.names[c[1]])[1]
        collars = [c for c in get("collar") if part_of(c) in ("collar", "clavicle")]
        arms = [c for c in get("shoulder") if part_of(c) in _ARM_PARTS]
        shoulders = [c for c in get("shoulder") if part_of(c) == "shoulder"]
        if collars:
            collar, shoulder = _pick(collars, tree), _pick(arms or shoulders, tree)
        elif arms:
            collar, shoulder = _pick(shoulders, tree), _pick(arms, tree)
        else:
            collar, shoulder = None, _pick(shoulders, tree)
        picks = {
            part: _pick(get(part), tree)
            for part in ("hip", "knee", "ankle", "foot", "elbow", "wrist")
        }
        picks.update(collar=collar, shoulder=shoulder)
        if picks["foot"] is None and picks["ankle"] is not None:
            ends = [
                j for j, jt in enumerate(bvh.joints) if jt.end_site and jt.parent == picks["ankle"]
            ]
            picks["foot"] = ends[0] if ends else None
        for part, j in picks.items():
            if j is not None:
                out[f"{side}_{part}"] = j
    return out


def _check_chains(bvh: Bvh, tree: _Tree, chosen: dict[str, JointSource]) -> None:
    """Each limb joint must lie below the previous one of its chain in the source hierarchy."""
    for side in ("left", "right"):
        for chain in _LIMB_CHAINS:
            names = [
                f"{side}_{p}"
                for p in chain
                if f"{side}_{p}" in chosen and not chosen[f"{side}_{p}"].placed
            ]
            for upper, lower in zip(names, names[1:]):
                a, b = chosen[upper].joint, chosen[lower].joint
                if not tree.is_ancestor(a, b):
                    raise DataError(
                        f"{bvh.source}: {lower} -> {bvh.names[b]} is not below "
                        f"{upper} -> {bvh.names[a]} in the hierarchy; "
                        "give a joint map (--map MAP.json)"
                    )


def _parse_entry(entry: object, bvh: Bvh, target: str, where: str, how: str) -> JointSource:
    if isinstance(entry, str):
        if entry not in bvh.names:
            raise DataError(
                f"{where}: {target} maps to {entry!r}, which is not a joint of {bvh.source}"
            )
        return JointSource.single(bvh.names.index(entry), how)
    if isinstance(entry, Mapping):
        between = entry.get("between")
        if not isinstance(between, (list, tuple)) or len(between) != 2:
            raise DataError(f"{where}: {target}: 'between' needs two joint names, got {between!r}")
        entry = ("between", between[0], between[1], entry.get("t", 0.5))
    if isinstance(entry, (list, tuple)) and len(entry) == 4 and entry[0] == "between":
        _, a, b, t = entry
        try:
            t = float(t)
        except (TypeError, ValueError):
            raise DataError(f"{where}: {target}: 't' must be a number, got {t!r}") from None
        return JointSource.mix(
            _parse_entry(a, bvh, target, where, how),
            _parse_entry(b, bvh, target, where, how),
            t,
            how,
        )
    raise DataError(
        f'{where}: {target}: expected a joint name or {{"between": [A, B], "t": x}}, got {entry!r}'
    )


def load_joint_map(path: str | Path) -> dict[str, object]:
    """Read a JSON joint map {target joint: source name | {"between": [A, B], "t": x}}."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: joint map file not found")
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise DataError(f"{path}: not valid JSON ({exc})") from None
    if not isinstance(data, dict):
        raise DataError(f"{path}: expected a JSON object {{target joint: source joint}}")
    return {k: v for k, v in data.items() if not k.startswith("_")}


def _builtin_names(mapping: Mapping[str, object]) -> set[str]:
    needed: set[str] = set()
    for entry in mapping.values():
        needed |= {entry} if isinstance(entry, str) else set(entry[1:3])
    return needed


def detect_skeleton(bvh: Bvh) -> str | None:
    """The built-in map whose joint names all exist in the file, or None."""
    names = set(bvh.names)
    for family, mapping in BUILTIN_MAPS.items():
        if _builtin_names(mapping) <= names:
            return family
    return None


def resolve_mapping(
    bvh: Bvh, joint_map: Mapping[str, object] | str | Path | None = None, skeleton: str = "auto"
) -> JointMapping:
    """Pick a source for each of the 22 target joints.

    Order: the user's `joint_map` (JSON path or dict; may be partial), else a built-in map when
    every name it needs exists (`skeleton` = 'auto' or a BUILTIN_MAPS key; 'heuristic' skips
    them), then names and the hierarchy for whatever is left. Spine, neck and collar joints the
    source lacks (or has at the same place as their parent) are placed along the source chain;
    a limb joint that cannot be found raises DataError naming it.
    """
    where = bvh.source
    if isinstance(joint_map, (str, Path)):
        where = str(joint_map)
        joint_map = load_joint_map(joint_map)
    tree = _Tree(bvh)
    eps = 1e-4 * max(float(np.ptp(tree.rest, axis=0).max()), 1e-9)
    chosen: dict[str, JointSource] = {}
    notes: list[str] = []
    family = "heuristic"
    if joint_map:
        unknown = sorted(set(joint_map) - set(topo.JOINT_NAMES))
        if unknown:
            raise DataError(
                f"{where}: unknown target joints {unknown}; "
                f"valid names: {', '.join(topo.JOINT_NAMES)}"
            )
        for target, entry in joint_map.items():
            chosen[target] = _parse_entry(entry, bvh, target, where, "map")
        family = "map"
    elif skeleton != "heuristic":
        builtin = detect_skeleton(bvh) if skeleton == "auto" else skeleton
        if builtin is not None:
            if builtin not in BUILTIN_MAPS:
                raise DataError(
                    f"unknown skeleton {builtin!r}; built-in maps: {', '.join(BUILTIN_MAPS)}"
                )
            for target, entry in BUILTIN_MAPS[builtin].items():
                chosen[target] = _parse_entry(
                    entry, bvh, target, f"built-in map {builtin!r}", f"builtin:{builtin}"
                )
            family = builtin
    _fill_heuristic(bvh, tree, chosen, notes, eps)
    _check_chains(bvh, tree, chosen)
    _check_bones(bvh, tree, chosen, eps)
    for target in topo.JOINT_NAMES:
        if chosen[target].placed:
            notes.append(
                f"{target} placed {chosen[target].describe(bvh.names)} (no matching source joint)"
            )
    sources = tuple(chosen[name] for name in topo.JOINT_NAMES)
    return JointMapping(sources, family, tuple(bvh.names), tuple(notes))


def _fill_heuristic(
    bvh: Bvh, tree: _Tree, chosen: dict[str, JointSource], notes: list[str], eps: float
) -> None:
    """Fill targets missing from `chosen` by names, structure and placement along chains."""
    limbs = _heuristic_limbs(bvh, tree)
    for target in LIMB_JOINTS:
        if target in chosen:
            continue
        if target not in limbs:
            raise DataError(
                f"{bvh.source}: cannot find the source joint for {target!r} "
                "(limb joints must exist); give a joint map (--map MAP.json) naming it"
            )
        chosen[target] = JointSource.single(limbs[target], "heuristic")
    if "pelvis" not in chosen:
        chosen["pelvis"] = JointSource.single(
            tree.lca(chosen["left_hip"].joint, chosen["right_hip"].joint), "structure"
        )
    for side in ("left", "right"):
        key = f"{side}_collar"
        if key not in chosen and key in limbs:
            chosen[key] = JointSource.single(limbs[key], "heuristic")
    if "spine3" not in chosen:
        arm_l = chosen.get("left_collar", chosen["left_shoulder"]).joint
        arm_r = chosen.get("right_collar", chosen["right_shoulder"]).joint
        chosen["spine3"] = JointSource.single(tree.lca(arm_l, arm_r), "structure")
    _fill_spine(bvh, tree, chosen, eps)
    _fill_neck_head(bvh, tree, chosen, eps)
    spine3_rest = chosen["spine3"].apply(tree.rest)
    for side in ("left", "right"):
        key = f"{side}_collar"
        src = chosen.get(key)
        if src is not None and np.linalg.norm(src.apply(tree.rest) - spine3_rest) > eps:
            continue
        if src is not None:
            notes.append(f"{key}: {src.describe(bvh.names)} sits on spine3; placed instead")
        chosen[key] = JointSource.mix(chosen["spine3"], chosen[f"{side}_shoulder"], 0.5)


def _fill_spine(bvh: Bvh, tree: _Tree, chosen: dict[str, JointSource], eps: float) -> None:
    """spine1/spine2 from the source joints strictly between pelvis and spine3.

    With at least as many such joints as are needed, the ones whose positions along the chain
    (as length fractions) best match the target skeleton's are taken, in order; with fewer,
    the missing joints are placed on the chain at the target's length fractions.
    """
    need = [n for n in ("spine1", "spine2") if n not in chosen]
    if not need:
        return
    pelvis, top = chosen["pelvis"].joint, chosen["spine3"].joint
    nodes = tree.distinct(tree.path(pelvis, top), eps)
    if len(nodes) < 2:
        raise DataError(
            f"{bvh.source}: the spine chain {bvh.names[pelvis]} -> {bvh.names[top]} has no length"
        )
    seg = np.linalg.norm(np.diff(tree.rest[nodes], axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)]) / seg.sum()
    lengths = topo.TARGET_BONE_LENGTHS
    total = lengths[3] + lengths[6] + lengths[9]
    fraction = {"spine1": lengths[3] / total, "spine2": (lengths[3] + lengths[6]) / total}
    inner = list(range(1, len(nodes) - 1))
    picks: dict[str, int] = {}
    if len(inner) >= len(need):
        best = None
        for combo in itertools.combinations(inner, len(need)):
            cost = sum(abs(cum[i] - fraction[name]) for i, name in zip(combo, need))
            best = (cost, combo) if best is None or cost < best[0] else best
        picks = dict(zip(need, best[1]))
    elif inner:  # one joint for two targets: it takes the nearer one
        name = min(need, key=lambda n: abs(cum[inner[0]] - fraction[n]))
        picks = {name: inner[0]}
    for name in need:
        if name in picks:
            chosen[name] = JointSource.single(nodes[picks[name]], "heuristic")
            continue
        f = fraction[name]
        k = int(np.clip(np.searchsorted(cum, f) - 1, 0, len(nodes) - 2))
        t = round(float((f - cum[k]) / (cum[k + 1] - cum[k])), 4)
        chosen[name] = JointSource.mix(
            JointSource.single(nodes[k], ""), JointSource.single(nodes[k + 1], ""), t
        )


def _fill_neck_head(bvh: Bvh, tree: _Tree, chosen: dict[str, JointSource], eps: float) -> None:
    """head by name above spine3 (else the neck chain's End Site); neck on the chain between."""
    anchor = chosen["spine3"].joint
    arm_roots = {
        chosen.get(f"{s}_collar", chosen[f"{s}_shoulder"]).joint for s in ("left", "right")
    }

    def above(j: int) -> bool:
        """Below spine3 in the hierarchy but not in an arm."""
        in_arm = any(tree.is_ancestor(r, j) for r in arm_roots if r != anchor)
        return tree.is_ancestor(anchor, j) and j != anchor and not in_arm

    if "head" not in chosen:
        heads = [
            j
            for j, jt in enumerate(bvh.joints)
            if not jt.end_site and _classify(jt.name)[1] == "head" and above(j)
        ]
        if not heads:
            necks = [
                j
                for j in range(len(bvh.joints))
                if "neck" in _name_tokens(bvh.names[j]) and above(j)
            ]
            heads = [
                j
                for j, jt in enumerate(bvh.joints)
                if jt.end_site and necks and tree.is_ancestor(necks[-1], j)
            ]
        if not heads:
            raise DataError(
                f"{bvh.source}: cannot find the source joint for 'head'; give a joint map naming it"
            )
        chosen["head"] = JointSource.single(
            min(heads, key=lambda j: len(tree.ancestors(j))), "heuristic"
        )
    if "neck" in chosen:
        return
    head = chosen["head"].joint
    chain = tree.distinct(tree.path(anchor, head), eps)[1:-1]
    named = [j for j in chain if "neck" in _name_tokens(bvh.names[j])]
    if named or chain:
        chosen["neck"] = JointSource.single((named or chain)[0], "heuristic")
        return
    lengths = topo.TARGET_BONE_LENGTHS
    t = round(float(lengths[12] / (lengths[12] + lengths[15])), 4)
    chosen["neck"] = JointSource.mix(chosen["spine3"], chosen["head"], t)


def _check_bones(bvh: Bvh, tree: _Tree, chosen: dict[str, JointSource], eps: float) -> None:
    """Every target bone must have a length in the rest pose."""
    rest = {name: chosen[name].apply(tree.rest) for name in topo.JOINT_NAMES}
    for parent, child in topo.BONES:
        pn, cn = topo.JOINT_NAMES[parent], topo.JOINT_NAMES[child]
        if np.linalg.norm(rest[cn] - rest[pn]) <= eps:
            raise DataError(
                f"{bvh.source}: {cn} ({chosen[cn].describe(bvh.names)}) is at the same place as "
                f"its parent {pn} ({chosen[pn].describe(bvh.names)}); "
                f"map {cn} to another joint (--map MAP.json)"
            )
