"""Hand motion out to the tools people animate and analyse with: glTF (.glb), BVH, smplx-style npz, FBX.

`write_motion_files(table, camera, out_dir, formats, hand_models)` writes one video's hands in
each asked format; the per-format modules say what their files hold (docs/infer.md, "Motion files").
"""

from vidihand.motion.files import FORMATS, format_problem, write_motion_files

__all__ = ["FORMATS", "format_problem", "write_motion_files"]
