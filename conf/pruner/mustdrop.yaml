# MustDrop (2024): vision-encoding stage, the most uniform non-overlapping windows merged into one token each;
# prefill stage, the tokens the text attends to least dropped after several LLM layers (a key set kept).
name: mustdrop
window: auto         # 3 x 3 where the token grid divides by 3 (27 x 27), else 2 x 2 (the zoo agent's 8 x 8); or [h, w]
threshold: 0.6       # used only without a budget; with one, the top windows by score are merged
llm_layers: ${oc.select:in_llm.layers,[2,6,10,14]}  # prefill stage after these decoder layers (upstream's;
                                                    # experiment=zoo_agent: [0, 1]); []: vision stage only
keep_rate: 0.08      # key set: the share of each frame's tokens with the most received attention, never dropped
global_thr: auto     # auto: upstream's thresholds for the nearest of its budgets (192 / 128 / 64 of 576)
individual_thr: auto
renumber: ${oc.select:in_llm.renumber,true}  # positions renumbered after each drop (upstream)
