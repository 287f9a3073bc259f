# HoliTom (NeurIPS 2025): global temporal windows, static merging, attention-dominant + clustered tokens (pre-LLM).
name: holitom
tau: 0.65      # a position is static across consecutive frames when their cosine exceeds tau
beta: 0.6      # a cluster keeps beta of its center and 1 - beta of its members' mean
d: 0.0         # share of each frame's budget given to clustered (not attention-dominant) tokens
k: 7           # DPC-KNN neighbours
