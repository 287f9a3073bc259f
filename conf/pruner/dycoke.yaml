# DyCoke (CVPR 2025): temporal token merging over the history frames and the current frame (stage 1; every other
# frame keeps the per-frame budget of tokens least similar to its reference frame, the others keep all), then
# dynamic KV-cache pruning at each decode step (stage 2).
name: dycoke
kv_prune: true                                  # stage 2 on (false: stage 1 alone)
kv_layer: ${oc.select:in_llm.decode_layer,3}    # decode steps attend to the selected visual keys from this layer on
                                                # (upstream dycoke_l = 3); experiment=zoo_agent: 2 (a 3-layer LM)
kv_ratio: 0.8                                   # share of the last prefill's visual keys left out at a decode step
kv_threshold: 0.9                               # attention as close as this to the previous step's: all keys
