# HoliTom (NeurIPS 2025): global temporal windows, static merging, attention-dominant + clustered tokens (pre-LLM),
# then the most attended tokens inside the LLM with the others merged into them.
name: holitom
tau: 0.65      # a position is static across consecutive frames when their cosine exceeds tau
beta: 0.6      # a cluster keeps beta of its center and 1 - beta of its members' mean
d: 0.0         # share of each frame's budget given to clustered (not attention-dominant) tokens
k: 7           # DPC-KNN neighbours
llm_layer: ${oc.select:in_llm.layer,17}  # in-LLM merge after this decoder layer (upstream HOLITOM_k = 18, before it;
                                         # experiment=zoo_agent: 1); null: pre-LLM stage only
r: 0.5         # share of the visual tokens the in-LLM merge folds into the others (upstream HOLITOM_r)
