# StreamVLN-architecture agent (models/streamvln.py). checkpoint: a released folder, else the preset.
name: streamvln
preset: tiny          # tiny | small | full | zoo_miniworld (random init, seeded): used when checkpoint is null
checkpoint: zoo/streamvln_zoo_miniworld  # the trained zoo agent (relative: to the project root); null: the preset
dtype: float32        # float32 | bfloat16 | float16 (checkpoints)
vision_tower: null    # a SigLIP folder (or hub id) in place of the checkpoint's mm_vision_tower | null: the checkpoint's
device: cpu
spatial_pool: null    # bilinear | none | null: the checkpoint's (mm_spatial_pool_mode) or the preset's own
prune_at: pre_projector
vision_window: null   # int: tower attention within that many patch rows/columns | null: the checkpoint's (global)
keep_positions: null  # true: pruned tokens keep their unpruned positions | null: the checkpoint's or preset's own
stop_bias: null       # added to the logits of the tokens that begin a STOP while decoding | null: the checkpoint's (0)
kv_cache: true
max_new_tokens: 16    # tokens decoded per call at most (the authors' eval: 10000; released models stop after 4 actions)
vision_attention: sdpa  # sdpa | eager: the authors' SigLIP attention (their bf16 features, to the ulp)
