# PruneVid (2024): temporal segments, static tokens merged over each segment, DPC-KNN clustering (pre-LLM stage).
name: prunevid
temporal_segment_ratio: 0.25   # temporal clusters = int(frames * ratio), at least 1
tau: 0.8                       # a position is static in a segment when its mean cosine across frames exceeds tau
k: 7                           # DPC-KNN neighbours (at most the clip's frames)
