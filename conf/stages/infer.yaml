# A model bundle on your videos (stages/infer.py, vidihand/inference.py):
#   python -m pipeline run stage=infer infer.inputs=[demo_data/clips] infer.model=runs/synthetic/model/L15_s7
inputs: []            # video files (mp4/mov/mkv/avi), folders of frames, or folders holding either
model: null           # the bundle folder; null: this run's ${paths.root}/model/${decoder.tap} (stage=export)
output: null          # null: ${paths.root}/infer; one folder per video inside
intrinsics: null      # {fx, fy, cx, cy} in original pixels, for inputs without a sidecar JSON
hfov_deg: null        # else a horizontal field of view (centred principal point); else 70 degrees, with a warning
frames_fps: 30.0      # frame rate of folders of frames
fps: null             # the model's frame rate (frames picked by timestamp; every source frame still gets rows);
                      # null: the bundle's training rate (30 where the bundle records none)
chunk_windows: 32     # windows per chunk: chunks of one video run on several actors at once, and resume alone
score_threshold: 0.5  # a hand counts as present above this score (summary.json, overlay.mp4)
keep_features: false  # true: also save each window's features (windows/*.features.npy, as the cache stores them)
overlay: true         # overlay.mp4: the original frames with both predicted hands drawn
camera_poses: null    # the world frame: null = each input's trajectory sidecar (clip.tum, clip.trajectory.csv) if any;
                      # a folder of {video}.tum/.txt/.csv; or {video: file or {path, offset_s, device_to_camera, max_gap_s}}
formats: [parquet]    # motion files beside hands.parquet (always written): glb, bvh, npz, fbx (docs/infer.md, "Motion files")
num_actors: 1         # each holds the backbone and the decoder
num_cpus: 1
num_gpus: 0
# Looking at the hands (docs/infer.md, "Looking at the hands"):
qualitative:          # panels of our hands -> OUT/{video}/qualitative/*.png + contact_sheet.png
  count: 4            # frames spread over the video (from each stretch, the one with the most hands); 0: none
  frames: null        # or exactly these frame numbers of every video, e.g. [0, 40]
  cell_height: 240    # pixels of one cell
recording: false      # true: OUT/{video}/recording.rrd for the Rerun viewer (pip install 'vidihand[viewer]')
