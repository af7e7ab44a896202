"""The decoder's ablation switches: the DecoderConfig and LossConfig fields an ablation flips.

conf/decoder/*.yaml spells them out at their defaults, so that an ablation is a plain
`decoder.model.ray_pe=false` or `decoder.train.losses.disable=[acc]` (no Hydra `+`). At their
defaults they are left out of the decoder's provenance (stages/train_decoder.py): a decoder trained
before the YAML named them is the same model and keeps its identity, and `python -m pipeline report`
reads a switch present in the provenance as one that was changed.
"""

MODEL_SWITCHES = ("ray_pe", "heatmap_branch", "fusion", "mixed_projection", "anchor_offset_rate")
LOSS_SWITCHES = ("disable", "rotation_loss")
