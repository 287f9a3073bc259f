# PyramidDrop (CVPR 2025): after each LLM stage keep the visual tokens the last token attends to most (next layer's view).
name: pdrop
layers: ${oc.select:in_llm.layers,[7,15,23]}  # decoder layers after which it prunes (0-indexed; upstream's 1-indexed
                                              # 8/16/24 of 32), ascending, below the last layer; experiment=zoo_agent: [0, 1]
stage_ratios: null   # null: a geometric pyramid ending at the ratio's budget; or upstream's shares, e.g. [0.5, 0.25, 0.125]
renumber: ${oc.select:in_llm.renumber,true}  # true: positions renumbered after each drop (upstream); false: kept
                                              # tokens keep theirs
