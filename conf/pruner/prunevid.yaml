# PruneVid (2024): temporal segments, static tokens merged over each segment, DPC-KNN clustering (pre-LLM stage),
# then the most attended tokens of each segment part inside the LLM.
name: prunevid
temporal_segment_ratio: 0.25   # temporal clusters = int(frames * ratio), at least 1
tau: 0.8                       # a position is static in a segment when its mean cosine across frames exceeds tau
k: 7                           # DPC-KNN neighbours (at most the clip's frames)
llm_layer: ${oc.select:in_llm.layer,10}  # in-LLM stage after this decoder layer (upstream selected_layer 10;
                                         # experiment=zoo_agent: 1); null: pre-LLM stage only
alpha: 0.4                     # share of each segment part's tokens the in-LLM stage keeps
