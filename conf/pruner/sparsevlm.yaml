# SparseVLM v1.5 (ICML 2025): text-rater attention inside the LLM, pruning after layers 2/6/15, token recycling.
name: sparsevlm
recycle: true
renumber: ${oc.select:in_llm.renumber,true}  # true: positions renumbered after each prune (v1.5); false: kept tokens
                                              # keep theirs (v2.0); an experiment's `in_llm` sets it for its model
layers: ${oc.select:in_llm.layers,[2,6,15]}  # decoder layers after which it prunes (0-indexed; upstream 2/6/15 of a
                                             # 32-layer LLaMA); 1-3 ascending layers; experiment=zoo_agent: [0, 1]
