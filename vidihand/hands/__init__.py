"""Hands: the MANO layer, hand geometry, overlay rendering, preview drawing and the synthetic MANO pair.

Modules: `mano` (the differentiable MANO layer and its file reader), `unpickle` (the restricted
unpickler), `geometry` (rotations, projection, alignment), `render` (rasterizer and overlays),
`drawing` (preview images of dataset annotations), `synthetic` (a synthetic MANO pair).
"""
