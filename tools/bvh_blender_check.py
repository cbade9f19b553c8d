"""Check that mocapd's BVH opens in Blender and reproduces the joint positions.

    BPY_PYTHON=/path/to/venv-with-bpy/bin/python .venv/bin/python tools/bvh_blender_check.py

Step 1 (mocapd's venv): writes random SMPL poses as BVH plus their joints to a temp dir.
Step 2 (a Python with ``pip install bpy==4.2.0``, Blender as a module): imports the BVH with
Blender's own importer (Y up -> Blender Z up) and prints the largest joint position error.
Not a test (bpy is a ~300 MB download); run by hand when the BVH writer changes.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
from pathlib import Path

NAMES = ["pelvis", "l_hip", "r_hip", "spine1", "l_knee", "r_knee", "spine2", "l_ankle", "r_ankle", "spine3",
         "l_foot", "r_foot", "neck", "l_collar", "r_collar", "head", "l_shoulder", "r_shoulder", "l_elbow",
         "r_elbow", "l_wrist", "r_wrist", "l_hand", "r_hand"]


def write(d: Path) -> None:
    import numpy as np

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from outputs_common import make_pose, random_pose_aa

    from mocapd.drivers.outputs.bvh import BvhWriter

    rng = np.random.default_rng(2)
    w = BvhWriter(d / "check.bvh", fps=30)
    joints = []
    for k in range(10):
        p = make_pose(random_pose_aa(rng), trans=(0.05 * k, 0.9, 0.1 * k), t_ns=k)
        w.write(p)
        joints.append(p.joints_m)
    w.close()
    np.save(d / "joints.npy", np.array(joints))


def check(d: Path) -> float:
    import bpy
    import numpy as np

    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.import_anim.bvh(filepath=str(d / "check.bvh"), global_scale=1.0, frame_start=1, use_fps_scale=False,
                            rotate_mode="NATIVE", axis_forward="-Z", axis_up="Y")
    obj = next(o for o in bpy.context.scene.objects if o.type == "ARMATURE")
    J = np.load(d / "joints.npy")
    err = 0.0
    for k in range(J.shape[0]):
        bpy.context.scene.frame_set(k + 1)
        for pb in obj.pose.bones:
            x, y, z = J[k, NAMES.index(pb.name)]
            err = max(err, float(np.abs(np.array(obj.matrix_world @ pb.head) - [x, -z, y]).max()))
    return err


if __name__ == "__main__":
    if len(sys.argv) > 2 and sys.argv[1] == "--blender":
        e = check(Path(sys.argv[2]))
        print(f"Blender import: max joint error {e:.2e} m")
        sys.exit(0 if e < 1e-4 else 1)
    with tempfile.TemporaryDirectory() as td:
        write(Path(td))
        bpy_python = os.environ.get("BPY_PYTHON", sys.executable)
        sys.exit(subprocess.call([bpy_python, __file__, "--blender", td]))
