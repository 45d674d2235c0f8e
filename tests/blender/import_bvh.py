# Blender's side of the BVH import check (tests/blender/check_blender.sh).
#
#   blender -b --factory-startup --python-exit-code 1 --python tests/blender/import_bvh.py \
#       -- FILE.bvh OUT.txt
#
# Imports FILE.bvh into an empty scene with Blender's own importer (bpy.ops.import_anim.bvh)
# and writes, in fk_dump's format, the world position of every pose bone's head at the first,
# middle and last BVH frame:
#   # frames N joints J
#   FRAME NAME X Y Z
# with FRAME the BVH frame index (from 0) and X Y Z in the BVH file's own axes and units.
# Exits with status 1 when the import fails (the importer raises KeyError, IndexError,
# ValueError, ... on files it cannot read; bpy.ops turns those into RuntimeError).

import builtins
import os
import sys

import bpy
from bpy_extras.io_utils import axis_conversion

# The importer maps BVH frame k to Blender frame FRAME_START + k: it keys frame k of the file
# at time frame_start + k (use_fps_scale off, so no resampling to the scene's frame rate; the
# importer's own frame 0 is the rest pose and is skipped), and clamps frame_start below 1 to 1.
FRAME_START = 1

# Axes under which the importer's global matrix is the identity: axis_conversion maps
# (from_forward, from_up) onto Blender's (Y, Z), so asking for Y forward and Z up leaves the
# file's coordinates as they are. The inverse of the same matrix is still applied below, so
# that the output stays in the file's axes if these two are ever changed.
AXIS_FORWARD = 'Y'
AXIS_UP = 'Z'


def allow_universal_newline_mode(importer):
    """Let the importer open files under Python 3.11 and later.

    io_anim_bvh opens the file with mode 'rU'; Python 3.11 removed the 'U' flag (text mode
    has always done universal newlines in Python 3), so a Blender built against it, such as
    Debian's 3.4 on Python 3.11, fails on every file with "ValueError: invalid mode: 'rU'"
    before reading a byte. Dropping the flag gives the importer exactly the file object it
    got from older Pythons; nothing else it does is changed.
    """
    try:
        with open(os.devnull, 'rU'):
            return
    except ValueError:
        pass

    def open_without_u(file, mode='r', *args, **kwargs):
        return builtins.open(file, mode.replace('U', ''), *args, **kwargs)

    importer.open = open_without_u  # found before the builtin by the module's own lookups


def main(argv):
    if len(argv) != 2:
        raise SystemExit("usage: blender -b --python import_bvh.py -- FILE.bvh OUT.txt")
    path, out_path = argv

    bpy.ops.wm.read_factory_settings(use_empty=True)
    import io_anim_bvh.import_bvh  # the module the operator calls (cached in sys.modules)
    allow_universal_newline_mode(io_anim_bvh.import_bvh)

    result = bpy.ops.import_anim.bvh(
        filepath=os.path.abspath(path),
        target='ARMATURE',
        global_scale=1.0,
        frame_start=FRAME_START,
        use_fps_scale=False,
        update_scene_fps=False,
        update_scene_duration=False,
        use_cyclic=False,
        rotate_mode='NATIVE',
        axis_forward=AXIS_FORWARD,
        axis_up=AXIS_UP,
    )
    if result != {'FINISHED'}:
        raise RuntimeError("import_anim.bvh returned %s" % sorted(result))

    arms = [ob for ob in bpy.context.scene.objects if ob.type == 'ARMATURE']
    if len(arms) != 1:
        raise RuntimeError("expected one armature after the import, found %d" % len(arms))
    arm = arms[0]

    # The number of BVH frames Blender holds: every animated bone has one key per frame. A
    # file without channels has no action; its one pose is the rest pose at frame 0.
    n_frames = 0
    action = arm.animation_data.action if arm.animation_data else None
    if action:
        n_frames = max((len(fc.keyframe_points) for fc in action.fcurves), default=0)
    frames = [0, n_frames // 2, n_frames - 1] if n_frames > 0 else [0]
    frames = sorted(set(frames))

    to_file = axis_conversion(from_forward=AXIS_FORWARD, from_up=AXIS_UP).to_4x4().inverted()
    scene = bpy.context.scene
    lines = ["# frames %d joints %d" % (n_frames, len(arm.pose.bones))]
    for k in frames:
        scene.frame_set(FRAME_START + k)
        depsgraph = bpy.context.evaluated_depsgraph_get()
        ev = arm.evaluated_get(depsgraph)
        world = to_file @ ev.matrix_world
        for pb in ev.pose.bones:
            p = world @ pb.head
            # repr of a float is the shortest text that reads back to the same double
            lines.append("%d %s %r %r %r" % (k, pb.name, p.x, p.y, p.z))
    with open(out_path, 'w') as f:
        f.write("\n".join(lines) + "\n")


if __name__ == "__main__":
    argv = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else []
    try:
        main(argv)
    except SystemExit:
        raise
    except BaseException as e:
        # One line the check can print: the importer's exception is the last line of
        # bpy's RuntimeError text (the traceback before it goes to stderr in full).
        import traceback
        traceback.print_exc()
        msg = str(e).strip().splitlines()
        detail = [m for m in msg if m and not m.startswith(("Location:", "  ", "Error: Python"))]
        sys.stderr.write("import_bvh: FAILED: %s\n" % (detail[-1] if detail else type(e).__name__))
        sys.exit(1)
