"""Binary glTF 2.0 (``.glb``) files of the service's motions: for Unity (glTFast,
UnityGLTF), Unreal, Blender and three.js.

One scene: the 22 joints as a node hierarchy named as in BVH (``pmg.bvh_writer``), in
``pmg.skeleton``'s rest pose (a T-pose facing +Z, +Y up, metres; every rest rotation
identity, so a node's translation is its offset), and one animation: each joint's local
rotation (glTF quaternions are x, y, z, w) and the root's translation, one key per frame
at ``frame / 20`` s, ``LINEAR``. When the skeleton changes over the motion, every joint
also gets a translation channel with its offset of the frame (as the BVH file gets
position channels).

By default a skin and a simple mesh come with it so that any viewer shows something: a
box along each bone, bound rigidly (weight 1) to the joint whose rotation moves that
bone. ``mesh=False`` gives the bones-only hierarchy (``glb_bones`` format).

The Rust service writes the same file (server/src/export/glb.rs).
"""

from __future__ import annotations

import json
import struct

import numpy as np

from .bvh_writer import BVH_NAMES, check_motion
from .motion import FPS, NUM_JOINTS, PARENTS
from .skeleton import REST_DIRECTIONS

#: Half the width of each bone's box (m); the head's box is wider.
BONE_HALF_WIDTH = 0.025
HEAD_HALF_WIDTH = 0.06
HEAD = 15

# glTF constants
_FLOAT, _USHORT, _UBYTE = 5126, 5123, 5121
_ARRAY_BUFFER, _ELEMENT_ARRAY_BUFFER = 34962, 34963


def rest_positions(offsets0: np.ndarray) -> np.ndarray:
    """World joint positions [22, 3] of the rest pose (root at the origin)."""
    p = np.zeros((NUM_JOINTS, 3))
    for j in range(1, NUM_JOINTS):
        p[j] = p[PARENTS[j]] + offsets0[j]
    return p


def _bone_segments(offsets0: np.ndarray) -> list[tuple[int, np.ndarray, np.ndarray, float]]:
    """(joint that moves it, start, end, half width) of every bone box in the rest pose:
    parent -> child for each joint, and each leaf along its rest direction."""
    rest = rest_positions(offsets0)
    segs = []
    for c in range(1, NUM_JOINTS):
        segs.append((PARENTS[c], rest[PARENTS[c]], rest[c], BONE_HALF_WIDTH))
    for leaf in (10, 11, 15, 20, 21):
        length = np.linalg.norm(offsets0[leaf]) * (1.0 if leaf == HEAD else 0.5)
        w = HEAD_HALF_WIDTH if leaf == HEAD else BONE_HALF_WIDTH
        segs.append((leaf, rest[leaf], rest[leaf] + REST_DIRECTIONS[leaf] * length, w))
    return segs


def bone_mesh(offsets0: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(positions [V, 3] f32, joint of each vertex [V] u8, triangle indices [T*3] u16):
    one 8-corner box per bone segment, outward-facing triangles."""
    pos, jnt, idx = [], [], []
    for joint, a, b, w in _bone_segments(offsets0):
        d = b - a
        length = np.linalg.norm(d)
        d = d / length if length > 1e-9 else np.array([0.0, 1.0, 0.0])
        ref = np.array([0.0, 0.0, 1.0]) if abs(d[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
        u = np.cross(d, ref)
        u /= np.linalg.norm(u)
        v = np.cross(d, u)  # (u, v, d) right-handed
        base = len(pos)
        for end in (a, b):
            for su, sv in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
                pos.append(end + w * (su * u + sv * v))
                jnt.append(joint)
        # corners 0-3 at a, 4-7 at b (counter-clockwise about d)
        quads = ((0, 3, 2, 1), (4, 5, 6, 7), (0, 1, 5, 4), (1, 2, 6, 5), (2, 3, 7, 6), (3, 0, 4, 7))
        for q in quads:
            idx += [base + q[0], base + q[1], base + q[2], base + q[0], base + q[2], base + q[3]]
    return np.array(pos, np.float32), np.array(jnt, np.uint8), np.array(idx, np.uint16)


class _Buffer:
    """The BIN chunk and its bufferViews / accessors, each view 4-byte aligned."""

    def __init__(self) -> None:
        self.data = bytearray()
        self.views: list[dict] = []
        self.accessors: list[dict] = []

    def add(self, array: np.ndarray, component: int, kind: str, target: int | None = None,
            minmax: bool = False) -> int:
        raw = np.ascontiguousarray(array).tobytes()
        while len(self.data) % 4:
            self.data.append(0)
        view = {"buffer": 0, "byteOffset": len(self.data), "byteLength": len(raw)}
        if target is not None:
            view["target"] = target
        self.data += raw
        self.views.append(view)
        count = int(array.shape[0])
        acc = {"bufferView": len(self.views) - 1, "componentType": component, "count": count, "type": kind}
        if minmax:
            flat = np.asarray(array, np.float64).reshape(count, -1)
            acc["min"] = [float(x) for x in flat.min(axis=0)]
            acc["max"] = [float(x) for x in flat.max(axis=0)]
        self.accessors.append(acc)
        return len(self.accessors) - 1


def write_glb(joints: np.ndarray, rotations: np.ndarray, offsets: np.ndarray, *, mesh: bool = True,
              fps: float = FPS) -> bytes:
    """The ``.glb`` bytes of one motion: world ``joints`` [N, 22, 3] (only the root is
    read), local ``rotations`` [N, 22, 4] (w, x, y, z) and ``offsets`` [N, 22, 3] in
    ``pmg.skeleton``'s layout (``pmg.output.Output``'s fields)."""
    joints, rotations, offsets = (np.asarray(x, np.float32) for x in (joints, rotations, offsets))
    moving = check_motion("write_glb", joints, rotations, offsets)
    n = len(joints)
    buf = _Buffer()
    nodes = []
    for j in range(NUM_JOINTS):
        node: dict = {"name": BVH_NAMES[j]}
        t = joints[0, 0] if j == 0 else offsets[0, j]
        node["translation"] = [float(x) for x in t]
        kids = [c for c in range(1, NUM_JOINTS) if PARENTS[c] == j]
        if kids:
            node["children"] = kids
        nodes.append(node)

    times = buf.add(np.arange(n, dtype=np.float32) / np.float32(fps), _FLOAT, "SCALAR", minmax=True)
    samplers, channels = [], []

    def animate(node: int, path: str, values: np.ndarray, kind: str) -> None:
        out = buf.add(values, _FLOAT, kind)
        samplers.append({"input": times, "output": out, "interpolation": "LINEAR"})
        channels.append({"sampler": len(samplers) - 1, "target": {"node": node, "path": path}})

    for j in range(NUM_JOINTS):
        animate(j, "rotation", rotations[:, j][:, [1, 2, 3, 0]], "VEC4")
    animate(0, "translation", joints[:, 0], "VEC3")
    if moving:
        for j in range(1, NUM_JOINTS):
            animate(j, "translation", offsets[:, j], "VEC3")

    gltf: dict = {
        "asset": {"version": "2.0", "generator": "pmg"},
        "scene": 0,
        "scenes": [{"name": "pmg motion", "nodes": [0]}],
        "nodes": nodes,
        "animations": [{"name": "motion", "samplers": samplers, "channels": channels}],
    }
    if mesh:
        rest = rest_positions(offsets[0].astype(np.float64)) + joints[0, 0]
        ibm = np.tile(np.eye(4, dtype=np.float32), (NUM_JOINTS, 1, 1))
        ibm[:, :3, 3] = -rest
        # glTF matrices are column-major: store each transposed
        ibm_acc = buf.add(np.transpose(ibm, (0, 2, 1)).reshape(NUM_JOINTS, 16), _FLOAT, "MAT4")
        pos, jnt, idx = bone_mesh(offsets[0].astype(np.float64))
        pos = pos + joints[0, 0]  # bound where the rest pose stands (the root's frame-0 place)
        j4 = np.zeros((len(pos), 4), np.uint8)
        j4[:, 0] = jnt
        w4 = np.zeros((len(pos), 4), np.float32)
        w4[:, 0] = 1.0
        attrs = {
            "POSITION": buf.add(pos, _FLOAT, "VEC3", _ARRAY_BUFFER, minmax=True),
            "JOINTS_0": buf.add(j4, _UBYTE, "VEC4", _ARRAY_BUFFER),
            "WEIGHTS_0": buf.add(w4, _FLOAT, "VEC4", _ARRAY_BUFFER),
        }
        ind = buf.add(idx, _USHORT, "SCALAR", _ELEMENT_ARRAY_BUFFER)
        gltf["materials"] = [{"name": "bone", "pbrMetallicRoughness": {
            "baseColorFactor": [0.85, 0.55, 0.25, 1.0], "metallicFactor": 0.0, "roughnessFactor": 0.8}}]
        gltf["meshes"] = [{"name": "bones", "primitives": [{"attributes": attrs, "indices": ind, "material": 0}]}]
        gltf["skins"] = [{"name": "pmg skeleton", "joints": list(range(NUM_JOINTS)), "skeleton": 0,
                          "inverseBindMatrices": ibm_acc}]
        nodes.append({"name": "body", "mesh": 0, "skin": 0})
        gltf["scenes"][0]["nodes"].append(len(nodes) - 1)
    while len(buf.data) % 4:
        buf.data.append(0)
    gltf["buffers"] = [{"byteLength": len(buf.data)}]
    gltf["bufferViews"] = buf.views
    gltf["accessors"] = buf.accessors
    js = json.dumps(gltf, separators=(",", ":")).encode()
    js += b" " * ((4 - len(js) % 4) % 4)
    total = 12 + 8 + len(js) + 8 + len(buf.data)
    return (struct.pack("<III", 0x46546C67, 2, total) + struct.pack("<II", len(js), 0x4E4F534A) + js
            + struct.pack("<II", len(buf.data), 0x004E4942) + bytes(buf.data))


def read_glb(data: bytes) -> tuple[dict, bytes]:
    """(JSON, BIN chunk) of a ``.glb``; ValueError if it is not one."""
    if len(data) < 20 or data[:4] != b"glTF":
        raise ValueError("not a binary glTF file (no 'glTF' magic)")
    _, version, total = struct.unpack_from("<III", data, 0)
    if version != 2 or total != len(data):
        raise ValueError(f"glb header: version {version}, length {total} of {len(data)} bytes")
    jlen, jtype = struct.unpack_from("<II", data, 12)
    if jtype != 0x4E4F534A:
        raise ValueError("glb: the first chunk is not JSON")
    gltf = json.loads(data[20:20 + jlen])
    rest = data[20 + jlen:]
    binary = b""
    if len(rest) >= 8:
        blen, btype = struct.unpack_from("<II", rest, 0)
        if btype != 0x004E4942:
            raise ValueError("glb: the second chunk is not BIN")
        binary = rest[8:8 + blen]
    return gltf, binary


def glb_joints(data: bytes) -> np.ndarray:
    """World joints [N, 22, 3] in pmg order, evaluated at the animation's keys from the
    node hierarchy of a ``.glb`` written by :func:`write_glb` (the round-trip check)."""
    from .skeleton import qmul, qrot

    gltf, binary = read_glb(data)
    types = {"SCALAR": 1, "VEC3": 3, "VEC4": 4}

    def accessor(i: int) -> np.ndarray:
        a = gltf["accessors"][i]
        v = gltf["bufferViews"][a["bufferView"]]
        k = types[a["type"]]
        arr = np.frombuffer(binary, np.float32, a["count"] * k, v["byteOffset"])
        return arr.reshape(a["count"], k).astype(np.float64)

    names = [nd["name"] for nd in gltf["nodes"]]
    node_of = [names.index(BVH_NAMES[j]) for j in range(NUM_JOINTS)]
    anim = gltf["animations"][0]
    n = gltf["accessors"][anim["samplers"][0]["input"]]["count"]
    trans = np.stack([np.broadcast_to(np.array(gltf["nodes"][node_of[j]].get("translation", [0, 0, 0]), np.float64),
                                      (n, 3)) for j in range(NUM_JOINTS)], axis=1).copy()
    rot = np.zeros((n, NUM_JOINTS, 4))
    rot[..., 0] = 1.0
    for ch in anim["channels"]:
        j = node_of.index(ch["target"]["node"])
        vals = accessor(anim["samplers"][ch["sampler"]]["output"])
        if ch["target"]["path"] == "rotation":
            rot[:, j] = vals[:, [3, 0, 1, 2]]
        elif ch["target"]["path"] == "translation":
            trans[:, j] = vals
    p = np.zeros((n, NUM_JOINTS, 3))
    g = np.zeros((n, NUM_JOINTS, 4))
    p[:, 0], g[:, 0] = trans[:, 0], rot[:, 0]
    for j in range(1, NUM_JOINTS):
        par = PARENTS[j]
        p[:, j] = p[:, par] + qrot(g[:, par], trans[:, j])
        g[:, j] = qmul(g[:, par], rot[:, j])
    return p
