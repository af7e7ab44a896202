"""Figures published in the ViDiHand paper, for reference beside our own numbers.

Transcribed from the paper (docs/paper_map.md): the main comparison table ("Comparison on three
egocentric benchmarks", tab:main-comparison) and the supplementary per-side detection F1 table
(tab:detection-summary). These are the paper's numbers, not ones this code computed.
"""

from __future__ import annotations

# Column order of the paper's main table (keys as in vidihand.evaluation.metrics output).
COLUMNS = ("facc", "recall", "f1", "mpjpe_p", "pa_mpjpe_p", "epe_p", "go_p", "ct_p", "jitter")
COLUMN_TITLES = {
    "facc": "FAcc",
    "recall": "Recall",
    "f1": "F1",
    "mpjpe_p": "MPJPE-p (mm)",
    "pa_mpjpe_p": "PA-MPJPE-p (mm)",
    "epe_p": "EPE-p (px)",
    "go_p": "GO-p (°)",
    "ct_p": "CT-p (m)",
    "jitter": "Jitter (mm/frame²)",
}
HIGHER_IS_BETTER = frozenset({"facc", "recall", "f1"})
OURS = "ViDiHand"
SOURCE = "ViDiHand paper, Tab. main-comparison"

MAIN_TABLE = {
    "arctic": {
        "InterWild": (0.878, 0.943, 0.959, 30.817, 15.952, 53.888, 25.386, 0.097, 46.577),
        "HaMeR": (0.875, 0.943, 0.957, 29.197, 14.596, 65.289, 24.907, 0.095, 18.279),
        "Hamba": (0.833, 0.912, 0.941, 31.233, 17.168, 87.047, 27.822, 0.110, 15.357),
        "WildHands": (0.879, 0.946, 0.960, 25.704, 13.941, 50.517, 22.320, 0.058, 12.972),
        "OmniHands": (0.866, 0.949, 0.954, 29.674, 14.203, 51.505, 24.580, 0.087, 45.312),
        "WiLoR": (0.919, 0.951, 0.974, 22.012, 11.873, 71.527, 17.358, 0.075, 24.091),
        "Dyn-HaMR": (0.842, 0.918, 0.951, 27.904, 17.017, 85.723, 25.951, 0.121, 12.840),
        "HaWoR": (0.700, 0.817, 0.895, 45.357, 26.375, 158.062, 43.325, 0.149, 19.789),
        "ViDiHand": (0.997, 0.999, 0.999, 21.668, 9.821, 12.407, 14.642, 0.047, 3.183),
    },
    "hot3d": {
        "InterWild": (0.669, 0.881, 0.868, 77.168, 24.811, 71.482, 58.501, 0.213, 101.164),
        "HaMeR": (0.692, 0.904, 0.883, 68.314, 21.455, 59.077, 49.636, 0.102, 23.632),
        "Hamba": (0.632, 0.828, 0.853, 71.732, 29.620, 107.625, 56.525, 0.128, 18.507),
        "WildHands": (0.655, 0.863, 0.844, 52.791, 28.946, 111.438, 53.933, 0.157, 22.885),
        "OmniHands": (0.649, 0.895, 0.868, 63.281, 22.682, 68.437, 49.120, 0.133, 69.510),
        "WiLoR": (0.827, 0.897, 0.937, 30.966, 19.980, 72.978, 25.746, 0.098, 17.976),
        "Dyn-HaMR": (0.614, 0.811, 0.802, 74.214, 38.201, 171.617, 43.851, 0.571, 44.942),
        "HaWoR": (0.348, 0.499, 0.654, 71.396, 66.031, 327.294, 79.350, 0.262, 23.872),
        "ViDiHand": (0.948, 0.974, 0.983, 21.514, 11.383, 14.953, 15.829, 0.040, 3.741),
    },
    "hoi4d": {
        "InterWild": (0.731, 0.922, 0.864, 53.072, 22.909, 80.549, 41.743, 0.228, 98.866),
        "HaMeR": (0.731, 0.923, 0.864, 44.481, 21.580, 79.494, 33.557, 0.187, 20.068),
        "Hamba": (0.710, 0.885, 0.849, 47.161, 25.924, 115.793, 37.390, 0.204, 21.556),
        "WildHands": (0.730, 0.924, 0.864, 45.623, 23.601, 82.246, 45.654, 0.159, 18.615),
        "OmniHands": (0.655, 0.937, 0.834, 44.255, 18.689, 70.662, 34.392, 0.108, 24.212),
        "WiLoR": (0.962, 0.966, 0.972, 33.710, 14.903, 41.579, 25.527, 0.115, 17.449),
        "Dyn-HaMR": (0.750, 0.863, 0.845, 45.097, 29.259, 144.643, 40.176, 0.258, 17.947),
        "HaWoR": (0.869, 0.864, 0.919, 47.329, 28.851, 135.748, 43.091, 0.139, 28.376),
        "ViDiHand": (0.984, 0.991, 0.990, 30.090, 13.960, 24.460, 23.420, 0.117, 4.010),
    },
}

# Per-side detection F1 (left, right, total) per dataset, supplementary tab:detection-summary.
PER_SIDE_F1 = {
    "arctic": {
        "InterWild": (0.955, 0.964, 0.959),
        "HaMeR": (0.949, 0.964, 0.957),
        "Hamba": (0.937, 0.946, 0.941),
        "WildHands": (0.953, 0.966, 0.960),
        "OmniHands": (0.945, 0.961, 0.954),
        "WiLoR": (0.975, 0.974, 0.974),
        "Dyn-HaMR": (0.951, 0.951, 0.951),
        "HaWoR": (0.906, 0.883, 0.895),
        "ViDiHand": (1.000, 0.999, 0.999),
    },
    "hot3d": {
        "InterWild": (0.802, 0.925, 0.868),
        "HaMeR": (0.826, 0.935, 0.883),
        "Hamba": (0.796, 0.903, 0.853),
        "WildHands": (0.797, 0.885, 0.844),
        "OmniHands": (0.810, 0.921, 0.868),
        "WiLoR": (0.921, 0.949, 0.937),
        "Dyn-HaMR": (0.735, 0.856, 0.802),
        "HaWoR": (0.620, 0.682, 0.654),
        "ViDiHand": (0.981, 0.985, 0.983),
    },
    "hoi4d": {
        "InterWild": (0.473, 0.954, 0.864),
        "HaMeR": (0.473, 0.956, 0.864),
        "Hamba": (0.473, 0.935, 0.849),
        "WildHands": (0.470, 0.956, 0.864),
        "OmniHands": (0.385, 0.962, 0.834),
        "WiLoR": (0.893, 0.982, 0.972),
        "Dyn-HaMR": (0.790, 0.851, 0.845),
        "HaWoR": (0.837, 0.928, 0.919),
        "ViDiHand": (0.986, 0.991, 0.990),
    },
}


def published_rows(dataset: str) -> dict[str, dict[str, float]]:
    """{method: {metric: value}} of the paper's main table for `dataset` ({} if not in the paper)."""
    rows = MAIN_TABLE.get(dataset.lower(), {})
    return {method: dict(zip(COLUMNS, values)) for method, values in rows.items()}


def published_per_side_f1(dataset: str) -> dict[str, dict[str, float]]:
    """{method: {"left", "right", "total"}} of the paper's per-side F1 table ({} if absent)."""
    rows = PER_SIDE_F1.get(dataset.lower(), {})
    return {method: dict(zip(("left", "right", "total"), values)) for method, values in rows.items()}


# --------------------------------------------------------------------------- the ablation study
# The paper's ablation tables (§4.3 and the supplementary loss-term ablation): decoders trained on
# ARCTIC alone, evaluated on the ARCTIC test set, four columns each. The selected configuration
# (L15, τ ≈ 0.7, Joint+Mesh, full decoder, full loss) is the same row in every table.
ABLATION_COLUMNS = ("facc", "mpjpe_p", "epe_p", "jitter")
ABLATION_DATASET = "arctic"

# tab:layer-ablation: DiT block at τ ≈ 0.7 -> (FAcc, MPJPE-p, EPE-p, Jitter).
LAYER_ABLATION = {
    8: (0.9972, 22.38, 13.60, 3.71),
    15: (0.9979, 20.59, 11.93, 3.42),
    22: (0.9978, 22.51, 12.85, 3.46),
    29: (0.9972, 24.46, 14.29, 3.73),
}
# tab:timestep-ablation: normalised denoising step τ at L15.
STEP_ABLATION = {
    0.3: (0.9967, 20.93, 11.95, 3.39),
    0.5: (0.9970, 20.73, 12.13, 3.39),
    0.7: (0.9979, 20.59, 11.93, 3.42),
    0.9: (0.9974, 22.17, 13.27, 3.41),
}
# tab:data-ablation: backbone and its adaptation, in the paper's row order.
BACKBONE_ABLATION = {
    "Randomly initialized": (0.9795, 36.39, 32.94, 14.68),
    "DINOv3": (0.9852, 24.46, 18.93, 14.14),
    "Pretrained T2V": (0.9932, 21.64, 15.15, 3.14),
    "Pretrained VACE": (0.9846, 22.67, 16.60, 3.47),
    "Mesh overlay": (0.9965, 21.23, 12.75, 3.20),
    "Joint+Mesh overlay": (0.9979, 20.59, 11.93, 3.42),
}
# tab:decoder-ablation: the component removed (a decoder.model switch; None: the full decoder).
DECODER_ABLATION = {
    "ray_pe": (0.9829, 21.52, 12.36, 2.84),
    "heatmap_branch": (0.9819, 22.20, 14.91, 3.41),
    "fusion": (0.9809, 20.64, 13.82, 3.01),
    "mixed_projection": (0.9767, 20.26, 16.26, 2.86),
    None: (0.9979, 20.59, 11.93, 3.42),
}
# tab:loss-ablation-main (supplementary): the loss term removed ("geodesic": rotation_loss=mse;
# the others are decoder.train.losses.disable term names; None: the full objective).
LOSS_ABLATION = {
    "geodesic": (0.9970, 21.43, 11.92, 3.49),
    "joints3d": (0.9975, 21.15, 12.25, 3.39),
    "reproj": (0.9507, 21.19, 11.98, 3.42),
    "acc": (0.9479, 21.10, 11.84, 3.88),
    "shape_con": (0.9979, 20.71, 12.01, 3.50),
    None: (0.9979, 20.59, 11.93, 3.42),
}
ABLATION_SOURCES = {
    "layer": "ViDiHand paper, Tab. layer-ablation",
    "step": "ViDiHand paper, Tab. timestep-ablation",
    "backbone": "ViDiHand paper, Tab. data-ablation",
    "decoder": "ViDiHand paper, Tab. decoder-ablation",
    "loss": "ViDiHand paper, supplementary Tab. loss-ablation-main",
}


def published_ablation(table: str) -> dict:
    """{row key: {metric: value}} of one of the paper's ablation tables (`ABLATION_SOURCES` names them)."""
    rows = {
        "layer": LAYER_ABLATION,
        "step": STEP_ABLATION,
        "backbone": BACKBONE_ABLATION,
        "decoder": DECODER_ABLATION,
        "loss": LOSS_ABLATION,
    }[table]
    return {key: dict(zip(ABLATION_COLUMNS, values)) for key, values in rows.items()}
