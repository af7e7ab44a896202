"""ViDiHand: 4D two-hand motion from the activations of a hand-adapted video diffusion model.

The science lives here, free of Ray and Hydra, so it can be imported in a notebook.
"""


def load_model(bundle_folder, backbone="tiny", hand_model=None, device: str = "cpu", backbone_path=None):
    """A trained bundle with `.predict(video)`: vidihand/api.py (imported here on first use)."""
    from vidihand.api import load_model as load

    return load(bundle_folder, backbone=backbone, hand_model=hand_model, device=device, backbone_path=backbone_path)
