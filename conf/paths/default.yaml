# Every artifact lives under root (relative to the working directory, or absolute).
root: runs/${dataset.name}
# Where each dataset's released layout lies, read in place (nothing is copied or unpacked). This is
# the one spelling of a dataset root: `paths.datasets.arctic=/data/arctic` feeds dataset=arctic and
# the arctic part of a composed dataset (dataset=mix, dataset=paper) alike. Checked before any stage
# runs: the folder must exist and hold the layout named in docs/datasets.md.
datasets:
  arctic: null      # the unpacked ARCTIC data folder: raw_seqs/, images/, meta/, splits_json/ (or a parent)
  hot3d: null       # the HOT3D-Clips download: train_aria/clip-*.tar
  hoi4d: null       # HOI4D: HOI4D_release/, handpose/ (or HOI4D_Handpose/), camera_params/
  egodex: null      # EgoDex: part1/ … part5/, test/, extra/ of <task>/N.hdf5 + N.mp4
