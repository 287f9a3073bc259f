model:
  name: streamvln
  preset: tiny
  checkpoint: zoo/streamvln_zoo_miniworld
  dtype: float32
  vision_tower: null
  device: cpu
  spatial_pool: null
  prune_at: pre_projector
  vision_window: null
  keep_positions: null
  stop_bias: null
  kv_cache: true
  max_new_tokens: 16
  vision_attention: sdpa
env:
  name: miniworld
  max_steps: 120
  image_size: null
  success_distance: 1.0
  signs: true
  camera_height: 1.25
  hfov: 79
dataset:
  name: miniworld_goal
  loader: miniworld
  split: val_unseen
  count: 300
  style: goal
  success_distance: 1.0
  max_steps: 120
