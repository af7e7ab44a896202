"""The MANO files as the dataset adapters need them, with our hand model to pose the fits.

Datasets fit MANO with smplx or manopth, which rotate the hand about its rest wrist J0(β) and then
add `trans`, so the wrist sits at J0(β) + trans — computed with the layer the dataset fitted with
(the posing steps are `vidihand.hands.posing`). Neither smplx (ARCTIC) nor manopth (HOI4D) applies
the left-hand shapedirs fix that our hand model applies, so by default J0(β) of the left hand
comes from the file's raw shapedirs (UNCONFIRMED whether the datasets' left betas were fitted
assuming the fix: nobody says); HOT3D applies the fix (`wrist_without_left_fix=False`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from vidihand.conventions import MANO_FILES, SIDES
from vidihand.hands.mano import HandModelError, load_hand_models, load_mano_pickle
from vidihand.hands.posing import rest_wrist, rest_wrist_basis

from .base import SourceError


class DatasetHandModels:
    """Our hand models plus what adapters need from the raw MANO files: `hands_mean` per side,
    the PCA `hands_components` (with `need_pca`) and the rest-wrist basis J0(β) = j0 + D·β of
    the layer the dataset fitted with."""

    def __init__(
        self,
        folder: str | Path,
        wrist_without_left_fix: bool = True,
        need_hands_mean: bool = False,
        dataset: str = "this dataset",
        need_pca: bool = False,
    ):
        folder = Path(folder)
        try:
            self.models = load_hand_models(folder)
            raw = {side: load_mano_pickle(folder / MANO_FILES[side]) for side in SIDES}
        except HandModelError as exc:
            raise SourceError(str(exc)) from None
        self.hands_mean, self.hands_components, self._wrist_basis = {}, {}, {}
        for side in SIDES:
            file = folder / MANO_FILES[side]
            if need_hands_mean and "hands_mean" not in raw[side]:
                raise SourceError(
                    f"{file}: no 'hands_mean'; {dataset} stores poses relative "
                    "to it (flat_hand_mean=False), so the official MANO file is needed"
                )
            self.hands_mean[side] = np.asarray(raw[side].get("hands_mean", np.zeros(45)), np.float64).reshape(45)
            if need_pca:
                comps, mean = np.asarray(raw[side].get("hands_components")), np.asarray(raw[side].get("hands_mean"))
                if comps.shape != (45, 45) or mean.shape != (45,):
                    raise SourceError(
                        f"{file}: needs hands_components (45, 45) and hands_mean (45,) for {dataset}'s "
                        f"PCA poses, found {comps.shape} and {mean.shape}"
                    )
                self.hands_components[side] = comps.astype(np.float64)
            shapedirs = raw[side]["shapedirs"]
            if side == "left" and not wrist_without_left_fix:
                shapedirs = self.models["left"].shapedirs.numpy()
            self._wrist_basis[side] = rest_wrist_basis(raw[side]["J_regressor"], raw[side]["v_template"], shapedirs)

    def rest_wrist(self, side: str, betas: np.ndarray) -> np.ndarray:
        """Rest-pose wrist joint J0(β) of the dataset's layer.

        Args:
            side: "left" or "right".
            betas: [N, 10] shape coefficients.

        Returns:
            [N, 3] rest wrists.
        """
        return rest_wrist(*self._wrist_basis[side], betas)

    def pose(
        self, side: str, global_orient: np.ndarray, hand_pose: np.ndarray, betas: np.ndarray, wrist: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Our model's root-relative output placed at `wrist`, in the camera frame.

        Args:
            side: "left" or "right".
            global_orient: [N, 3, 3] wrist rotation.
            hand_pose: [N, 15, 3, 3] flat-hand-relative joint rotations.
            betas: [N, 10] shape coefficients.
            wrist: [N, 3] camera-frame wrist position.

        Returns:
            Joints [N, 21, 3] and vertices [N, 778, 3], camera frame.
        """
        previous = torch.get_num_threads()
        torch.set_num_threads(1)  # a Ray worker owns one CPU; intra-op threads only oversubscribe it
        try:
            with torch.no_grad():
                out = self.models[side](
                    torch.from_numpy(np.ascontiguousarray(global_orient, np.float64)),
                    torch.from_numpy(np.ascontiguousarray(hand_pose, np.float64)),
                    torch.from_numpy(np.ascontiguousarray(betas, np.float64)),
                )
        finally:
            torch.set_num_threads(previous)
        return out.joints.numpy() + wrist[:, None], out.vertices.numpy() + wrist[:, None]
