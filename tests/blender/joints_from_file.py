"""Joint positions of a BVH or glTF file as Blender evaluates them.

Run inside Blender (headless):

    blender -b --factory-startup --python-exit-code 1 \
        --python tests/blender/joints_from_file.py -- IN_FILE OUT_JSON [IN_FILE OUT_JSON ...]

Each IN_FILE (``.bvh``, ``.glb`` or ``.gltf``) is imported into an empty scene; for every
frame of its animation the world position of each bone's head (``armature.matrix_world
@ pose_bone.head`` of the evaluated armature, after ``scene.frame_set``) is written to
OUT_JSON, converted back to pmg's axes (+Y up, the character facing +Z, metres):

    {"frames": N, "names": [bone names], "positions": [N][bones][3],
     "kind": "armature" | "empties", "rest_heads": [bones][3], "rest_tails": [bones][3],
     "parents": [name or null], "first_frame": F, "blender": "3.4.1", "source": IN_FILE}

(``rest_*``: the armature's rest pose, same axes, null for empties; ``parents``: each
bone's parent's name. A glTF without a skin is a bare node hierarchy that Blender imports
as empties: then "names" are the empties and "positions" their origins.)
Several pairs in one call share Blender's start-up (about 2 s). Two faults of Debian's
Blender 3.4.1 (system Python 3.11, numpy 1.24) are worked around: see _python311_shim and
GLTF_OPTIONS["import_shading"]. Any failure prints a message
to stderr and exits 1 (Blender itself would carry on after an exception in a --python
script and exit 0).
"""

from __future__ import annotations

import json
import math
import sys
import traceback

import bpy
from bpy_extras.io_utils import axis_conversion
from mathutils import Matrix, Vector

# Blender is +Z up, -Y "front" (a character made to face the viewer of the front view faces
# -Y). The BVH importer maps the file's axes to Blender's with
# ``axis_conversion(from_forward=axis_forward, from_up=axis_up)``; with the file's -Z as
# forward and +Y as up (the operator's defaults, named here so that they cannot drift) that
# is a +90 degree turn about X: file (x, y, z) -> Blender (x, -z, y), and a character facing
# +Z in the file faces -Y, Blender's front view. The glTF importer hard-codes the same turn
# (glTF is +Y up, +Z forward: convert_swizzle_location gives (x, -z, y)). Both are undone
# below with the exact inverse of that signed permutation matrix.
AXIS_FORWARD, AXIS_UP = "-Z", "Y"
TO_BLENDER = axis_conversion(from_forward=AXIS_FORWARD, from_up=AXIS_UP).to_4x4()
FROM_BLENDER = TO_BLENDER.inverted()
assert all(abs(TO_BLENDER[i][j] - m) < 1e-12 for i, row in enumerate(
    ((1, 0, 0, 0), (0, 0, -1, 0), (0, 1, 0, 0), (0, 0, 0, 1))) for j, m in enumerate(row)), TO_BLENDER
FPS = 20  # pmg's frame rate; glTF keys (seconds) land on frame time * scene fps

# BVH import options, each chosen so that Blender's frames and positions are the file's:
BVH_OPTIONS = dict(
    target="ARMATURE",  # one armature, bones named as the joints (not a hierarchy of empties)
    global_scale=1.0,  # the file is metres; keep them
    frame_start=1,  # BVH frame i -> Blender frame 1 + i (the importer clamps lower starts to 1)
    # no resampling: with use_fps_scale False every BVH frame is exactly one Blender frame,
    # and update_scene_fps sets the scene to the file's 1 / Frame Time (20 fps) so that
    # the timing matches too; update_scene_duration makes frame_end cover every frame
    use_fps_scale=False,
    update_scene_fps=True,
    update_scene_duration=True,
    use_cyclic=False,
    # NATIVE: each pose bone gets the Euler mode of its own CHANNELS order (the writer's
    # per-joint orders, chosen against gimbal lock), not one order for all. (The importer
    # still re-expresses each rotation about the bone's rest axes, so the F-curve values
    # are not the file's numbers; at whole frames the pose matrix is the file's either way.)
    rotate_mode="NATIVE",
    axis_forward=AXIS_FORWARD,
    axis_up=AXIS_UP,
)
GLTF_OPTIONS = dict(
    # bone tips are cosmetic; heads are the joints' nodes whatever the heuristic
    bone_heuristic="TEMPERANCE",
    guess_original_bind_pose=True,
    merge_vertices=False,
    import_pack_images=False,
    # not the default "NORMALS": in Debian's 3.4.1 (system numpy 1.24) that path's
    # set_poly_smoothing() uses the removed alias np.bool and every glTF with a mesh fails
    # (AttributeError); FLAT skips it and shading has no bearing on the joints
    import_shading="FLAT",
)


class Failure(Exception):
    pass


def _pmg(v) -> list[float]:
    """A Blender world point as pmg's (x, y, z), metres, +Y up."""
    return list(FROM_BLENDER @ Vector(v))


def _empty_scene() -> None:
    bpy.ops.wm.read_factory_settings(use_empty=True)
    if bpy.context.scene.objects:
        raise Failure(f"scene not empty after reset: {[o.name for o in bpy.context.scene.objects]}")


def _bvh_frame_count(path: str) -> int:
    with open(path) as f:
        for line in f:
            w = line.split()
            if len(w) == 2 and w[0].lower() == "frames:":
                return int(w[1])
    raise Failure(f"{path}: no 'Frames:' line")


def _python311_shim() -> None:
    """Debian's Blender 3.4.1 runs the system Python 3.11, which refuses the open() mode
    'rU' (removed in 3.11; 'U' had done nothing since Python 3.3) that io_anim_bvh's
    read_bvh() still uses: every BVH import fails with ``ValueError: invalid mode: 'rU'``.
    Give that one module an open() without the 'U' (the same universal-newline text read),
    so the importer's own code runs unchanged (harmless where the addon is already fixed)."""
    import builtins
    import io_anim_bvh.import_bvh as imp

    def open_without_u(file, mode="r", *args, **kwargs):
        return builtins.open(file, mode.replace("U", ""), *args, **kwargs)

    if sys.version_info >= (3, 11):
        imp.open = open_without_u


def _import(path: str) -> None:
    low = path.lower()
    if low.endswith(".bvh"):
        _python311_shim()
        res = bpy.ops.import_anim.bvh(filepath=path, **BVH_OPTIONS)
    elif low.endswith((".glb", ".gltf")):
        scene = bpy.context.scene
        scene.render.fps, scene.render.fps_base = FPS, 1.0  # the importer uses fps only
        res = bpy.ops.import_scene.gltf(filepath=path, **GLTF_OPTIONS)
    else:
        raise Failure(f"{path}: not .bvh, .glb or .gltf")
    if res != {"FINISHED"}:
        raise Failure(f"{path}: import returned {res}")


def _armature() -> bpy.types.Object | None:
    """The one armature of the scene (None if there is none)."""
    arms = [o for o in bpy.context.scene.objects if o.type == "ARMATURE"]
    if len(arms) > 1:
        raise Failure(f"expected one armature, found {[o.name for o in arms]}")
    return arms[0] if arms else None


def _frames(objects: list[bpy.types.Object]) -> list[int]:
    """The whole frames the objects' actions have keys on, first to last."""
    actions = {o.animation_data.action for o in objects if o.animation_data and o.animation_data.action}
    if not actions:
        raise Failure(f"no animation on {[o.name for o in objects][:5]}")
    keys = sorted({k.co[0] for a in actions for fc in a.fcurves for k in fc.keyframe_points})
    if not keys:
        raise Failure(f"actions {[a.name for a in actions]} have no keys")
    off = [k for k in keys if abs(k - round(k)) > 1e-3]
    if off:
        raise Failure(f"keys between frames (not {FPS} fps?): {off[:5]}")
    return list(range(round(keys[0]), round(keys[-1]) + 1))


def evaluate(path: str) -> dict:
    """Import ``path`` into an empty scene and evaluate its joints on every frame: the bone
    heads of its armature or, for a glTF with no skin (a bare node hierarchy, which Blender
    imports as empties), the origins of its empties."""
    _empty_scene()
    _import(path)
    scene = bpy.context.scene
    arm = _armature()
    if arm is not None:
        kind, objects, names = "armature", [arm], [b.name for b in arm.data.bones]
        parents = [b.parent.name if b.parent else None for b in arm.data.bones]
    else:
        objects = [o for o in scene.objects if o.type == "EMPTY"]
        if not objects:
            raise Failure(f"{path}: neither an armature nor empties: {[(o.name, o.type) for o in scene.objects]}")
        kind, names = "empties", [o.name for o in objects]
        parents = [o.parent.name if o.parent else None for o in objects]
    frames = _frames(objects)
    if path.lower().endswith(".bvh"):
        n = _bvh_frame_count(path)
        if len(frames) != n or frames[0] != BVH_OPTIONS["frame_start"]:
            raise Failure(f"{path}: {n} BVH frames but keys on frames {frames[0]}..{frames[-1]}")
        if scene.render.fps / scene.render.fps_base != FPS:
            raise Failure(f"scene fps {scene.render.fps}/{scene.render.fps_base} after import, not {FPS}")
    positions = []
    for f in frames:
        scene.frame_set(f)
        dg = bpy.context.evaluated_depsgraph_get()
        if arm is not None:
            ev = arm.evaluated_get(dg)
            mw = ev.matrix_world
            positions.append([_pmg(mw @ ev.pose.bones[nm].head) for nm in names])
        else:
            positions.append([_pmg(o.evaluated_get(dg).matrix_world.translation) for o in objects])
    bad = [v for fr in positions for p in fr for v in p if not math.isfinite(v)]
    if bad:
        raise Failure(f"{path}: non-finite positions")
    rest_heads = rest_tails = None
    if arm is not None:
        mw = arm.matrix_world
        rest_heads = [_pmg(mw @ b.head_local) for b in arm.data.bones]
        rest_tails = [_pmg(mw @ b.tail_local) for b in arm.data.bones]
    return {
        "frames": len(frames),
        "names": names,
        "positions": positions,
        "kind": kind,
        "rest_heads": rest_heads,
        "rest_tails": rest_tails,
        "parents": parents,
        "first_frame": frames[0],
        "blender": bpy.app.version_string,
        "source": path,
    }


def main(argv: list[str]) -> None:
    args = argv[argv.index("--") + 1:] if "--" in argv else []
    if not args or len(args) % 2:
        raise Failure("usage: blender -b --factory-startup --python joints_from_file.py -- IN OUT [IN OUT ...]")
    for src, dst in zip(args[::2], args[1::2]):
        out = evaluate(src)
        with open(dst, "w") as f:
            json.dump(out, f)
        print(f"joints_from_file: {src} -> {dst}: {out['frames']} frames, {len(out['names'])} bones", flush=True)


if __name__ == "__main__":
    try:
        main(sys.argv)
    except SystemExit:
        raise
    except BaseException as e:  # noqa: BLE001 - any failure must fail the process
        traceback.print_exc()
        # an operator's exception carries its whole traceback; its last line says what failed
        lines = [ln for ln in str(e).splitlines() if ln.strip() and not ln.startswith("Location:")]
        print(f"joints_from_file: FAILED: {type(e).__name__}: {lines[-1] if lines else ''}", file=sys.stderr, flush=True)
        sys.stdout.flush()
        sys.exit(1)
