# `python -m pipeline report`: the paper's ablation tables from finished evaluations (docs/sweeps.md).
roots: null           # run trees to collect, e.g. [runs/arctic,runs/arctic_t2v]; null: [paths.root]
reference_tap: null   # the selected tap the other axes hold fixed; null: backbone.default_taps[0] (L15_s34)
output: null          # folder of ablation.md, ablation.json and the PNGs; null: {paths.root}/ablation
