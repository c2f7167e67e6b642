preset: cpu
base: sift
base_weights: null
images:
  size: 128
  detect_size: 256
  match_max_side: 640
  flip: true
keypoints:
  detector: harris
  max_keypoints: 250
  border: 16
  nms_radius: 2
  harris_block_size: 2
  harris_sobel_size: 5
  harris_k: 0.04
  match_detector: dog
  match_max_keypoints: 1000
  match_nms_radius: 2
  dog_upright: false
  dog_threshold: 0.001
ninja:
  dim: 128
  out_dim: 0
  hidden: 256
  n_blocks: 1
  dropout: 0.1
  residual: true
inversion:
  arch: unet
  widths:
  - 16
  - 32
  - 64
  - 128
  - 128
  pretrained: true
  weights: null
recon:
  perceptual: none
  perceptual_weight: 1.0
  weights: null
pairs:
  source: generated
  n_train: 60000
  n_val: 5000
  per_image: 200
  max_rotation: 25.0
  max_log_scale: 0.35
  max_perspective: 0.15
  jitter:
  - 20.0
  - 0.2
  - 0.2
  - 0.2
  photometric: 0.25
  group_size: 0
  noise: 0.01
  phototour_train: liberty
  phototour_val: notredame
utility_stage:
  lr: 0.01
  batch: 1024
  epochs: 20
  margin: 0.5
  keep_base: 0.0
  keep_neighbours: 0.0
  neighbour_temperature: 0.05
inversion_stage:
  lr: 0.001
  batch: 8
  epochs: 4
  steps_per_epoch: 250
joint_stage:
  lam: 10.0
  lr: 0.0001
  lr_sift: 0.0001
  lr_phi: 0.001
  epochs: 16
  steps_per_epoch: 250
  patch_batch: 512
  image_batch: 8
  phi_steps: 1
  phi_reset_every: 0
  phi_warmup: 100
  inverse_ratio: 1.0
  psi_steps: 5
  probe_every: 0
  utility_projection: true
  projection_floor: 0.5
  theta_amp: true
  select: last
attack:
  arch: unet
  widths:
  - 16
  - 32
  - 64
  - 128
  - 128
  lr: 0.001
  lr_schedule: cosine
  batch: 8
  steps: 2000
  val_every: 250
  n_figure: 6
  inverse_mlp_steps: 2000
  inverse_mlp_max_steps: 32000
  oracle_k:
  - 1
  - 2
  - 4
  - 8
  - 16
  - 32
  matrix:
  - direct
  - inverse-mlp
eval:
  mma_thresholds: 10
  hp_patches_per_seq: 300
  hp_jitter:
    e:
    - 5.0
    - 0.05
    - 0.05
    - 0.05
    h:
    - 12.0
    - 0.12
    - 0.1
    - 0.12
    t:
    - 20.0
    - 0.2
    - 0.15
    - 0.2
  retrieval_distractors: 5000
  fpr95_pairs: 10000
sfm:
  max_side: 0
  max_keypoints: 4000
  ratio: 0.8
  max_distance: 0.7
  camera_mode: auto
  min_matches: 15
  align_max_error_m: 0.5
  pose_max_error_px: 12.0
  query_every: 2
  threads: 1
subspace:
  kind: sub-hybrid
  dim: 2
  sub_databases: 16
  database: null
  database_per_image: 256
  recover: density
  recover_k: 16
runtime:
  seed: 1
  device: auto
  amp: 'off'
  threads: 1
