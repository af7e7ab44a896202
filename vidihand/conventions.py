"""The conventions every part of ViDiHand shares, defined once (this module imports nothing of the project).

Hands. Two sides, `SIDES = ("left", "right")`; the decoder's slot 0 is the left hand, slot 1 the
right. A hand has 21 joints in OpenPose order: the 16 joints MANO regresses from its mesh plus
five fingertip vertices (thumb 745, index 317, middle 444, ring 556, pinky 673), reordered by
`MANO_TO_OPENPOSE`. The mesh has 778 vertices and 1538 faces.

Frames and tokens. The Wan VAE compresses time 4× after the first frame (4k + 1 frames → k + 1
latent frames) and space 8×; the DiT then cuts the latents into (1, 2, 2) patches, so one token
covers 16 × 16 pixels. Wan2.1-VACE-1.3B has 30 base DiT blocks; the VACE branch is the tensors
whose names start with `VACE_BRANCH_PREFIXES`.
"""

from __future__ import annotations

# --------------------------------------------------------------------------- hands

SIDES = ("left", "right")  # also the decoder's slot order: slot 0 = left
NUM_JOINTS = 21
NUM_VERTICES = 778
NUM_FACES = 1538

MANO_FILES = {"right": "MANO_RIGHT.pkl", "left": "MANO_LEFT.pkl"}
# The pair in a fixed order, for whatever goes over both files in turn (the content hash does).
MANO_FILE_NAMES = ("MANO_RIGHT.pkl", "MANO_LEFT.pkl")

# MANO's kinematic tree over its 16 joints: 0 wrist, then index, middle, pinky, ring, thumb (3 each).
MANO_PARENTS = (-1, 0, 1, 2, 0, 4, 5, 0, 7, 8, 0, 10, 11, 0, 13, 14)
TIP_VERTEX_IDS = (745, 317, 444, 556, 673)  # thumb, index, middle, ring, pinky
# Row j of the OpenPose-ordered joints is row MANO_TO_OPENPOSE[j] of [16 MANO joints; 5 tips].
MANO_TO_OPENPOSE = (0, 13, 14, 15, 16, 1, 2, 3, 17, 4, 5, 6, 18, 10, 11, 12, 19, 7, 8, 9, 20)
# OpenPose hand bones (parent, child), finger by finger from the wrist: thumb 1-4, index 5-8, …
HAND_BONES = tuple((0 if k == 0 else 4 * f + k, 4 * f + k + 1) for f in range(5) for k in range(4))

OVERLAY_KINDS = ("skeleton", "mesh")  # what the VACE fine-tune learns to draw over a frame

# --------------------------------------------------------------------------- Wan2.1-VACE

VAE_TEMPORAL_STRIDE = 4  # 4k + 1 frames → k + 1 latent frames
VAE_SPATIAL_STRIDE = 8
PATCH_SIZE = (1, 2, 2)  # (time, height, width) of a DiT patch in latents: one token per 16 × 16 px
WAN_NUM_LAYERS = 30  # base DiT blocks of Wan2.1-VACE-1.3B
VACE_BRANCH_PREFIXES = ("vace_blocks.", "vace_patch_embedding.")  # parameter names of the VACE branch


def latent_size(num_frames: int, height: int, width: int) -> tuple[int, int, int]:
    """(frames, height, width) of a clip's VAE latents: 4k+1 frames -> k+1, 8x smaller in space."""
    return (num_frames - 1) // VAE_TEMPORAL_STRIDE + 1, height // VAE_SPATIAL_STRIDE, width // VAE_SPATIAL_STRIDE


def token_grid(num_frames: int, height: int, width: int) -> tuple[int, int, int]:
    """(frames, height, width) of a clip's DiT tokens (the feature grid): latents cut into patches."""
    f, h, w = latent_size(num_frames, height, width)
    return f // PATCH_SIZE[0], h // PATCH_SIZE[1], w // PATCH_SIZE[2]


# The backbone-comparison switches (vidihand/backbone/modes.py), here so that config validation
# (pipeline/settings.py) can name them without importing torch and diffusers.
EXTRACTION_MODES = ("sample", "noised_latents")

DINOV3_MISSING = (
    "backbone source 'dinov3' (the DINOv3-H+ row of the backbone-comparison table) is not available: it needs "
    "the DINOv3-H+ (840M) image weights, which are not in this environment and are never downloaded, and a "
    "per-frame patch-feature extractor mapping its 16 px patches onto the decoder's [C, F_lat, H, W] grid, "
    "which this repository does not implement. Use backbone=wan2_1_vace_1_3b, backbone=wan2_1_t2v_noised "
    "or backbone=wan2_1_random_init"
)
