# NaVILA-architecture agent (models/navila.py). checkpoint: a released folder, else the preset.
name: navila
preset: tiny
checkpoint: null
dtype: float32
device: cpu
max_new_tokens: 32
vision_attention: sdpa  # sdpa | eager: the authors' SigLIP attention (their bf16 features, to the ulp)
