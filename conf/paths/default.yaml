# Every artifact lives under root (relative to the working directory, or absolute), or under an
# object-store prefix: s3://bucket/prefix, gs://..., az://... (docs/object_storage.md).
root: runs/${dataset.name}
datasets:
  arctic: null      # the unpacked ARCTIC data folder: raw_seqs/, images/, meta/, splits_json/ (or a parent)
  hot3d: null       # the HOT3D-Clips download: train_aria/clip-*.tar
  hoi4d: null       # HOI4D: HOI4D_release/, handpose/ (or HOI4D_Handpose/), camera_params/
  egodex: null      # EgoDex: part1/ … part5/, test/, extra/ of <task>/N.hdf5 + N.mp4
