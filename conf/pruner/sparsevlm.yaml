# SparseVLM v1.5 (ICML 2025): text-rater attention inside the LLM, pruning after layers 2/6/15, token recycling.
name: sparsevlm
recycle: true
renumber: true       # positions renumbered after each prune (v1.5); false: kept tokens keep theirs (v2.0)
layers: [2, 6, 15]   # decoder layers after which it prunes (0-indexed, 32-layer LLaMA upstream); 1-3 ascending
                     # layers, e.g. [0, 1] for the zoo agent's 3-layer LM
