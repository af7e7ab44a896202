"""Stable library interface to the hand model: `HandModel.from_mano(path, side)`,
`load_hand_models(path)` and `write_synthetic_mano(folder, seed=0)`.

The code lives in `vidihand.hands` (`mano` for the layer, `synthetic` for the synthetic pair);
this module only re-exports it, so notebooks and scripts that import from here keep working.
"""

from vidihand.conventions import MANO_FILES
from vidihand.hands.mano import HandModel, HandModelError, load_hand_models
from vidihand.hands.synthetic import write_synthetic_mano

__all__ = ["MANO_FILES", "HandModel", "HandModelError", "load_hand_models", "write_synthetic_mano"]
